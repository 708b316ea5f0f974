"""The library's defaults are the recommended setup: every class a recipe builds, built with no arguments, has
the settings of the recipe's default preset. Someone composing the pieces gets what the recipes measured."""

import inspect

import pytest

from dial_trl.collectors import MultiIntentCollector, group_layout
from dial_trl.envs import SceneBanditEnv
from dial_trl.objectives import FlowMatchingLoss, MultiIntentGRPOLoss
from dial_trl.policy import FlowPolicy, IntentFlowActor, deploy
from dial_trl.rewards.rfs import make_reward_fn
from dial_trl.runtime.config import parse_config
from recipes import grpo_multi_intent, sft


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
    assert group_layout(g.strategy, g.num_intents, g.group_size) == (8, 2)  # C = 8, S = K / C = 16 / 8 (DIAL §4.1)
    env = defaults(SceneBanditEnv.__init__)
    assert (env["num_scenes"], env["group_size"]) == (g.scenes_per_batch, g.group_size)  # DIAL §4.1: 4 x 16
    r = defaults(make_reward_fn)
    assert (r["variant"], r["floor"]) == (grpo_cfg.reward.variant, grpo_cfg.reward.floor)


def test_deploy_defaults_are_the_recipes_evaluation_decode(sft_cfg, grpo_cfg):
    d = defaults(deploy)
    assert d["cfg_weight"] == sft_cfg.eval.cfg_weight == grpo_cfg.eval.cfg_weight
    assert d["num_steps"] == sft_cfg.eval.num_steps == grpo_cfg.eval.num_steps
