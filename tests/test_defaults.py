"""The library's defaults are the recommended setup: every class a recipe builds, built with no arguments, has
the settings of the recipe's default preset. Someone composing the pieces gets what the recipes measured."""

import ast
import inspect
import re
from pathlib import Path

import pytest

from dial_trl.collectors import MultiIntentCollector, split_group
from dial_trl.envs import SceneBanditEnv
from dial_trl.objectives import FlowMatchingLoss, MultiIntentGRPOLoss
from dial_trl.policy import FlowPolicy, IntentFlowActor, deploy
from dial_trl.rewards.rfs import make_reward_fn
from dial_trl.runtime.config import parse_config
from recipes import grpo_multi_intent, sft

ROOT = Path(__file__).resolve().parents[1]


def defaults(fn) -> dict:
    return {name: p.default for name, p in inspect.signature(fn).parameters.items() if p.default is not inspect._empty}


@pytest.fixture(scope="module")
def sft_cfg():
    return parse_config(sft.SFTConfig, [], presets_dir=sft.PRESETS_DIR)


@pytest.fixture(scope="module")
def grpo_cfg():
    return parse_config(grpo_multi_intent.GRPOConfig, [], presets_dir=grpo_multi_intent.PRESETS_DIR)


def test_flow_policy_defaults_are_the_sft_recipe_model(sft_cfg):
    d = defaults(FlowPolicy)
    for field in ("dim", "encoder_depth", "head_depth", "heads", "conditioning"):
        assert d[field] == getattr(sft_cfg.model, field), field


def test_flow_matching_loss_defaults_are_the_sft_recipe_loss(sft_cfg):
    d = defaults(FlowMatchingLoss)
    loss = sft_cfg.loss
    for field in (
        "unconditional",
        "p_drop",
        "p_scene_drop",
        "intent_coef",
        "classifier_trains_encoder",
        "time_alpha",
        "time_beta",
        "time_min",
    ):
        assert d[field] == getattr(loss, field), field
    # the recommended setup, spelled out: CFG dropout 0.1, scene dropout 0.1, the detached classifier
    assert (d["p_drop"], d["p_scene_drop"], d["classifier_trains_encoder"]) == (0.1, 0.1, False)


def test_flow_actor_defaults_are_the_grpo_recipe_sampler(grpo_cfg):
    d = defaults(IntentFlowActor)
    s = grpo_cfg.sampler
    assert d["sampler"] == s.kind
    for field in ("noise_level", "num_steps", "cfg_weight", "cfg_slope"):
        assert d[field] == getattr(s, field), field


def test_grpo_loss_defaults_are_the_grpo_recipe_loss(grpo_cfg):
    d = defaults(MultiIntentGRPOLoss)
    for field in ("clip_epsilon", "kl_to_ref_coeff", "advantage_eps", "kl_delta_clamp"):
        assert d[field] == getattr(grpo_cfg.loss, field), field
    assert (d["clip_epsilon"], d["kl_to_ref_coeff"]) == (0.2, 0.002)  # DIAL §4.1


def test_collector_and_reward_defaults_are_the_grpo_recipe_groups(grpo_cfg):
    d = defaults(MultiIntentCollector)
    g = grpo_cfg.groups
    assert d["strategy"] == g.strategy and d["num_intents"] == g.num_intents
    # K is the env's group size, C the collector's: S = K / C is derived, not a second default that could disagree
    assert d["samples_per_intent"] is None
    assert split_group(g.strategy, g.num_intents, g.group_size) == (8, 2)  # C = 8, S = K / C = 16 / 8 (DIAL §4.1)
    env = defaults(SceneBanditEnv.__init__)
    assert (env["num_scenes"], env["group_size"]) == (g.scenes_per_batch, g.group_size)  # DIAL §4.1: 4 x 16
    r = defaults(make_reward_fn)
    assert (r["variant"], r["floor"]) == (grpo_cfg.reward.variant, grpo_cfg.reward.floor)


def test_deploy_defaults_are_the_recipes_evaluation_decode(sft_cfg, grpo_cfg):
    d = defaults(deploy)
    assert d["cfg_weight"] == sft_cfg.eval.cfg_weight == grpo_cfg.eval.cfg_weight
    assert d["num_steps"] == sft_cfg.eval.num_steps == grpo_cfg.eval.num_steps


# --- one source per default: a named constant, never a restated number ------------------------------------------

#: Parameters and options whose default has one named source (dial_trl.flow_time.NUM_STEPS, TIME_ALPHA/BETA/MIN;
#: dial_trl.objectives.grpo.KL_COEF, CLIP_EPSILON, KL_DELTA_CLAMP; dial_trl.policy.guidance.DEPLOYMENT_WEIGHT).
SOURCED = {
    "num_steps",
    "kl_to_ref_coeff",
    "kl_coef",
    "clip_epsilon",
    "kl_delta_clamp",
    "time_alpha",
    "time_beta",
    "time_min",
    "t_min",
}
#: The deployment weight is a number only where it means the deployment decode; w = 1 (no guidance) is a value
#: of its own, the RL rollouts' (DIAL §3.4).
DEPLOYMENT = 1.5


def _restated(path) -> list[str]:
    import ast

    tree = ast.parse(path.read_text())
    found = []

    def number(node):
        return (
            isinstance(node, ast.Constant) and isinstance(node.value, int | float) and not isinstance(node.value, bool)
        )

    def flag(name, node, where):
        if number(node) and (name in SOURCED or (name == "cfg_weight" and node.value == DEPLOYMENT)):
            found.append(f"{path.relative_to(ROOT)}:{node.lineno} {where} {name} = {node.value}")

    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            args = node.args
            positional = [*args.posonlyargs, *args.args]
            for arg, default in zip(positional[len(positional) - len(args.defaults) :], args.defaults, strict=True):
                flag(arg.arg, default, "default of")
            for arg, default in zip(args.kwonlyargs, args.kw_defaults, strict=True):
                if default is not None:
                    flag(arg.arg, default, "default of")
        elif isinstance(node, ast.Call):
            for kw in node.keywords:
                if kw.arg:
                    flag(kw.arg, kw.value, "argument")
            callee = ast.unparse(node.func)
            if callee.endswith("add_argument") and node.args and isinstance(node.args[0], ast.Constant):
                name = str(node.args[0].value).lstrip("-").replace("-", "_")
                for kw in node.keywords:
                    if kw.arg == "default":
                        flag(name, kw.value, "--option")
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            value = node.value
            if isinstance(value, ast.Call) and ast.unparse(value.func) == "option" and value.args:
                flag(node.target.id, value.args[0], "config field")
            elif value is not None:
                flag(node.target.id, value, "field")
    return found


def test_no_library_recipe_or_tool_restates_a_default_that_has_a_named_source():
    """``num_steps = 10`` once stood in 13 library signatures, 4 config fields and 2 tools; β, the clip, the time
    distribution and the k3 clamp were literals in several places each."""
    files = [p for d in ("dial_trl", "recipes", "tools") for p in sorted((ROOT / d).rglob("*.py"))]
    restated = [line for p in files for line in _restated(p)]
    assert restated == []


#: Text that states the deployment weight as a number ("w = 1.5"): a label that goes wrong when the weight moves.
DEPLOYMENT_TEXT = re.compile(r"\bw ?= ?1\.5\b")


def _deployment_weight_restated(path) -> list[str]:
    """The deployment weight written as a number where the code means it: a lookup (``a[1.5]``, ``1.5 in a``), a
    weight sequence (``cfg_weights=(1.5,)``) or the text of a label, help or report line (docstrings and comments
    may quote it: they describe, they decide nothing)."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }

    def is_weight(node):
        return isinstance(node, ast.Constant) and type(node.value) is float and node.value == DEPLOYMENT

    found = []
    for node in ast.walk(tree):
        where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Subscript) and is_weight(node.slice):
            found.append(f"{where} lookup [{DEPLOYMENT}]")
        elif isinstance(node, ast.Compare) and any(isinstance(op, ast.In | ast.NotIn) for op in node.ops):
            if is_weight(node.left):
                found.append(f"{where} {DEPLOYMENT} in …")
        elif isinstance(node, ast.keyword) and node.arg and "weight" in node.arg:
            if isinstance(node.value, ast.Tuple | ast.List) and any(is_weight(e) for e in node.value.elts):
                found.append(f"{where} {node.arg} = ({DEPLOYMENT}, …)")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            if DEPLOYMENT_TEXT.search(node.value):
                found.append(f"{where} text {node.value[:60]!r}")
    return found


def test_no_label_lookup_or_sweep_restates_the_deployment_weight():
    """Report labels once said "w = 1.5" in nine places and the adherence table looked its column up as ``a[1.5]``:
    with ``DEPLOYMENT_WEIGHT`` moved, the tables would have named and picked the wrong weight."""
    files = [p for d in ("dial_trl", "recipes", "tools") for p in sorted((ROOT / d).rglob("*.py"))]
    restated = [line for p in files for line in _deployment_weight_restated(p)]
    assert restated == []


def test_library_defaults_equal_the_recipes_where_both_have_one(grpo_cfg):
    from dial_trl.policy import ode_decode
    from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT

    assert defaults(ode_decode)["cfg_weight"] == DEPLOYMENT_WEIGHT == grpo_cfg.eval.cfg_weight
    assert defaults(IntentFlowActor)["share_prefix"] is True  # every recipe's [G, K] batches share their scene
