"""Recipe configs on draccus: presets as files, saved configs that load back identically, every knob exposed."""

import dataclasses
import inspect
import json

import pytest
import torch

from dial_trl.objectives.flow_matching import FlowMatchingLoss
from dial_trl.objectives.grpo import MultiIntentGRPOLoss
from dial_trl.runtime.config import (
    ConfigError,
    config_dict,
    config_from_dict,
    flat_config,
    leaves,
    parse_config,
    preset_files,
    save_config,
    saved_config,
)
from recipes import configuration_grpo, configuration_sft, grpo_multi_intent, report, sft

RECIPES = [(sft, sft.SFTConfig), (grpo_multi_intent, grpo_multi_intent.GRPOConfig), (report, report.ReportConfig)]
CASES = [(mod, cls, name) for mod, cls in RECIPES for name in preset_files(mod.PRESETS_DIR)]


def test_every_recipe_has_its_presets_as_files():
    assert set(preset_files(sft.PRESETS_DIR)) == {
        "default",
        "baseline",
        "smoke",
        "smoke-baseline",
        "wod-resnet",
        "wod-siglip-frozen",
        "wod-dinov2-lora",
        "smoke-vla",
        "wod-smolvla",
    }
    assert set(preset_files(grpo_multi_intent.PRESETS_DIR)) == {"default", "smoke", "smoke-vla", "wod-smolvla"}
    assert set(preset_files(report.PRESETS_DIR)) == {
        *("default", "quick", "full", "full-paired", "smoke", "longtail"),
        *("window-whole", "window-w2", "window-w1"),
    }


@pytest.mark.parametrize("mod,cls,name", CASES, ids=[f"{m.__name__}:{n}" for m, _, n in CASES])
def test_saved_config_round_trips_through_config_path(tmp_path, mod, cls, name):
    cfg = parse_config(cls, ["--preset", name], presets_dir=mod.PRESETS_DIR)
    assert cfg.preset == name
    path = tmp_path / "config.json"
    save_config(cfg, path)
    again = parse_config(cls, ["--config_path", str(path)], presets_dir=mod.PRESETS_DIR)
    assert again == cfg and config_dict(again) == config_dict(cfg)  # identical resolved config, preset included
    path.with_suffix(".copy.json").write_text(path.read_text())
    assert config_dict(parse_config(cls, ["--config_path", str(path.with_suffix(".copy.json"))])) == json.loads(
        path.read_text()
    )


def test_a_preset_file_sets_only_what_it_names_and_the_command_line_wins():
    smoke = parse_config(sft.SFTConfig, ["--preset", "smoke", "--optim.lr", "0.002"], presets_dir=sft.PRESETS_DIR)
    default = sft.SFTConfig()
    assert smoke.model.dim == 32 and smoke.optim.steps == 40 and smoke.optim.lr == 0.002
    assert smoke.loss == default.loss and smoke.optim.betas == default.optim.betas  # untouched by the preset
    none = parse_config(sft.SFTConfig, [], presets_dir=sft.PRESETS_DIR)
    assert none == dataclasses.replace(default, preset="default")


def test_config_path_then_overrides(tmp_path):
    cfg = parse_config(grpo_multi_intent.GRPOConfig, ["--preset", "smoke"], presets_dir=grpo_multi_intent.PRESETS_DIR)
    save_config(cfg, tmp_path / "c.json")
    out = parse_config(
        grpo_multi_intent.GRPOConfig,
        ["--config_path", str(tmp_path / "c.json"), "--optim.iterations", "7", "--groups.strategy", "random"],
    )
    assert out.optim.iterations == 7 and out.groups.strategy == "random" and out.preset == "smoke"
    assert out.reward.floor is False  # from the file
    (tmp_path / "partial.yaml").write_text("optim:\n  lr: 3.0e-6\n")
    part = parse_config(grpo_multi_intent.GRPOConfig, ["--config_path", str(tmp_path / "partial.yaml")])
    assert part.optim.lr == 3e-6 and part.optim.iterations == configuration_grpo.GRPOOptimConfig().iterations


def test_sequence_fields_take_words_or_a_yaml_list():
    one = parse_config(sft.SFTConfig, ["--data.image_keys", "observation.images.front"])
    assert one.data.image_keys == ("observation.images.front",)  # not a tuple of characters
    two = parse_config(sft.SFTConfig, ["--data.image_keys", "a", "b", "--seed", "3"])
    assert two.data.image_keys == ("a", "b") and two.seed == 3
    listed = parse_config(sft.SFTConfig, ["--optim.betas=[0.8, 0.95]"])
    assert listed.optim.betas == (0.8, 0.95)


def test_help_shows_the_presets_values(capsys):
    with pytest.raises(SystemExit) as err:
        parse_config(sft.SFTConfig, ["--preset", "smoke", "--help"], presets_dir=sft.PRESETS_DIR)
    assert err.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--model.dim int token width (default: 32)" in out  # the preset's value, not the class default 128
    assert "(default: smoke)" in out and "baseline, default, smoke-baseline, smoke" in out


@pytest.mark.parametrize("name", ["sft", "grpo_multi_intent", "report", "closed_loop"])
def test_help_works_with_the_default_preset(capsys, name):
    """Regression: the default presets are empty files ({}), which the flat-config check took for an old flat
    config, so a plain ``python recipes/<recipe>.py --help`` failed."""
    import importlib

    mod = importlib.import_module(f"recipes.{name}")
    cls = next(
        v for k, v in vars(mod).items() if k.endswith("Config") and dataclasses.is_dataclass(v) and k != "RunConfig"
    )
    cls = {"sft": sft.SFTConfig, "grpo_multi_intent": grpo_multi_intent.GRPOConfig}.get(name, cls)
    with pytest.raises(SystemExit) as err:
        parse_config(cls, ["--help"], presets_dir=mod.PRESETS_DIR)
    assert err.value.code == 0
    assert "(default: default)" in " ".join(capsys.readouterr().out.split())


def test_resume_overridable_names_are_real_fields():
    for mod, cls in RECIPES[:2]:
        names = {n for n, _, _ in leaves(cls())}
        assert set(mod.RESUME_OVERRIDABLE) <= names, set(mod.RESUME_OVERRIDABLE) - names


def test_legacy_defaults_name_real_fields_whose_default_changed():
    for _, cls in RECIPES[:2]:
        flat = flat_config(cls())
        legacy = getattr(cls, "LEGACY_DEFAULTS", {})
        assert set(legacy) <= set(flat), set(legacy) - set(flat)
        assert all(flat[k] != v for k, v in legacy.items())  # an entry equal to today's default would be dead


def test_a_saved_config_reads_a_field_it_lacks_as_the_run_ran_and_a_written_one_as_today():
    saved = config_dict(sft.SFTConfig())
    del saved["loss"]["classifier_trains_encoder"], saved["loss"]["p_scene_drop"], saved["model"]["conditioning"]
    old = saved_config(sft.SFTConfig, saved)
    # the values these fields had when they were introduced (the behaviour before them), not today's defaults
    assert (old.loss.classifier_trains_encoder, old.loss.p_scene_drop, old.model.conditioning) == (
        True,
        0.0,
        "additive",
    )
    assert "classifier_trains_encoder" not in saved["loss"]  # the caller's dict is left as it was
    assert dataclasses.replace(old, loss=sft.SFTConfig().loss, model=sft.SFTConfig().model) == sft.SFTConfig()
    # a saved config that has the fields keeps them
    assert saved_config(sft.SFTConfig, config_dict(sft.SFTConfig())) == sft.SFTConfig()
    # a config a person writes: a field left out is today's default
    assert config_from_dict(sft.SFTConfig, saved) == sft.SFTConfig()
    assert saved_config(sft.SFTConfig, {}) == sft.SFTConfig()  # no groups at all: nothing to fill in


def test_a_flat_config_of_an_older_version_is_refused_clearly():
    with pytest.raises(ConfigError, match="flat"):
        config_from_dict(sft.SFTConfig, {"steps": 40, "lr": 5e-4, "dim": 32})
    assert config_from_dict(sft.SFTConfig, {}) == sft.SFTConfig()  # an empty preset is not flat
    assert config_from_dict(sft.SFTConfig, {"seed": 3}).seed == 3  # nor is one setting a top-level field
    with pytest.raises(ConfigError, match="optim"):
        config_from_dict(sft.SFTConfig, {"optim": {"stepz": 3}})


def test_flat_config_names_every_leaf_once():
    flat = flat_config(sft.SFTConfig())
    assert flat["optim.lr"] == 5e-4 and flat["loss.p_drop"] == 0.1 and flat["run.threads"] >= 1
    assert len(flat) == len(list(leaves(sft.SFTConfig())))


def _hyperparameters(fn, skip):
    return {n for n, p in inspect.signature(fn).parameters.items() if n not in skip and p.kind != p.VAR_KEYWORD}


def test_every_loss_and_optimizer_hyperparameter_is_a_config_field():
    sft_loss = {f.name for f in dataclasses.fields(configuration_sft.LossConfig)}
    assert _hyperparameters(FlowMatchingLoss.__init__, {"self", "policy"}) <= sft_loss
    grpo_loss = {f.name for f in dataclasses.fields(configuration_grpo.GRPOLossConfig)}
    # group_dim and group_size are layout arguments (where a collector puts the group, how many samples a flat
    # batch's group holds; the recipe passes [G, K] batches), not hyperparameters; kl_coef is the deprecated alias
    # of kl_to_ref_coeff; share_frozen is where the reference of a frozen weight lives (the same values either way)
    layout = {"self", "actor_network", "group_dim", "group_size", "kl_coef", "share_frozen"}
    assert _hyperparameters(MultiIntentGRPOLoss.__init__, layout) <= grpo_loss
    adam = {"lr", "betas", "eps", "weight_decay"}
    assert adam <= {f.name for f in dataclasses.fields(configuration_sft.OptimConfig)}
    assert adam <= {f.name for f in dataclasses.fields(configuration_grpo.GRPOOptimConfig)}
    assert adam <= set(inspect.signature(torch.optim.AdamW).parameters)


def test_group_size_sets_samples_per_intent_without_sentinels():
    g = configuration_grpo.GroupsConfig
    assert g().layout() == (8, 2)  # DIAL main: C = 8, S = 2, K = 16
    assert g(strategy="random").layout() == (1, 16)  # single-intent: same K
    assert g(group_size=24).layout() == (8, 3)


def test_sft_ablation_rows_parse_or_are_refused_at_parse_time(capsys):
    assert report.ablation_row("scene01@0,1,2=--loss.p_scene_drop 0.1") == (
        "scene01",
        (0, 1, 2),
        ["--loss.p_scene_drop", "0.1"],
    )
    assert report.ablation_row("token=--model.conditioning adaln_token")[1] == (0,)  # seeds default to 0
    for bad, why in [
        ("scene01", "expected NAME[@SEEDS]=ARGS"),
        ("scene01@=--x 1", "expected NAME[@SEEDS]=ARGS"),
        ("../x=--x 1", "expected NAME[@SEEDS]=ARGS"),
        ("default=--loss.p_drop 0.2", "is the report's own SFT run's"),
    ]:
        with pytest.raises(SystemExit):
            parse_config(report.ReportConfig, ["--sft_ablation", f"[{bad}]"], presets_dir=report.PRESETS_DIR)
        assert why in capsys.readouterr().err, bad
    with pytest.raises(SystemExit):
        parse_config(report.ReportConfig, ["--sft_ablation", "[a=--x 1, a@1=--y 2]"], presets_dir=report.PRESETS_DIR)
    assert "the name 'a' is used twice" in capsys.readouterr().err


def test_the_quick_preset_lists_what_it_runs_smaller_and_the_full_preset_nothing():
    from recipes.configuration_report import reductions

    quick = parse_config(report.ReportConfig, ["--preset", "quick"], presets_dir=report.PRESETS_DIR)
    grpo = parse_config(
        grpo_multi_intent.GRPOConfig,
        ["--preset", "default", *quick.grpo_args],
        presets_dir=grpo_multi_intent.PRESETS_DIR,
    )
    # by hand from recipes/configs/report/quick.yaml: three of the six recipes, one seed, 60 of 200 iterations,
    # N = 32 of DIAL's 128 proposals, 2 of 4 closed-loop episodes; the SFT models at the recipe default (2000 steps)
    assert reductions(quick, 2000, grpo.optim.iterations) == [
        "GRPO recipes run: multi, random, none; not run: gt, predicted, top_rater",
        "1 GRPO seed (claims are read against their noise with 3 or more)",
        "GRPO 60 iterations per run (recipe default 200)",
        "best-of-K up to N = 32 proposals per scene (DIAL §4.2: 128)",
        "2 closed-loop episodes per scenario (default 4)",
    ]
    assert reductions(quick, 500, 200)[2] == "SFT 500 steps (recipe default 2000)"
    full = parse_config(report.ReportConfig, ["--preset", "full"], presets_dir=report.PRESETS_DIR)
    assert reductions(full, 2000, 200) == []
    assert reductions(dataclasses.replace(full, closed_loop_episodes=0), 2000, 200) == ["no closed loop"]
