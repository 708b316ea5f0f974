"""TensorDict key names and shapes: the one source of truth for every module, loss, collector and dataset.

The frame keys are the public schema of the embedded benchmark and of converted WOD-E2E data (they are also the
LeRobot feature names). ``*`` is any batch shape ([B], [B, K], [G, K], ...). Units: metres, seconds, m/s, in the
ego frame at t = 0 (+x forward, +y left).

=====================================  ===================  ======================================================
key                                    shape / dtype        meaning
=====================================  ===================  ======================================================
``observation.state``                  [*, 16, 6] float32   past ego states at 4 Hz, -3.75 ... 0 s: x, y, vx, vy,
                                                            ax, ay (WOD-E2E ``past_states``)
``observation.init_speed``             [*, 1] float32       ego speed at t = 0 (m/s)
``observation.route``                  [*, 1] int64         routing command, :class:`dial_trl.intents.Route`
``observation.images.bev``             [*, 3, H, W] uint8   bird's-eye-view raster (the benchmark's "camera";
                                                            :mod:`dial_trl.benchmark.bev`); uint8 0-255 in memory,
                                                            float32 in [0, 1] also accepted by the model
``action``                             [*, 20, 2] float32   future positions at 0.25 ... 5.0 s (4 Hz); the logged
                                                            future in datasets, the sampled trajectory in rollouts
``intent``                             [*, 1] int64         driving intent, :class:`dial_trl.intents.Intent`
                                                            (NULL = 8 only as a conditioning input)
``rater.trajectories``                 [*, 3, 20, 2] f32    rater trajectories, padded as WOD-E2E (RFS pool only)
``rater.scores``                       [*, 3] float32       rater labels 0-10 (RFS pool only)
``rater.mask``                         [*, 3] bool          False on padding raters (fewer than 3 rated ones;
                                                            stored as int64 0/1, all-True when a dataset has none)
``episode_index``                      [*] int64            LeRobot episode = sequence; its id is in
                                                            ``meta/dial_sequences.json`` (``dial_trl.data``)
=====================================  ===================  ======================================================

Keys written by the flow actor (:mod:`dial_trl.policy.actor`), N = number of denoising steps:

=====================================  ===================  ======================================================
``flow.chain``                         [*, N+1, 20, 2] f32  x_0 (noise, t = 1) ... x_N (data, t = 0), normalised
                                                            action space
``flow.times``                         [*, N+1] float32     the time grid t_0 = 1 > ... > t_N = 0
``flow.step_log_prob``                 [*, N] float32       per-step Gaussian log-prob; 0 at deterministic steps
``action_log_prob``                    [*] float32          path log-prob: sum over stochastic steps (TorchRL
                                                            convention ``<out_key>_log_prob``)
``flow.noise_level``                   [*] float32          sampler noise level (a for SDE, eta for CPS; 0 = ODE)
``flow.cfg_weight``                    [*] float32          CFG weight w used while sampling (1 = no guidance)
``intent_logits``                      [*, 8] float32       intent classifier logits (deployment policy)
=====================================  ===================  ======================================================

Keys written by the scene env and the grouped collector:

=====================================  ===================  ======================================================
``reward``                             [*, 1] float32       training reward (shaped RFS by default)
``rfs``                                [*, 1] float32       standard WOD-E2E RFS of the action
``rfs_inside``                         [*, 1] bool          inside a rater trust region at both anchors
``group_id``                           [*] int64            one id per scene group (GRPO normalises within it)
``sample_index``                       [*] int64            index of the rollout within its intent (0 ... S-1)
``advantage``                          [*, 1] float32       group-relative advantage (DIAL eq. (3)); one shape,
                                                            checked by the GRPO loss (TorchRL's, so ClipPPOLoss
                                                            reads it per sample)
=====================================  ===================  ======================================================
"""

from __future__ import annotations

# Frame schema (datasets and envs).
STATE = "observation.state"
INIT_SPEED = "observation.init_speed"
ROUTE = "observation.route"
BEV = "observation.images.bev"
ACTION = "action"
INTENT = "intent"
RATER_TRAJECTORIES = "rater.trajectories"
RATER_SCORES = "rater.scores"
RATER_MASK = "rater.mask"
EPISODE_INDEX = "episode_index"
#: Per training frame, True for a counterfactual demonstration (another maneuver from a logged state), False for
#: the logged driver; set at load time, not stored in the datasets.
COUNTERFACTUAL = "demo.counterfactual"
#: Per training frame, True where its rule-derived intent lies near a labeller boundary
#: (:func:`dial_trl.intents.ambiguous_labels`); such frames train the flow head's NULL branch only. Set at load
#: time (``recipes/sft.py --data.label_margin``), not stored in the datasets; absent means none.
AMBIGUOUS_INTENT = "demo.ambiguous_intent"
#: Optional inputs of :class:`dial_trl.objectives.FlowMatchingLoss`: the batch's randomness drawn by the caller
#: (multi-process training draws it for the global batch and keeps its slice): flow time [B], noise [B, T, 2],
#: the uniform [B] compared with p_drop, and the intent loss's denominator (logged frames per rank).
FLOW_TIME = "flow.time"
FLOW_NOISE = "flow.noise"
FLOW_DROP_UNIFORM = "flow.drop_uniform"
FLOW_INTENT_DENOMINATOR = "flow.intent_denominator"

# Flow actor outputs.
CHAIN = "flow.chain"
TIMES = "flow.times"
STEP_LOG_PROB = "flow.step_log_prob"
ACTION_LOG_PROB = "action_log_prob"
NOISE_LEVEL = "flow.noise_level"
#: [*, N] bool: the steps of the path that drew noise (the stochastic-step window, dial_trl.policy.samplers);
#: absent when every step did
STOCHASTIC_STEPS = "flow.stochastic_steps"
CFG_WEIGHT = "flow.cfg_weight"
INTENT_LOGITS = "intent_logits"

# Env / collector / loss.
REWARD = "reward"
RFS = "rfs"
RFS_INSIDE = "rfs_inside"
GROUP_ID = "group_id"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
# Per-scene entries the scene env emits beside the observation (scene intents for the single-intent strategies).
SCENE_GT_INTENT = "scene.gt_intent"
SCENE_TOP_RATER_INTENT = "scene.top_rater_intent"
SCENE_INDEX = "scene.index"
SAMPLE_INDEX = "sample_index"
ADVANTAGE = "advantage"
#: Per sample: its group's rewards are all equal (written with the advantage; such samples are left out of the update).
ZERO_SPREAD = "zero_spread"

# Shapes of the WOD-E2E frame (DIAL §3: 20 waypoints at 4 Hz over 5 s).
PAST_STEPS = 16
STATE_DIM = 6
FUTURE_STEPS = 20
WAYPOINT_DIM = 2
NUM_RATERS = 3
WAYPOINT_HZ = 4.0

#: The observation keys the default model reads, besides image features.
OBSERVATION_KEYS: tuple[str, ...] = (STATE, INIT_SPEED, ROUTE)

#: Per-sample shapes of the frame keys (the table above, without the batch dims ``*``).
FRAME_SHAPES: dict[str, tuple[int, ...]] = {
    STATE: (PAST_STEPS, STATE_DIM),
    INIT_SPEED: (1,),
    ROUTE: (1,),
    ACTION: (FUTURE_STEPS, WAYPOINT_DIM),
    INTENT: (1,),
}


def check_frame_shapes(td: object, names: tuple[str, ...] | list[str], batch_dims: int) -> None:
    """Refuse, naming the key, a frame entry of ``td`` whose per-sample shape is not :data:`FRAME_SHAPES`'
    (after ``batch_dims`` batch dims; a ``(1,)`` entry may also be a plain scalar per sample). A LeRobot
    ``delta_timestamps`` batch stacks several frames per sample (``action [B, T, 20, 2]``), where each of these
    frames already holds the whole past and future."""
    for name in names:
        want = FRAME_SHAPES.get(name)
        value = td.get(name, None)
        if want is None or value is None:
            continue
        got = tuple(value.shape[batch_dims:])
        if got != want and not (want == (1,) and got == ()):  # a scalar per sample may leave out its trailing 1
            raise ValueError(
                f"{name!r} is {tuple(value.shape)} for a batch of {tuple(value.shape[:batch_dims])}: each sample's "
                f"{name} is {want} (dial_trl.keys). A LeRobotDataset loaded with delta_timestamps stacks frames, "
                "but a frame here already holds the 16 past states and the 20-waypoint future: load it without "
                "delta_timestamps"
            )
