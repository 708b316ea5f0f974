"""Flow samplers, path log-probs, replay and the TensorDict actor modules."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torch import nn

from dial_trl import flow_time, keys
from dial_trl.intents import NULL_INTENT
from dial_trl.policy.actor import DeploymentPolicy, IntentFlowActor
from dial_trl.policy.model import FlowPolicy, sinusoidal_embedding
from dial_trl.policy.normalizer import Normalizer
from dial_trl.policy.samplers import (
    gaussian_log_prob,
    guided_velocity,
    replay_step_log_prob,
    sample_chain,
    step_mean_std,
)


def tiny_policy(seed=0):
    torch.manual_seed(seed)
    norm = Normalizer(
        action_mean=torch.randn(20, 2),
        action_std=torch.rand(20, 2) + 0.5,
        state_mean=torch.zeros(16, 6),
        state_std=torch.ones(16, 6),
        speed_mean=torch.tensor([10.0]),
        speed_std=torch.tensor([5.0]),
    )
    return FlowPolicy(norm, dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")


def obs_td(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.STATE: torch.randn(*batch, 16, 6, generator=g),
            keys.INIT_SPEED: torch.rand(*batch, 1, generator=g) * 20,
            keys.ROUTE: torch.randint(0, 4, (*batch, 1), generator=g),
            keys.BEV: torch.randint(0, 256, (*batch, 3, 64, 64), generator=g, dtype=torch.uint8),
            keys.INTENT: torch.randint(0, 8, (*batch, 1), generator=g),
        },
        batch_size=batch,
    )


# ---------------------------------------------------------------- time convention and sampler maths
def test_time_convention_endpoints():
    a, eps = torch.randn(4, 20, 2), torch.randn(4, 20, 2)
    assert torch.equal(flow_time.interpolate(a, eps, torch.zeros(4)), a)  # t = 0 is data
    assert torch.equal(flow_time.interpolate(a, eps, torch.ones(4)), eps)  # t = 1 is noise
    grid = flow_time.time_grid(10)
    assert grid[0] == 1.0 and grid[-1] == 0.0 and (grid[1:] < grid[:-1]).all()
    t = torch.full((4,), 0.3)
    x = flow_time.interpolate(a, eps, t)
    v = flow_time.target_velocity(a, eps)
    assert torch.allclose(flow_time.predicted_data(x, t, v), a, atol=1e-6)
    assert torch.allclose(flow_time.predicted_noise(x, t, v), eps, atol=1e-6)


def test_training_time_distribution_is_reproducible_and_in_range():
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    t1 = flow_time.sample_training_time((1000,), generator=g1)
    assert torch.equal(t1, flow_time.sample_training_time((1000,), generator=g2))
    assert t1.min() >= 0.001 and t1.max() <= 1.0
    assert abs(float(t1.mean()) - (0.001 + 0.999 * 1.5 / 2.5)) < 0.03  # Beta(1.5, 1) mean 0.6


def test_sde_mean_and_std_match_hand_computation():
    x, v = torch.full((1, 20, 2), 0.5), torch.full((1, 20, 2), -0.2)
    t, tn, a = torch.tensor([0.6]), torch.tensor([0.5]), 0.7
    mean, std = step_mean_std("sde", x, t, tn, v, noise_level=a)
    sigma = a * math.sqrt(0.6 / 0.4)
    delta = 0.1
    want_mean = 0.5 * (1 - sigma**2 * delta / (2 * 0.6)) - delta * (-0.2) * (1 + sigma**2 * 0.4 / (2 * 0.6))
    assert torch.allclose(mean, torch.full_like(mean, want_mean), atol=1e-6)
    assert float(std) == pytest.approx(sigma * math.sqrt(delta), rel=1e-6)
    # at t = 1 the denominator uses t_1
    _, std1 = step_mean_std(
        "sde", x, torch.tensor([1.0]), torch.tensor([0.9]), v, noise_level=a, t_first=torch.tensor([0.9])
    )
    assert float(std1) == pytest.approx(a * math.sqrt(1.0 / 0.1) * math.sqrt(0.1), rel=1e-6)


def test_cps_mean_std_and_eta_zero_is_euler():
    x, v = torch.randn(3, 20, 2), torch.randn(3, 20, 2)
    t, tn = torch.full((3,), 0.7), torch.full((3,), 0.6)
    mean, std = step_mean_std("cps", x, t, tn, v, noise_level=0.5)
    x0, x1 = x - 0.7 * v, x + 0.3 * v
    assert torch.allclose(mean, 0.4 * x0 + 0.6 * math.cos(math.pi / 4) * x1, atol=1e-6)
    assert torch.allclose(std.reshape(-1), torch.full((3,), 0.6 * math.sin(math.pi / 4)))
    euler, _ = step_mean_std("ode", x, t, tn, v, noise_level=0.0)
    cps0, std0 = step_mean_std("cps", x, t, tn, v, noise_level=0.0)
    assert torch.allclose(cps0, euler, atol=1e-6) and (std0 == 0).all()


def test_per_step_log_prob_equals_torch_normal():
    x_next, mean = torch.randn(5, 20, 2), torch.randn(5, 20, 2)
    std = torch.rand(5, 1, 1) + 0.1
    want = torch.distributions.Normal(mean, std.expand_as(mean)).log_prob(x_next).sum(dim=(-1, -2))
    assert torch.allclose(gaussian_log_prob(x_next, mean, std), want, atol=1e-4)
    assert (gaussian_log_prob(x_next, mean, torch.zeros(5, 1, 1)) == 0).all()


def linear_velocity(x, t, intent, group):
    return 0.3 * x + 0.1 * intent.float()[:, None, None] + t[:, None, None]


def test_cps_with_eta_zero_reproduces_euler_chain():
    noise, intent, group = torch.randn(4, 20, 2), torch.arange(4), torch.arange(4)
    times = flow_time.time_grid(10)
    euler, lp_e = sample_chain(linear_velocity, noise, intent, group, times=times, sampler="ode", noise_level=0.0)
    cps, lp_c = sample_chain(linear_velocity, noise, intent, group, times=times, sampler="cps", noise_level=0.0)
    assert torch.allclose(euler, cps, atol=1e-5) and (lp_e == 0).all() and (lp_c == 0).all()


def test_last_cps_step_is_deterministic_and_excluded():
    noise, intent = torch.randn(6, 20, 2), torch.zeros(6, dtype=torch.long)
    times = flow_time.time_grid(10)
    chain, lp = sample_chain(
        linear_velocity, noise, intent, torch.arange(6), times=times, sampler="cps", noise_level=0.5
    )
    assert (lp[:, -1] == 0).all() and (lp[:, :-1] != 0).all() and torch.isfinite(lp).all()
    mean, std = step_mean_std(
        "cps",
        chain[:, -2],
        times[-2].expand(6),
        times[-1].expand(6),
        linear_velocity(chain[:, -2], times[-2].expand(6), intent, None),
        noise_level=0.5,
    )
    assert (std == 0).all() and torch.allclose(chain[:, -1], mean)


def test_cfg_weight_one_equals_conditional_and_combines_branches_otherwise():
    x, t = torch.randn(3, 20, 2), torch.full((3,), 0.5)
    c, g = torch.tensor([1, 2, 3]), torch.arange(3)
    assert torch.equal(
        guided_velocity(linear_velocity, x, t, c, g, cfg_weight=1.0, null_intent=NULL_INTENT),
        linear_velocity(x, t, c, g),
    )
    v_c = linear_velocity(x, t, c, g)
    v_n = linear_velocity(x, t, torch.full_like(c, NULL_INTENT), g)
    got = guided_velocity(linear_velocity, x, t, c, g, cfg_weight=2.5, null_intent=NULL_INTENT)
    assert torch.allclose(got, v_n + 2.5 * (v_c - v_n), atol=1e-6)


# ---------------------------------------------------------------- the model and its TensorDict modules
@pytest.mark.parametrize("sampler,noise_level", [("cps", 0.5), ("sde", 0.7)])
@pytest.mark.parametrize("cfg_weight", [1.0, 1.5, 2.0])
def test_replayed_log_probs_equal_stored_right_after_sampling(sampler, noise_level, cfg_weight):
    actor = IntentFlowActor(tiny_policy(), sampler=sampler, noise_level=noise_level, cfg_weight=cfg_weight)
    td = actor(obs_td((6,)), generator=torch.Generator().manual_seed(0))
    replayed = actor.get_dist(td).log_prob(td[keys.ACTION])
    ratio = torch.exp(replayed - td[keys.ACTION_LOG_PROB])
    assert torch.allclose(ratio, torch.ones_like(ratio), atol=1e-5)
    assert torch.allclose(actor.replay_step_log_prob(td), td[keys.STEP_LOG_PROB], atol=1e-3)


def test_actor_writes_documented_keys_and_shapes_for_b_and_bk_layouts():
    actor = IntentFlowActor(tiny_policy(), num_steps=10, share_prefix=False)  # obs_td: unrelated scenes
    for batch in [(5,), (3, 4)]:
        td = actor(obs_td(batch))
        assert td[keys.ACTION].shape == (*batch, 20, 2)
        assert td[keys.CHAIN].shape == (*batch, 11, 20, 2)
        assert td[keys.TIMES].shape == (*batch, 11)
        assert td[keys.STEP_LOG_PROB].shape == (*batch, 10)
        assert td[keys.ACTION_LOG_PROB].shape == batch
        # the action is the chain's endpoint, in metres
        norm = actor.policy.normalizer
        assert torch.allclose(td[keys.ACTION], norm.denormalize_action(td[keys.CHAIN][..., -1, :, :]), atol=1e-5)


def test_shared_prefix_equals_recomputing_per_rollout():
    policy = tiny_policy()
    scenes = obs_td((3,))
    grouped = scenes.unsqueeze(1).expand(3, 4).clone()
    grouped[keys.INTENT] = torch.randint(0, 8, (3, 4, 1))
    shared = IntentFlowActor(policy, share_prefix=True)
    separate = IntentFlowActor(policy, share_prefix=False)
    a = shared(grouped.clone(), generator=torch.Generator().manual_seed(1))
    b = separate(grouped.clone(), generator=torch.Generator().manual_seed(1))
    assert torch.allclose(a[keys.CHAIN], b[keys.CHAIN], atol=1e-5)
    assert torch.allclose(shared.replay_step_log_prob(a), separate.replay_step_log_prob(a), atol=1e-3)


def test_deterministic_exploration_runs_the_ode():
    actor = IntentFlowActor(tiny_policy())
    td = obs_td((4,))
    with set_interaction_type(InteractionType.DETERMINISTIC):
        out1 = actor(td.clone(), generator=torch.Generator().manual_seed(0))
        out2 = actor(td.clone(), generator=torch.Generator().manual_seed(0))
    assert (out1[keys.ACTION_LOG_PROB] == 0).all() and (out1[keys.NOISE_LEVEL] == 0).all()
    assert torch.equal(out1[keys.ACTION], out2[keys.ACTION])
    with pytest.raises(ValueError, match="deterministically"):
        actor.get_dist(out1)


def test_seeds_reproduce_samples_and_differ_across_seeds():
    actor = IntentFlowActor(tiny_policy())
    td = obs_td((4,))
    a = actor(td.clone(), generator=torch.Generator().manual_seed(5))[keys.ACTION]
    b = actor(td.clone(), generator=torch.Generator().manual_seed(5))[keys.ACTION]
    c = actor(td.clone(), generator=torch.Generator().manual_seed(6))[keys.ACTION]
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_null_intent_is_used_where_asked():
    policy = tiny_policy()
    calls = []
    real = policy.head.forward

    def spy(x, t, intent, prefix):
        calls.append(intent.clone())
        return real(x, t, intent, prefix)

    policy.head.forward = spy
    td = obs_td((2,))
    IntentFlowActor(policy, cfg_weight=2.0, num_steps=2)(td)
    assert all((c[2:] == NULL_INTENT).all() and (c[:2] != NULL_INTENT).all() for c in calls)
    calls.clear()
    DeploymentPolicy(policy, num_steps=2, unconditional=True)(obs_td((2,)))
    assert all((c == NULL_INTENT).all() for c in calls)


def test_path_log_prob_gradients_reach_every_trainable_parameter():
    policy = tiny_policy()
    actor = IntentFlowActor(policy, cfg_weight=1.5)
    td = actor(obs_td((4,)))
    lp = actor.get_dist(td).log_prob(td[keys.ACTION]).sum()
    lp.backward()
    no_grad = [
        n
        for n, p in policy.named_parameters()
        if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0) and not n.startswith("classifier")
    ]
    assert no_grad == []


def test_replay_uses_one_batched_network_call():
    policy = tiny_policy()
    actor = IntentFlowActor(policy, num_steps=10)
    td = actor(obs_td((3,)))
    n = {"calls": 0}
    real = policy.head.forward

    def count(*a):
        n["calls"] += 1
        return real(*a)

    policy.head.forward = count
    actor.replay_step_log_prob(td)
    assert n["calls"] == 1


def test_deployment_policy_uses_classifier_argmax_and_is_deterministic():
    policy = tiny_policy()
    dep = DeploymentPolicy(policy, num_steps=4, cfg_weight=1.5)
    td = dep(obs_td((5,)))
    assert torch.equal(td[keys.INTENT].reshape(-1), td[keys.INTENT_LOGITS].argmax(-1))
    again = dep(obs_td((5,)))
    assert torch.equal(td[keys.ACTION], again[keys.ACTION])


def test_an_unsure_classifier_abstains_to_the_unguided_null_decode():
    from dial_trl.policy.deployment import deploy, intent_logits, ode_decode

    policy = tiny_policy()
    td = obs_td((8,))
    obs = {k: td[k] for k in policy.observation_keys}
    top = intent_logits(policy, obs).softmax(-1).amax(-1)
    tau = float(top.median())
    sure = top >= tau
    assert 0 < int(sure.sum()) < 8  # both kinds of scene present
    dep = deploy(policy, obs, cfg_weight=1.5, num_steps=4, min_confidence=tau)
    argmax = intent_logits(policy, obs).argmax(-1)
    # reference, decoded separately: the classifier's intent with CFG where sure, NULL unguided (w = 1) elsewhere
    guided = ode_decode(policy, obs, argmax[:, None], cfg_weight=1.5, num_steps=4)[:, 0]
    null = ode_decode(policy, obs, torch.full((8, 1), NULL_INTENT), cfg_weight=1.0, num_steps=4)[:, 0]
    assert torch.equal(dep.intent, torch.where(sure, argmax, torch.full_like(argmax, NULL_INTENT)))
    torch.testing.assert_close(dep.trajectory[sure], guided[sure], atol=1e-5, rtol=0)
    torch.testing.assert_close(dep.trajectory[~sure], null[~sure], atol=1e-5, rtol=0)
    assert not torch.allclose(guided[~sure], null[~sure], atol=1e-3)  # abstaining changed those decodes
    # 0 (the default) never abstains: bit-identical to the plain deployment decode
    plain = deploy(policy, obs, cfg_weight=1.5, num_steps=4)
    assert torch.equal(
        deploy(policy, obs, cfg_weight=1.5, num_steps=4, min_confidence=0.0).trajectory, plain.trajectory
    )
    module = DeploymentPolicy(policy, num_steps=4, cfg_weight=1.5, min_confidence=tau)(obs_td((8,)))
    assert torch.equal(module[keys.INTENT].reshape(-1), dep.intent)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="min_confidence"):
            deploy(policy, obs, min_confidence=bad)
        with pytest.raises(ValueError, match="min_confidence"):
            DeploymentPolicy(policy, min_confidence=bad)


def test_replay_under_direct_function_matches_actor():
    policy = tiny_policy()
    actor = IntentFlowActor(policy)
    td = actor(obs_td((3,)))
    prefix = policy.encode({k: td[k] for k in policy.observation_keys})
    lp = replay_step_log_prob(
        lambda x, t, c, g: policy.velocity(prefix[g], x, t, c),
        td[keys.CHAIN],
        td[keys.INTENT].reshape(-1),
        torch.arange(3),
        times=td[keys.TIMES][0],
        sampler="cps",
        noise_level=0.5,
    )
    assert torch.allclose(lp, td[keys.STEP_LOG_PROB], atol=1e-3)


def test_normalizer_guards_constant_dimensions_and_round_trips():
    actions = torch.randn(100, 20, 2) * 3 + 1
    states = torch.randn(100, 16, 6)
    states[:, -1, :2] = 0.0  # the t = 0 position is always the origin
    norm = Normalizer.fit(actions, states, torch.rand(100) * 10)
    assert (norm.state_std[-1, :2] == 1.0).all() and torch.isfinite(norm.normalize_state(states)).all()
    assert torch.allclose(norm.denormalize_action(norm.normalize_action(actions)), actions, atol=1e-5)
    assert "normalizer.action_mean" in dict(
        FlowPolicy(norm, dim=32, encoder_depth=1, head_depth=1, conditioning="additive").state_dict()
    )


def test_unguided_rollouts_are_bit_identical_to_a_plain_cps_loop():
    """w = 1 must be exactly the conditional sampler (no NULL branch evaluated, nothing mixed in): a CPS loop
    written here from the flow spec, with the same noise draws, gives the same chain bit for bit."""
    import math

    from dial_trl import flow_time
    from dial_trl.intents import NULL_INTENT

    policy = tiny_policy()
    actor = IntentFlowActor(policy, sampler="cps", noise_level=0.5, num_steps=4, cfg_weight=1.0)
    td = actor(obs_td((3,)), generator=torch.Generator().manual_seed(7))
    g = torch.Generator().manual_seed(7)
    obs = obs_td((3,))
    with torch.no_grad():
        policy.eval()
        prefix = policy.encode({k: obs[k] for k in policy.observation_keys})
        intent = obs[keys.INTENT].reshape(-1)
        x = torch.randn(3, 20, 2, generator=g)
        times = flow_time.time_grid(4)
        eta = 0.5 * math.pi / 2
        for k in range(4):
            t, t2 = times[k].expand(3), times[k + 1].expand(3)
            v = policy.velocity(prefix, x, t, intent)
            x0 = x - t[:, None, None] * v
            x1 = x + (1 - t[:, None, None]) * v
            mean = (1 - t2[:, None, None]) * x0 + t2[:, None, None] * math.cos(eta) * x1
            std = t2[:, None, None] * math.sin(eta)
            x = mean if bool((std == 0).all()) else mean + std * torch.randn(x.shape, generator=g)
    assert NULL_INTENT not in intent.tolist()
    assert torch.allclose(td[keys.CHAIN][:, -1], x, atol=1e-6)
    before = IntentFlowActor(policy, sampler="cps", noise_level=0.5, num_steps=4)  # how the recipe built it before
    old = before(obs_td((3,)), generator=torch.Generator().manual_seed(7))
    assert torch.equal(old[keys.CHAIN], td[keys.CHAIN]) and torch.equal(old[keys.STEP_LOG_PROB], td[keys.STEP_LOG_PROB])
    guided = IntentFlowActor(policy, sampler="cps", noise_level=0.5, num_steps=4, cfg_weight=1.5)
    gtd = guided(obs_td((3,)), generator=torch.Generator().manual_seed(7))
    assert not torch.allclose(gtd[keys.CHAIN][:, -1], x, atol=1e-3)  # guidance changes the chain
    assert float(gtd[keys.CFG_WEIGHT][0]) == 1.5  # and is stored for replay


@pytest.mark.parametrize("conditioning", ["adaln", "adaln_token"])
def test_adaln_conditioning_learns_and_its_intent_changes_the_velocity(conditioning):
    from dial_trl.objectives.flow_matching import FlowMatchingLoss

    torch.manual_seed(0)
    policy = FlowPolicy(
        Normalizer.identity(), image_keys=(), dim=32, encoder_depth=1, head_depth=2, heads=2, conditioning=conditioning
    )
    td = obs_td((16,))
    td[keys.ACTION] = torch.randn(16, 20, 2)
    loss_fn = FlowMatchingLoss(policy, p_drop=0.0, p_scene_drop=0.0, classifier_trains_encoder=True)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        torch.manual_seed(1)  # the same noise and times every step: a fixed objective
        loss = loss_fn(td)["loss_flow"]
        first = float(loss) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.7 * first
    prefix = policy.encode({k: td[k] for k in policy.observation_keys})
    x, t = torch.randn(16, 20, 2), torch.full((16,), 0.5)
    v0 = policy.velocity(prefix, x, t, torch.zeros(16, dtype=torch.long))
    v1 = policy.velocity(prefix, x, t, torch.ones(16, dtype=torch.long))
    assert (v0 - v1).abs().max() > 1e-4  # the intent reaches the output through the modulated blocks
    assert v0.shape == (16, 20, 2)  # the intent token (adaln_token) is not an output waypoint


def test_each_conditioning_builds_only_its_own_modules():
    """A head holds the modules its conditioning uses and no others (an unused module would make checkpoints of
    one conditioning refuse to load into the same architecture built by the other recipe)."""
    heads = {
        c: {
            k.split(".")[1]
            for k in FlowPolicy(Normalizer.identity(), dim=16, conditioning=c).state_dict()
            if k.startswith("head.")
        }
        for c in ("additive", "adaln", "adaln_token")
    }
    common = {"action_in", "pos", "time_mlp", "intent", "out"}
    assert heads == {
        "additive": common | {"decoder"},
        "adaln": common | {"blocks"},
        "adaln_token": common | {"blocks", "intent_token"},
    }


def test_intent_token_is_read_by_the_blocks_and_alone_carries_the_intent():
    """adaln_token: with the adaLN path's intent embedding zeroed, the intent still reaches the velocity, and only
    through the separate token: the velocity equals a by-hand pass with the token prepended and dropped."""
    torch.manual_seed(0)
    policy = FlowPolicy(
        Normalizer.identity(), image_keys=(), dim=16, encoder_depth=1, head_depth=2, heads=2, conditioning="adaln_token"
    )
    head = policy.head
    with torch.no_grad():
        head.intent.weight.zero_()  # the additive/adaLN intent path carries nothing now
        for block in head.blocks:  # non-zero gates so every block acts (adaLN-Zero starts as the identity)
            nn.init.normal_(block.modulation[1].weight, std=0.1)
    prefix, x, t = torch.randn(4, 3, 16), torch.randn(4, 20, 2), torch.full((4,), 0.3)
    v = {c: head(x, t, torch.full((4,), c), prefix) for c in (0, 5)}
    assert (v[0] - v[5]).abs().max() > 1e-4
    cond = head.time_mlp(sinusoidal_embedding(t, 16))
    h = torch.cat(
        [head.intent_token(torch.full((4,), 5)).unsqueeze(1), head.action_in(x) + head.pos + cond[:, None]], 1
    )
    for block in head.blocks:
        h = block(h, cond, prefix)
    torch.testing.assert_close(v[5], head.out(h[:, 1:]), rtol=0, atol=1e-6)


def test_ode_decode_chunks_by_trajectories_and_gives_the_same_decodes():
    """``max_rows`` bounds the trajectories per network call (scenes x K, never below one scene); the decodes are
    the same as one big chunk (to matmul round-off: other chunk shapes may use other kernels)."""
    from dial_trl.policy.deployment import ode_decode

    policy = tiny_policy()
    obs = obs_td((10,))
    intents = torch.arange(8).repeat(2).expand(10, -1)  # K = 16
    noise = torch.randn(10, 16, 20, 2, generator=torch.Generator().manual_seed(1))
    rows = []
    real = policy.head.forward
    policy.head.forward = lambda x, t, c, p: (rows.append(x.shape[0]), real(x, t, c, p))[1]
    whole = ode_decode(policy, obs, intents, cfg_weight=1.5, noise=noise, num_steps=3, max_rows=10**6)
    assert set(rows) == {2 * 10 * 16}  # one chunk: conditional + NULL rows of every trajectory
    rows.clear()
    chunked = ode_decode(policy, obs, intents, cfg_weight=1.5, noise=noise, num_steps=3, max_rows=48)
    assert set(rows) == {2 * 3 * 16, 2 * 1 * 16}  # 48 // 16 = 3 scenes per chunk: 3, 3, 3, then 1
    assert torch.allclose(chunked, whole, atol=1e-5)
    rows.clear()
    ode_decode(policy, obs, intents, cfg_weight=1.5, noise=noise, num_steps=3, max_rows=5)
    assert set(rows) == {2 * 16}  # fewer rows than one scene's K: one scene at a time


# ---------------------------------------------------------------- the stochastic-step window (not in DIAL)
def test_a_window_over_the_whole_path_is_todays_sampler_and_replay_bit_for_bit():
    """W = N (every step that can draw noise: N − 1 for CPS) is the default path: same chain, log-probs, replay."""
    from dial_trl.policy.samplers import noise_window, stochastic_step_count

    policy = tiny_policy()
    assert noise_window("cps", 10, stochastic_step_count("cps", 10)) is None
    whole = IntentFlowActor(policy, sampler="cps", num_steps=10, share_prefix=False)  # obs_td: unrelated scenes
    windowed = IntentFlowActor(policy, sampler="cps", num_steps=10, noise_window=9, share_prefix=False)
    a = whole(obs_td((2, 3)), generator=torch.Generator().manual_seed(3))
    b = windowed(obs_td((2, 3)), generator=torch.Generator().manual_seed(3))
    for key in (keys.CHAIN, keys.STEP_LOG_PROB, keys.ACTION_LOG_PROB):
        assert torch.equal(a[key], b[key]), key
    assert keys.STOCHASTIC_STEPS not in b.keys()
    with torch.no_grad():
        assert torch.equal(whole.replay_step_log_prob(a), windowed.replay_step_log_prob(b))
    # an explicit all-steps mask replays exactly as no mask
    chain, intent, group = a[keys.CHAIN].reshape(6, 11, 20, 2), torch.zeros(6, dtype=torch.long), torch.arange(6)
    times = flow_time.time_grid(10)
    full = replay_step_log_prob(linear_velocity, chain, intent, group, times=times, sampler="cps", noise_level=0.5)
    masked = replay_step_log_prob(
        linear_velocity,
        chain,
        intent,
        group,
        times=times,
        sampler="cps",
        noise_level=0.5,
        stochastic_steps=torch.ones(10, dtype=torch.bool),
    )
    assert torch.equal(full, masked)


@pytest.mark.parametrize("sampler,size,start", [("cps", 2, 0), ("cps", 1, 5), ("sde", 3, 7), ("cps", 2, "random")])
def test_a_window_replays_to_its_stored_log_probs_and_covers_only_its_steps(sampler, size, start):
    actor = IntentFlowActor(
        tiny_policy(),
        sampler=sampler,
        noise_level=0.5,
        num_steps=10,
        noise_window=size,
        noise_window_start=start,
        share_prefix=False,  # obs_td: unrelated scenes
    )
    td = actor(obs_td((2, 4)), generator=torch.Generator().manual_seed(1))
    window = td[keys.STOCHASTIC_STEPS]
    assert window.shape == (2, 4, 10) and (window.sum(-1) == size).all()
    step_lp = td[keys.STEP_LOG_PROB]
    assert (step_lp[~window] == 0).all() and (step_lp[window] != 0).all()
    if start != "random":
        assert window[0, 0, start : start + size].all()
    with torch.no_grad():
        replayed = actor.get_dist(td).log_prob(td[keys.ACTION])
    assert torch.allclose(replayed, td[keys.ACTION_LOG_PROB], atol=1e-4)
    assert torch.allclose(actor.replay_step_log_prob(td), step_lp, atol=1e-3)


def test_a_random_window_is_drawn_from_the_sampling_generator():
    actor = IntentFlowActor(tiny_policy(), num_steps=10, noise_window=1, noise_window_start="random")

    def starts(seed):
        g = torch.Generator().manual_seed(seed)
        return [int(actor(obs_td((2,)), generator=g)[keys.STOCHASTIC_STEPS][0].nonzero()) for _ in range(12)]

    assert starts(0) == starts(0)  # reproducible from the seed
    assert len(set(starts(0))) > 1 and all(0 <= s <= 8 for s in starts(0))  # slides; CPS's last step never


def test_a_window_by_a_slow_reference_written_here():
    """One window (steps 2-3 of 6, CPS η = 0.5) written from the flow spec: Euler steps outside it, CPS Gaussians
    inside it, the path log-prob the float64 sum of the two window densities."""
    policy = tiny_policy()
    actor = IntentFlowActor(policy, sampler="cps", noise_level=0.5, num_steps=6, noise_window=2, noise_window_start=2)
    td = actor(obs_td((2,)), generator=torch.Generator().manual_seed(5))
    chain = td[keys.CHAIN]
    obs = obs_td((2,))
    times = flow_time.time_grid(6)
    angle = 0.5 * math.pi / 2
    total = torch.zeros(2, dtype=torch.float64)
    with torch.no_grad():
        policy.eval()
        prefix = policy.encode({k: obs[k] for k in policy.observation_keys})
        intent = obs[keys.INTENT].reshape(-1)
        for k in range(6):
            x, t, t2 = chain[:, k], float(times[k]), float(times[k + 1])
            v = policy.velocity(prefix, x, times[k].expand(2), intent)
            if k in (2, 3):
                x0, x1 = x - t * v, x + (1 - t) * v
                mean, std = (1 - t2) * x0 + t2 * math.cos(angle) * x1, t2 * math.sin(angle)
                z = (chain[:, k + 1].double() - mean.double()) / std
                total += (-0.5 * z**2).sum((-1, -2)) - 40 * math.log(std) - 20 * math.log(2 * math.pi)
            else:
                assert torch.allclose(chain[:, k + 1], x - (t - t2) * v, atol=1e-5), k  # an Euler step
    assert torch.allclose(td[keys.ACTION_LOG_PROB].double(), total, atol=1e-3)


def test_a_window_that_does_not_fit_is_refused():
    with pytest.raises(ValueError, match="9 steps that can draw noise"):
        IntentFlowActor(tiny_policy(), num_steps=10, noise_window=10)  # CPS: the last step is deterministic
    with pytest.raises(ValueError, match="cannot start at step 8"):
        IntentFlowActor(tiny_policy(), num_steps=10, noise_window=2, noise_window_start=8)
    with pytest.raises(ValueError, match="stochastic sampler"):
        IntentFlowActor(tiny_policy(), sampler="ode", noise_level=0.0, noise_window=2)
