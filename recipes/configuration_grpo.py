"""The configuration of recipes/grpo_multi_intent.py (DIAL §3.2–3.4, §4.1): one dataclass per config group,
``--<group>.<field>`` on the command line. Each field's default is the recommended setup and its help cites the
paper section, or says "not in DIAL" and names the report that measured it; the library classes take the same
values as plain arguments."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from dial_trl.collectors.multi_intent import STRATEGIES, split_group
from dial_trl.flow_time import NUM_STEPS
from dial_trl.objectives.grpo import ADVANTAGE_EPS, CLIP_EPSILON, KL_COEF, KL_DELTA_CLAMP
from dial_trl.policy.guidance import DEPLOYMENT_WEIGHT
from dial_trl.policy.model import KERNELS, KERNELS_HELP
from dial_trl.policy.samplers import noise_window
from dial_trl.precision import PRECISION_HELP, PRECISIONS
from dial_trl.rewards.rfs import REWARD_VARIANTS
from dial_trl.runtime.config import RUN_OPTION_FIELDS, ConfigError, RunConfig, group, option

#: Settings a resume may change (with --run.resume_override NAME): none alters what an iteration computes (the LR
#: is constant, so the total number of iterations only moves the end).
#: init.*: a moved SFT checkpoint or dataset (the data's content hash is verified against the run's own on resume;
#: the weights and the frozen reference come from the run's checkpoint)
RESUME_OVERRIDABLE = ("optim.iterations", "eval.every", "init.sft_checkpoint", "init.dataset", *RUN_OPTION_FIELDS)
PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "grpo"  # the --preset YAML files


@dataclasses.dataclass
class GRPORunConfig(RunConfig):
    log_every: int = option(1, "log training metrics every N iterations", ge=1)
    checkpoint_every: int = option(20, "checkpoint every N iterations (and at the end, and on Ctrl-C)", ge=1)


@dataclasses.dataclass
class InitConfig:
    sft_checkpoint: str = option(
        "runs/sft/default/checkpoints/last.pt", "SFT checkpoint to start from (and the frozen reference)"
    )
    dataset: str = option("", "benchmark directory (default: the one the SFT run trained on)")


@dataclasses.dataclass
class GroupsConfig:
    """How the K samples of a scene group are assigned intents (DIAL §3.2, §4.4)."""

    strategy: str = option(
        "multi",
        "intent assignment per group (DIAL §4.4); 'none': every sample NULL, the plain Flow-GRPO control",
        choices=STRATEGIES,
    )
    num_intents: int = option(
        8, "C, intents per group for 'multi' (DIAL §3.2: 8); single-intent strategies draw from the first C", ge=1, le=8
    )
    group_size: int = option(
        16,
        "K samples per scene group: S = K / C for 'multi' (DIAL main: C = 8, S = 2), "
        "S = K for single-intent strategies (DIAL §4.4, same K)",
        ge=1,
    )
    scenes_per_batch: int = option(4, "scene groups per iteration (DIAL §4.1: batch size 4)", ge=1)

    def layout(self) -> tuple[int, int]:
        """(C, S) of this strategy."""
        return split_group(self.strategy, self.num_intents, self.group_size)

    def check(self) -> list[str]:
        if self.strategy == "multi" and self.group_size % self.num_intents:
            return [
                f"--groups.group_size {self.group_size} must be a multiple of --groups.num_intents "
                f"{self.num_intents} for 'multi' (S = K / C samples per intent)"
            ]
        return []


@dataclasses.dataclass
class SamplerConfig:
    """The stochastic rollout sampler whose path log-probability GRPO optimises (DIAL §3.3)."""

    kind: str = option("cps", "stochastic sampler for rollouts (DIAL §4.1: CPS)", choices=("cps", "sde"))
    noise_level: float = option(0.5, "CPS eta (DIAL §4.1: 0.5)", gt=0.0)
    num_steps: int = option(NUM_STEPS, "denoising steps of a rollout (DIAL §4.1)", ge=1)
    cfg_weight: float = option(
        1.0,
        "CFG weight w of the rollouts: guided velocity v_null + w (v_c - v_null); the stored and replayed path "
        "log-probs are those of the guided chain (DIAL §4.1 'multi-intent CFG GRPO'); 1, no guidance, the default: "
        "the rollouts are the pure intent-conditional proposals of DIAL §3.4 (guided rollouts trained no faster "
        "in the sweep of reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
    )
    cfg_slope: float = option(
        0.0,
        "slope a of the intent-adaptive rollout weight w + a*(max_j p_j - p_c) (dial_trl.policy.guidance): intents "
        "the classifier finds unlikely on a scene are guided harder; each sample's weight is stored for replay. 0: "
        "the fixed weight w (not in DIAL; a > 0 keeps diversity but costs RFS, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
    )
    window: int = option(
        0,
        "W: denoising steps that draw noise; the others are ODE steps and the path log-prob, the ratio, the k3 KL "
        "and the replay cover the window only (about W/N of the replay cost; dial_trl.policy.samplers). 0: every "
        "step (DIAL §3.4)",
        ge=0,
    )
    window_start: int = option(0, "the window's first step (0: from t = 1, the noisiest)", ge=0)
    window_random: bool = option(
        False, "draw the window's position anew for every batch instead of window_start (a sliding window)"
    )

    def check(self) -> list[str]:
        if not self.window:
            alone = [
                f"--sampler.{n}"
                for n, on in (("window_start", self.window_start), ("window_random", self.window_random))
                if on
            ]
            return (
                [f"{' and '.join(alone)} need --sampler.window W (without it every step draws noise)"] if alone else []
            )
        try:
            noise_window(self.kind, self.num_steps, self.window, 0 if self.window_random else self.window_start)
        except ValueError as err:
            return [f"--sampler.window {self.window}: {err}"]
        return []


@dataclasses.dataclass
class RewardConfig:
    variant: str = option("main", "training reward (DIAL Table 4)", choices=tuple(REWARD_VARIANTS))
    floor: bool = option(True, "apply the floor of 4 outside every trust region to the shaped reward")


@dataclasses.dataclass
class GRPOLossConfig:
    """The clipped path-ratio objective with a k3 KL to the frozen SFT reference (DIAL §3.4)."""

    clip_epsilon: float = option(CLIP_EPSILON, "PPO clip on the path ratio (DIAL §4.1: 0.2)", gt=0.0)
    kl_to_ref_coeff: float = option(
        KL_COEF, "beta of the k3 path-KL to the SFT reference, TorchRL's GRPOLoss name (DIAL §4.1: 0.002)", ge=0.0
    )
    advantage_eps: float = option(ADVANTAGE_EPS, "added to the group's reward std before dividing (DIAL §3.4)", gt=0.0)
    kl_delta_clamp: float = option(
        KL_DELTA_CLAMP, "clamp of log(pi_ref / pi) inside the k3 term (a numerical guard, not in DIAL)", gt=0.0
    )


@dataclasses.dataclass
class GRPOOptimConfig:
    iterations: int = option(
        200, "GRPO iterations (collect + update); the time of one on 2 cores is in reports/perf.md", ge=1
    )
    lr: float = option(
        1e-5,
        "constant Adam learning rate; DIAL's 5e-7 is for a billion-parameter VLA, this one is "
        "sized for the default flow head of dial_trl/policy/model.py (clip fraction stays moderate)",
        gt=0.0,
    )
    betas: tuple[float, float] = option((0.9, 0.999), "Adam betas (torch defaults)", ge=0.0, le=1.0)
    eps: float = option(1e-8, "Adam epsilon (torch default)", gt=0.0)
    weight_decay: float = option(0.0, "Adam (L2) weight decay", ge=0.0)
    update_epochs: int = option(1, "passes over each collected batch", ge=1)
    minibatches: int = option(2, "minibatches per pass (groups are never split: at most one per scene group)", ge=1)
    microbatch: int = option(
        0,
        "samples per backward pass within a minibatch (gradient accumulation; advantages are computed on whole "
        "groups first), so a group of K samples need not fit on the device at once (not in DIAL); 0: the whole "
        "minibatch in one pass",
        ge=0,
    )
    grad_clip: float = option(1.0, "gradient-norm clip", gt=0.0)


@dataclasses.dataclass
class GRPOEvalConfig:
    """Standard RFS of the deployment decode on the pool; the best held-out checkpoint is selected (DIAL §4.2)."""

    every: int = option(20, "evaluate every N iterations (and at 0 and the end)", ge=1)
    decode: str = option(
        "auto",
        "the deployed decode scored and selected on: 'classifier', the classifier's intent with CFG (DIAL §3.1); "
        "'null', the NULL intent without guidance (how ordinary SFT deploys); 'auto': 'null' for a model trained "
        "without intents and for the plain Flow-GRPO control ('none', whose NULL rollouts train that branch), "
        "'classifier' otherwise",
        choices=("auto", "classifier", "null"),
    )
    cfg_weight: float = option(
        DEPLOYMENT_WEIGHT, "CFG weight of the deployment decode at evaluation (not in DIAL)", ge=0.0
    )
    num_steps: int = option(NUM_STEPS, "ODE denoising steps of the deployment decode (DIAL §4.1)", ge=1)
    adherence_weights: tuple[float, ...] = option(
        (DEPLOYMENT_WEIGHT,),
        "CFG weights at which intent adherence is measured on the held-out frames at every evaluation (empty: "
        "off); default the deployment weight only: the full sweep (dial_trl.evaluation.adherence.ADHERENCE_WEIGHTS) "
        "cost more than the rest of an evaluation (reports/perf.md), and recipes/report.py measures it on every "
        "final checkpoint",
        ge=0.0,
    )
    test_split: bool = option(
        True,
        "also score the build's test split at every evaluation, where the build has one (dial_trl.splits; not in "
        "DIAL); checkpoints are selected on the held-out split either way. false: the test split is never read",
    )
    adherence_slopes: tuple[float, ...] = option(
        (),
        "slopes a of the intent-adaptive CFG weight w + a*(max_j p_j - p_c) (dial_trl.policy.guidance) at which "
        "adherence is also measured at every evaluation, at the deployment weight (default: off; recipes/report.py "
        "measures it on every final checkpoint)",
        ge=0.0,
    )


def null_decode(decode: str, strategy: str, unconditional: bool) -> bool:
    """Whether the evaluation decodes with the NULL intent (``--eval.decode``; 'auto' as its help says)."""
    if decode == "classifier" and unconditional:
        raise ConfigError("--eval.decode classifier needs an intent model; this SFT checkpoint has no intents")
    return decode == "null" or (decode == "auto" and (unconditional or strategy == "none"))


@dataclasses.dataclass
class GRPOConfig:
    preset: str = option("default", "the preset these values started from (recorded; set it with --preset)")
    seed: int = option(0, "seed of scene order, sampling noise and the random strategy")
    precision: str = option("fp32", PRECISION_HELP, choices=PRECISIONS)
    kernels: str = option("exact", KERNELS_HELP, choices=KERNELS)
    run: GRPORunConfig = group(GRPORunConfig)
    init: InitConfig = group(InitConfig)
    groups: GroupsConfig = group(GroupsConfig)
    sampler: SamplerConfig = group(SamplerConfig)
    reward: RewardConfig = group(RewardConfig)
    loss: GRPOLossConfig = group(GRPOLossConfig)
    optim: GRPOOptimConfig = group(GRPOOptimConfig)
    eval: GRPOEvalConfig = group(GRPOEvalConfig)
