"""Fault injection and bad input for recipe configs: every field is validated at parse time."""

import pytest

from dial_trl.runtime.config import parse_config


@pytest.mark.parametrize(
    "recipe,cls,argv,what",
    [
        ("sft", "SFTConfig", ["--optim.batch_size", "0"], "--optim.batch_size 0: must be >= 1"),
        ("sft", "SFTConfig", ["--run.log_every", "0"], "--run.log_every 0: must be >= 1"),
        ("sft", "SFTConfig", ["--run.threads", "0"], "--run.threads 0: must be >= 1"),
        ("sft", "SFTConfig", ["--eval.cfg_weight", "nan"], "--eval.cfg_weight nan: must be a finite number"),
        ("sft", "SFTConfig", ["--eval.num_steps", "0"], "--eval.num_steps 0: must be >= 1"),
        ("sft", "SFTConfig", ["--optim.steps", "0"], "--optim.steps 0: must be >= 1"),
        ("sft", "SFTConfig", ["--optim.betas", "0.9", "1.5"], "--optim.betas 1.5: must be <= 1.0"),
        ("sft", "SFTConfig", ["--model.dim", "30"], "must be divisible by --model.heads"),
        ("sft", "SFTConfig", ["--optim.stepz", "3"], "unrecognized arguments: --optim.stepz"),
        ("sft", "SFTConfig", ["--optim.steps", "many"], "optim.steps"),
        ("sft", "SFTConfig", ["--preset", "nope"], "--preset nope: unknown; the presets are"),
        ("sft", "SFTConfig", ["--preset", "smoke", "--config_path", "x.yaml"], "either --preset or --config_path"),
        ("grpo_multi_intent", "GRPOConfig", ["--groups.num_intents", "9"], "--groups.num_intents 9: must be <= 8"),
        (
            "grpo_multi_intent",
            "GRPOConfig",
            ["--groups.group_size", "12"],
            "must be a multiple of --groups.num_intents",
        ),
        (
            "grpo_multi_intent",
            "GRPOConfig",
            ["--loss.kl_to_ref_coeff", "nan"],
            "--loss.kl_to_ref_coeff nan: must be a finite number",
        ),
        ("grpo_multi_intent", "GRPOConfig", ["--optim.iterations", "0"], "--optim.iterations 0: must be >= 1"),
        ("grpo_multi_intent", "GRPOConfig", ["--groups.strategy", "best"], "--groups.strategy 'best': must be one of"),
        # a run name that leaves runs/<recipe>/ (once wrote wherever ../../../x pointed)
        ("sft", "SFTConfig", ["--run.exp_name", "../../../x"], "--run.exp_name '../../../x': a plain name"),
        ("grpo_multi_intent", "GRPOConfig", ["--run.exp_name", "a/b"], "--run.exp_name 'a/b': a plain name"),
        # options that act only with another one (once recorded and ignored)
        (
            "grpo_multi_intent",
            "GRPOConfig",
            ["--sampler.window_start", "2"],
            "--sampler.window_start need --sampler.window",
        ),
        ("grpo_multi_intent", "GRPOConfig", ["--sampler.window_random", "true"], "--sampler.window_random need"),
    ],
)
def test_config_fields_are_validated_at_parse_time(load_recipe, capsys, recipe, cls, argv, what):
    mod = load_recipe(recipe)
    with pytest.raises(SystemExit) as err:
        parse_config(getattr(mod, cls), argv, presets_dir=mod.PRESETS_DIR)
    assert err.value.code == 2
    assert what in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv,what",
    [
        (["--preset", "smoke", "--preset", "default"], "--preset is given twice"),
        (["--config_path", "a.yaml", "--config_path=b.yaml"], "--config_path is given twice"),
        (["--optim.steps", "true"], "--optim.steps true: must be an integer"),
        (["--optim.steps", "0x10"], "--optim.steps 0x10: must be an integer"),
        (["--optim.steps", "1e3"], "--optim.steps 1e3: must be an integer"),
        (["--seed", "1e23"], "--seed 1e23: must be an integer"),
        (["--optim.lr", "true"], "--optim.lr true: must be a number"),
        (["--run.resume_override", "optim.stepz"], "--run.resume_override optim.stepz: not a field"),
        (["--run.exp_name", "null"], "--run.exp_name null: needs a value"),
        (["--data.dataset", "~"], "--data.dataset ~: needs a value"),
        (["--optim.steps=NULL"], "--optim.steps NULL: needs a value"),
    ],
)
def test_ambiguous_or_non_literal_command_lines_are_refused(load_recipe, capsys, argv, what):
    """The last of two presets used to win, YAML read `true` as 1 and `0x10` as 16, and an override name with a
    typo was ignored: each is now refused in one line."""
    mod = load_recipe("sft")
    with pytest.raises(SystemExit) as err:
        parse_config(mod.SFTConfig, argv, presets_dir=mod.PRESETS_DIR)
    assert err.value.code == 2
    assert what in capsys.readouterr().err


def test_integers_are_read_in_decimal(load_recipe):
    """YAML reads 010 as octal: ``--optim.steps 010`` trained 8 steps. An integer with leading zeros is now the
    decimal number it reads as."""
    mod = load_recipe("sft")
    for argv, steps in ((["--optim.steps", "010"], 10), (["--optim.steps=0020"], 20), (["--optim.steps", "+05"], 5)):
        cfg = parse_config(mod.SFTConfig, [*argv, "--seed", "007"], presets_dir=mod.PRESETS_DIR)
        assert (cfg.optim.steps, cfg.seed) == (steps, 7), argv


def test_a_config_file_with_a_duplicate_key_is_refused(load_recipe, capsys, tmp_path):
    mod = load_recipe("sft")
    path = tmp_path / "c.yaml"
    path.write_text("optim:\n  steps: 10\nseed: 1\noptim:\n  lr: 0.001\n")  # the second optim: dropped steps: 10
    with pytest.raises(SystemExit) as err:
        parse_config(mod.SFTConfig, ["--config_path", str(path)], presets_dir=mod.PRESETS_DIR)
    assert err.value.code == 2
    assert "duplicate key 'optim'" in capsys.readouterr().err
    path.write_text("optim:\n  steps: 10\n  lr: 0.001\n")
    assert parse_config(mod.SFTConfig, ["--config_path", str(path)], presets_dir=mod.PRESETS_DIR).optim.steps == 10


def test_a_group_with_a_kind_takes_it_as_its_own_flag():
    """``--launcher submitit`` (or ``--launcher=submitit``) is ``--launcher.kind submitit``; the group's other
    fields stay dotted, and a kind outside the choices is refused as ``--launcher.kind`` would be."""
    import dataclasses

    from dial_trl.runtime.config import group, option

    @dataclasses.dataclass
    class Where:
        kind: str = option("local", "where", choices=("local", "submitit"))
        cpus: int = option(8, "cpus", ge=1)

    @dataclasses.dataclass
    class Top:
        launcher: Where = group(Where)
        name: str = option("x", "a name")

    cfg = parse_config(Top, ["--launcher", "submitit", "--launcher.cpus", "2", "--name", "y"])
    assert (cfg.launcher.kind, cfg.launcher.cpus, cfg.name) == ("submitit", 2, "y")
    assert parse_config(Top, ["--launcher=submitit"]).launcher.kind == "submitit"
    assert parse_config(Top, []).launcher.kind == "local"
    with pytest.raises(SystemExit):
        parse_config(Top, ["--launcher", "pbs"])


def tool_config():
    """A tool's kind of config: inputs that must be given, a switch, a field named ``preset`` of its own."""
    import dataclasses
    from pathlib import Path

    from dial_trl.runtime.config import group, option

    @dataclasses.dataclass
    class Jobs:
        kind: str = option("local", "where", choices=("local", "submitit"))
        dry_run: bool = option(False, "say what would run")

    @dataclasses.dataclass
    class Tool:
        checkpoints: tuple[Path, ...] = option((), "checkpoints", required=True)
        num_steps: int = option(10, "steps", ge=1)
        quick: bool = option(False, "tiny sizes")
        preset: str = option("default", "build preset", choices=("default", "smoke"))
        launcher: Jobs = group(Jobs)

    return Tool


def test_a_boolean_named_alone_is_true():
    tool = tool_config()
    base = ["--checkpoints", "a.pt"]
    assert parse_config(tool, [*base, "--quick"]).quick is True
    assert parse_config(tool, ["--quick", *base]).quick is True  # followed by another option
    assert parse_config(tool, [*base, "--quick", "false"]).quick is False
    assert parse_config(tool, [*base, "--quick=false"]).quick is False
    assert parse_config(tool, [*base]).quick is False
    cfg = parse_config(tool, [*base, "--launcher.dry_run", "--launcher", "submitit"])
    assert cfg.launcher.dry_run is True and cfg.launcher.kind == "submitit"


@pytest.mark.parametrize(
    "argv,what",
    [
        ([], "--checkpoints is required"),
        (["--checkpoints", "a.pt", "--num-steps", "3"], "--num-steps: unknown; options are spelled with underscores"),
        (["--checkpoints", "a.pt", "--preset", "huge"], "--preset 'huge': must be one of default, smoke"),
    ],
)
def test_a_tool_config_refuses_in_one_line(capsys, argv, what):
    """A required input left out, argparse's dash spelling of an option (the tools took it once), a value outside
    a field named ``preset`` of the tool's own (not a preset file: no presets directory)."""
    with pytest.raises(SystemExit) as err:
        parse_config(tool_config(), argv)
    assert err.value.code == 2
    assert what in capsys.readouterr().err


def test_a_tool_config_reads_sequences_and_its_own_preset_field():
    from pathlib import Path

    cfg = parse_config(tool_config(), ["--checkpoints", "a.pt", "b.pt", "--preset", "smoke", "--num_steps", "3"])
    assert cfg.checkpoints == (Path("a.pt"), Path("b.pt")) and cfg.preset == "smoke" and cfg.num_steps == 3


@pytest.mark.parametrize(
    "argv,field,value",
    [
        (["--run.exp_name", "007"], "exp_name", "007"),
        (["--run.exp_name=007"], "exp_name", "007"),
        (["--run.exp_name", "yes"], "exp_name", "yes"),
        (["--run.exp_name", "1e3"], "exp_name", "1e3"),
        (["--run.wandb_tags", "on", "08", "no"], "wandb_tags", ("on", "08", "no")),
        (["--run.wandb_group", "0x10"], "wandb_group", "0x10"),
    ],
)
def test_a_text_option_keeps_the_words_typed(load_recipe, argv, field, value):
    """A string field took its value as YAML: ``--run.exp_name 007`` named the run ``7`` (runs/sft/7) and ``yes``
    became ``True``; a tag ``on`` became ``True``."""
    mod = load_recipe("sft")
    cfg = parse_config(mod.SFTConfig, argv, presets_dir=mod.PRESETS_DIR)
    assert getattr(cfg.run, field) == value


def test_a_path_option_keeps_the_words_typed():
    from pathlib import Path

    cfg = parse_config(tool_config(), ["--checkpoints", "yes", "007.pt", "on"])
    assert cfg.checkpoints == (Path("yes"), Path("007.pt"), Path("on"))
