"""The configuration of recipes/sft.py (DIAL §3.1, §4.1): one dataclass per config group, ``--<group>.<field>`` on
the command line. Each field's default is the recommended setup and its help cites the paper section, or says "not
in DIAL" and names the report that measured it; the library classes take the same values as plain arguments."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

from dial_trl import keys
from dial_trl.evaluation.adherence import ADHERENCE_WEIGHTS
from dial_trl.flow_time import NUM_STEPS, TIME_ALPHA, TIME_BETA, TIME_MIN
from dial_trl.objectives.flow_matching import DEFAULT_P_DROP, DEFAULT_P_SCENE_DROP
from dial_trl.policy.encoders import ENCODER_MODES, LORA_TARGETS, ImageEncoderSpec
from dial_trl.policy.guidance import ADAPTIVE_SLOPE, DEPLOYMENT_WEIGHT
from dial_trl.policy.model import CONDITIONINGS, KERNELS, KERNELS_HELP, RECIPE_CONDITIONING
from dial_trl.policy.vla import ARCHITECTURE_DEFAULTS as VLA_ARCHITECTURE
from dial_trl.policy.vla import POLICY_KINDS, VLA_LORA_TARGETS, VLA_MODES, VLA_POLICY
from dial_trl.precision import PRECISION_HELP, PRECISIONS
from dial_trl.runtime.config import RUN_OPTION_FIELDS, RunConfig, group, option

#: Settings a resume may change (with --run.resume_override NAME): they do not alter what the steps compute, except
#: ``optim.steps``, which moves the end of the cosine schedule (the LR from the resume point on follows the new
#: horizon).
#: data.dataset: a moved dataset (its content hash is verified against the checkpoint's on every resume)
RESUME_OVERRIDABLE = ("optim.steps", "eval.every", "data.dataset", *RUN_OPTION_FIELDS)
PRESETS_DIR = Path(__file__).resolve().parent / "configs" / "sft"  # the --preset YAML files


@dataclasses.dataclass
class DataConfig:
    dataset: str = option("datasets/highway_e2e", "benchmark directory (built on first use when missing)")
    dataset_preset: str = option("default", "benchmark preset to build when the dataset is missing")
    image_keys: tuple[str, ...] = option((keys.BEV,), "image features the scene encoder reads")
    counterfactual: bool = option(
        True,
        "also train on the build's counterfactual demonstrations when it has them (a *-cf benchmark preset; "
        "never for the ordinary-SFT baseline, which imitates the logged driver only)",
    )
    intent_balance: float = option(
        0.0,
        "sample training frames with weight (intent frequency)^-b: 0 = as logged, 1 = every intent equally often",
        ge=0.0,
        le=1.0,
    )
    label_margin: float = option(
        0.0,
        "train frames whose intent label lies within this relative margin of a labeller threshold on the NULL "
        "branch only (dial_trl.intents.ambiguous_labels; 0 = off; not in DIAL)",
        ge=0.0,
        le=0.9,
    )

    def check(self) -> list[str]:
        return [] if self.image_keys else ["--data.image_keys needs at least one image feature"]


@dataclasses.dataclass
class EncoderConfig:
    """Every camera's image encoder (dial_trl/policy/encoders.py); DIAL's backbone is a pretrained VLA (DIAL §4.1)."""

    backend: str = option(
        "tiny_cnn",
        "'tiny_cnn' (a small CNN trained from scratch: the embedded benchmark's), 'torchvision:<name>' (e.g. "
        "torchvision:resnet18), 'timm:<name>' or 'hf:<model type>' (e.g. hf:dinov2, hf:siglip_vision_model; the "
        "last two need the [vision] extra): a backbone's feature map or patch tokens as tokens",
    )
    weights: str = option(
        "",
        "local backbone weights, nothing is downloaded: a state-dict file (torchvision, timm) or a save_pretrained "
        "directory (hf); empty: random init",
    )
    mode: str = option(
        "trainable",
        "'trainable', 'frozen' (backbone fixed, in eval mode; projection and positions learn), 'last_k' or "
        "'lora' (timm, hf: low-rank adapters only)",
        choices=ENCODER_MODES,
    )
    last_k: int = option(1, "backbone stages or blocks left trainable under --model.encoder.mode last_k", ge=1)
    grid: int = option(4, "tokens per image: grid x grid", ge=1)
    config: dict[str, Any] = option(
        {}, "backbone config overrides, a mapping (timm: create_model arguments; hf: config fields), e.g. '{depth: 2}'"
    )
    lora_rank: int = option(8, "LoRA rank under --model.encoder.mode lora", ge=1)
    lora_targets: str = option(LORA_TARGETS, "comma-separated names of the linear layers LoRA adapts")
    grad_checkpointing: bool = option(False, "recompute a trainable timm or hf backbone's activations in backward")
    cache_dir: str = option(
        "",
        "under --model.encoder.mode frozen: a directory keeping each frame's backbone features, keyed by the weights "
        "and the image bytes, reused by GRPO and evaluation from this checkpoint (dial_trl/policy/feature_cache.py; "
        "not in DIAL); empty: none",
    )

    def check(self) -> list[str]:
        try:
            ImageEncoderSpec(**dataclasses.asdict(self))
        except ValueError as err:
            return [f"--model.encoder: {err}"]
        return []


@dataclasses.dataclass
class VLAConfig:
    """LeRobot's SmolVLA as the policy under --model.policy smolvla (dial_trl/policy/vla.py, docs/vla.md): DIAL
    fine-tunes a VLA with a flow-matching action expert (DIAL §4.1). The architecture fields are SmolVLA's own
    defaults; a --model.vla.weights directory must have been saved with the same."""

    vlm: str = option(
        "",
        "local SmolVLM save_pretrained directory: its config.json (the architecture) and tokenizer/processor files; "
        "nothing is downloaded",
    )
    weights: str = option(
        "",
        "local SmolVLA policy directory (config.json + model.safetensors, e.g. a copy of lerobot/smolvla_base); "
        "empty: random initialisation",
    )
    build_tiny: bool = option(
        False,
        "write a tiny random SmolVLM config and tokenizer at --model.vla.vlm when it is missing (CPU smoke runs "
        "and tests; dial_trl.policy.vla.write_tiny_smolvlm)",
    )
    mode: str = option(
        "expert",
        "'expert' (the VLM frozen, the action expert and projections trained: SmolVLA's default), 'lora' (plus "
        "low-rank adapters on the VLM's language layers) or 'full'",
        choices=VLA_MODES,
    )
    lora_rank: int = option(8, "LoRA rank under --model.vla.mode lora", ge=1)
    lora_targets: str = option(VLA_LORA_TARGETS, "comma-separated names of the VLM linear layers LoRA adapts")
    grad_checkpointing: bool = option(False, "recompute each VLM pass and each action-expert call in backward")
    num_vlm_layers: int = option(
        VLA_ARCHITECTURE["num_vlm_layers"], "VLM layers kept (the first N; SmolVLA's default)", ge=1
    )
    num_expert_layers: int = option(
        VLA_ARCHITECTURE["num_expert_layers"], "action-expert layers (<= 0: as many as the VLM's; SmolVLA's default)"
    )
    self_attn_every_n_layers: int = option(
        VLA_ARCHITECTURE["self_attn_every_n_layers"],
        "every n-th expert layer self-attends over prefix and suffix, the others cross-attend (SmolVLA's default)",
    )
    expert_width_multiplier: float = option(
        VLA_ARCHITECTURE["expert_width_multiplier"], "action-expert width over the VLM's (SmolVLA's default)", gt=0.0
    )
    attention_mode: str = option(VLA_ARCHITECTURE["attention_mode"], "SmolVLA's attention mode (its default)")
    max_action_dim: int = option(
        VLA_ARCHITECTURE["max_action_dim"],
        "action channels of the expert's projections; the 2 waypoint channels are zero-padded (SmolVLA's default)",
        ge=keys.WAYPOINT_DIM,
    )


@dataclasses.dataclass
class ModelConfig:
    """Sized for 2 CPU cores; DIAL's backbone is a multi-billion-parameter VLA (DIAL §4.1)."""

    policy: str = option(
        "flow",
        "'flow' (the scene encoder and flow head of dial_trl/policy/model.py) or 'smolvla' (LeRobot's SmolVLA with "
        "an intent embedding in its action expert, --model.vla.*; DIAL §4.1's kind of model)",
        choices=POLICY_KINDS,
    )

    dim: int = option(128, "token width", ge=1)
    encoder_depth: int = option(2, "prefix transformer layers", ge=1)
    head_depth: int = option(3, "suffix (flow head) transformer layers", ge=1)
    heads: int = option(4, "attention heads", ge=1)
    conditioning: str = option(
        RECIPE_CONDITIONING,
        "how the flow head takes time + intent: 'adaln' modulates every suffix block (adaLN-Zero, as DiT and "
        "pi0.5's action expert), 'additive' adds it to the action tokens once, 'adaln_token' adds a separate intent "
        "token (not in DIAL; adaln steers best, reports/notes/2026-12-17-intents-that-steer.md)",
        choices=CONDITIONINGS,
    )
    encoder: EncoderConfig = group(EncoderConfig, "the image encoder of every camera")
    vla: VLAConfig = group(VLAConfig, "the SmolVLA policy of --model.policy smolvla")

    def check(self) -> list[str]:
        errors = (
            [f"--model.dim {self.dim} must be divisible by --model.heads {self.heads}"] if self.dim % self.heads else []
        )
        if self.policy == VLA_POLICY and not self.vla.vlm:
            errors.append(
                "--model.policy smolvla needs --model.vla.vlm DIR (a local SmolVLM save_pretrained directory)"
            )
        return errors


@dataclasses.dataclass
class LossConfig:
    """Intent-conditioned flow matching with CFG dropout plus the intent classifier (DIAL §3.1)."""

    unconditional: bool = option(False, "ordinary SFT baseline: never condition on intents (DIAL §4.2)")
    p_drop: float = option(
        DEFAULT_P_DROP,
        "CFG dropout of the intent to NULL; DIAL gives none, 0.1 is common practice (Ho & Salimans 2022)",
        ge=0.0,
        le=1.0,
    )
    p_scene_drop: float = option(
        DEFAULT_P_SCENE_DROP,
        "share of frames that keep their intent but train the flow head on a zero prefix (no scene), so the intent "
        "alone must carry the maneuver (0 = off; not in DIAL; more diversity at equal RFS, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
        le=1.0,
    )
    intent_coef: float = option(0.5, "weight of the intent classifier's cross-entropy", ge=0.0)
    classifier_trains_encoder: bool = option(
        False,
        "whether the intent classifier's cross-entropy also trains the shared scene encoder (true: DIAL §3.1's "
        "joint training); false reads a detached prefix (not in DIAL; more adherence and RFS, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
    )
    time_alpha: float = option(TIME_ALPHA, "pi0 time distribution Beta(alpha, beta) (dial_trl.flow_time)", gt=0.0)
    time_beta: float = option(TIME_BETA, "pi0 time distribution Beta(alpha, beta) (dial_trl.flow_time)", gt=0.0)
    time_min: float = option(
        TIME_MIN, "smallest sampled flow time, keeps the target finite (pi0; dial_trl.flow_time)", ge=0.0, le=1.0
    )


@dataclasses.dataclass
class OptimConfig:
    steps: int = option(
        2000,
        "optimizer steps (reduced for 2 cores; adherence falls with longer training, "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=1,
    )
    batch_size: int = option(64, "frames per step", ge=1)
    lr: float = option(5e-4, "AdamW peak learning rate", gt=0.0)
    betas: tuple[float, float] = option((0.9, 0.999), "AdamW betas (torch defaults)", ge=0.0, le=1.0)
    eps: float = option(1e-8, "AdamW epsilon (torch default)", gt=0.0)
    weight_decay: float = option(1e-4, "AdamW weight decay", ge=0.0)
    warmup_steps: int = option(200, "linear warm-up steps before cosine decay", ge=0)
    grad_clip: float = option(1.0, "gradient-norm clip", gt=0.0)


@dataclasses.dataclass
class EvalConfig:
    """Standard RFS of the deployment decode on the pool (DIAL §4.1)."""

    every: int = option(1000, "evaluate every N steps (and at the end)", ge=1)
    cfg_weight: float = option(
        DEPLOYMENT_WEIGHT, "CFG weight w of the deployment decode (not in DIAL: it states none)", ge=0.0
    )
    num_steps: int = option(NUM_STEPS, "ODE denoising steps of the evaluation decode (DIAL §4.1)", ge=1)
    adherence_weights: tuple[float, ...] = option(
        ADHERENCE_WEIGHTS,
        "CFG weights at which intent adherence is measured on the held-out frames (empty: off; intent models only)",
        ge=0.0,
    )
    adherence_slopes: tuple[float, ...] = option(
        (ADAPTIVE_SLOPE,),
        "slopes a of the intent-adaptive CFG weight w + a*(max_j p_j - p_c) (dial_trl.policy.guidance) at which "
        "adherence is also measured, at the deployment weight (empty: off; not in DIAL; "
        "reports/notes/2026-12-17-intents-that-steer.md)",
        ge=0.0,
    )


@dataclasses.dataclass
class SFTConfig:
    preset: str = option("default", "the preset these values started from (recorded; set it with --preset)")
    seed: int = option(0, "seed of weights, batches, noise and CFG dropout")
    precision: str = option("fp32", PRECISION_HELP, choices=PRECISIONS)
    kernels: str = option("exact", KERNELS_HELP, choices=KERNELS)
    run: RunConfig = group(RunConfig)
    data: DataConfig = group(DataConfig)
    model: ModelConfig = group(ModelConfig)
    loss: LossConfig = group(LossConfig)
    optim: OptimConfig = group(OptimConfig)
    eval: EvalConfig = group(EvalConfig)

    #: What a saved config without these fields trained with (dial_trl.runtime.config.saved_config): each was added with
    #: the earlier behaviour as its default, and the recipe default changed later (model.conditioning: adaLN; the
    #: detached classifier and scene dropout 0.1 — CHANGELOG.md, 2026-12-14 and 2026-12-18).
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {
        "model.conditioning": "additive",
        "loss.classifier_trains_encoder": True,
        "loss.p_scene_drop": 0.0,
    }
