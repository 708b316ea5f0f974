"""Benchmark: what a SmolVLA policy costs (dial_trl/policy/vla.py) — one SFT step and one GRPO replay per policy,
seconds and peak memory — with the default flow policy of the embedded benchmark as the baseline of the same run.

    python tools/bench_vla.py                               # flow, tiny-vla, smolvla-500m (one camera, CPU)
    python tools/bench_vla.py --only tiny-vla --cameras 3   # some of them, three cameras
    python tools/bench_vla.py --device cuda                 # on a GPU (torch.cuda.max_memory_allocated)
    python tools/bench_vla.py --quick                       # seconds: the wiring only

Policies, each built with random weights in a fresh process (the architecture, not the weights, decides the cost):

- ``flow``: the recipe's default :class:`~dial_trl.policy.FlowPolicy`, the baseline of the ratios;
- ``tiny-vla``: the tiny SmolVLA of ``--preset smoke-vla`` (:func:`dial_trl.policy.vla.write_tiny_smolvlm`);
- ``smolvla-500m``: SmolVLA at its released size — the SmolVLM2-500M architecture (:data:`SMOLVLM2_500M`, the
  values of its published ``config.json``) cut to its first 16 layers, with SmolVLA's action expert (0.75 × width).
  A user of a real checkpoint gets these figures with its weights.

Phases: **SFT**, one flow-matching step (loss forward, backward, AdamW on the trainable parameters) on a batch of
``--batch`` frames; **GRPO**, the loss's replay of one scene group — the path log-prob of ``--group`` samples
through ``--steps`` denoising steps (the prefix encoded once, shared by the group), its backward and an Adam step.
Memory: on CUDA, ``torch.cuda.max_memory_allocated`` over the phase; on CPU, the peak resident set over the phase
less the resident set before it (Linux ``/proc``): the phase's activations and gradients, not the weights or the
optimizer state, which the last column adds (the process's peak: on CUDA the peak allocated; on CPU the peak
resident set, which also holds the allocator's cached pages and the libraries). Times are medians over
``--repeats`` after one warm-up.
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import importlib.util
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dial_trl.flow_time import NUM_STEPS
from dial_trl.runtime.config import option, parse_config

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: SmolVLM2-500M-Video-Instruct's architecture as its released config.json gives it (the VLM of SmolVLA): a SigLIP
#: vision tower at 512 px with 16 px patches, pixel shuffle 4 (64 tokens per image), a 32-layer language model of
#: width 960 with 15 heads and 5 key/value heads. SmolVLA keeps its first 16 layers.
SMOLVLM2_500M = {
    "vision": {
        "hidden_size": 768,
        "intermediate_size": 3072,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "image_size": 512,
        "patch_size": 16,
    },
    "text": {
        "hidden_size": 960,
        "intermediate_size": 2560,
        "num_hidden_layers": 32,
        "num_attention_heads": 15,
        "num_key_value_heads": 5,
        "head_dim": 64,
        "max_position_embeddings": 8192,
        "rope_theta": 100000.0,
        "rms_norm_eps": 1e-5,
        "vocab_size": 49280,
    },
    "scale_factor": 4,
}
POLICIES = ("flow", "tiny-vla", "smolvla-500m")


def build(name: str, tmp: str, cameras: list[str]):  # noqa: ANN201 (a policy)
    from dial_trl.policy.model import RECIPE_CONDITIONING, FlowPolicy
    from dial_trl.policy.normalizer import Normalizer
    from dial_trl.policy.vla import SmolVLAFlowPolicy, write_smolvlm_config, write_tiny_smolvlm

    if name == "flow":
        return FlowPolicy(Normalizer.identity(), image_keys=cameras, conditioning=RECIPE_CONDITIONING)
    if name == "tiny-vla":
        vlm = write_tiny_smolvlm(Path(tmp) / "vlm")
    else:
        spec = SMOLVLM2_500M
        vlm = write_smolvlm_config(
            Path(tmp) / "vlm", vision=spec["vision"], text=spec["text"], scale_factor=spec["scale_factor"]
        )
    return SmolVLAFlowPolicy(Normalizer.identity(), vlm=vlm, image_keys=cameras)


def measure(name: str, args: VLABenchConfig) -> dict:
    """One policy, in this process (the child): its SFT step and its GRPO replay."""
    import torch
    from tensordict import TensorDict

    from dial_trl import keys
    from dial_trl.objectives.flow_matching import FlowMatchingLoss
    from dial_trl.policy.actor import IntentFlowActor
    from dial_trl.reproduce.benchmarking import PeakRSS, current_rss_mib

    device = args.device
    cameras = [keys.BEV] if args.cameras == 1 else [f"observation.images.camera_{i}" for i in range(args.cameras)]
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        policy = build(name, tmp, cameras).to(device).train()

    def frames(n: int) -> TensorDict:
        g = torch.Generator().manual_seed(0)
        td = {
            keys.STATE: torch.randn(n, 16, 6, generator=g),
            keys.INIT_SPEED: torch.rand(n, 1, generator=g) * 20,
            keys.ROUTE: torch.randint(0, 4, (n, 1), generator=g),
            keys.INTENT: torch.randint(0, 8, (n, 1), generator=g),
            keys.ACTION: torch.randn(n, 20, 2, generator=g),
            **{
                c: torch.randint(0, 256, (n, 3, args.image, args.image), generator=g, dtype=torch.uint8)
                for c in cameras
            },
        }
        return TensorDict(td, batch_size=[n], device=device)

    trainable = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=1e-5)
    loss_fn = FlowMatchingLoss(policy)
    batch = frames(args.batch)
    actor = IntentFlowActor(policy, "cps", num_steps=args.steps)
    group = frames(1).unsqueeze(1).expand(1, args.group).clone()
    group[keys.INTENT] = (torch.arange(args.group, device=device) % 8).reshape(1, args.group, 1)
    with torch.no_grad():
        rollout = actor(group, generator=torch.Generator(device=device).manual_seed(0))

    def sft() -> None:
        optimizer.zero_grad(set_to_none=True)
        out = loss_fn(batch)
        (out["loss_flow"] + out["loss_intent"]).backward()
        optimizer.step()

    def grpo() -> None:
        optimizer.zero_grad(set_to_none=True)
        actor.get_dist(rollout).log_prob(rollout[keys.ACTION]).sum().backward()
        optimizer.step()

    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    row = {
        "name": name,
        "params_m": sum(p.numel() for p in policy.parameters()) / 1e6,
        "trainable_m": sum(p.numel() for p in trainable) / 1e6,
        "prefix": list(policy.encode({k: batch[:1].get(k) for k in policy.observation_keys}).shape[1:]),
    }
    for phase, fn in (("sft", sft), ("grpo", grpo)):
        fn()  # warm-up: the optimizer state exists from here on
        sync()
        base = current_rss_mib()
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        times = []
        with PeakRSS() as rss:
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                fn()
                sync()
                times.append(time.perf_counter() - t0)
        row[f"{phase}_s"] = statistics.median(times)
        row[f"{phase}_mib"] = (
            torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else max(rss.peak - base, 0.0)
        )
    # everything at once: weights, gradients, optimizer state and the larger phase's activations
    row["process_mib"] = (
        torch.cuda.max_memory_allocated() / 2**20
        if device == "cuda"
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    return row


@dataclasses.dataclass
class VLABenchConfig:
    """The policies and sizes tools/bench_vla.py times."""

    only: tuple[str, ...] = option((), "policies to run (default: all; flow always runs)", choices=POLICIES)
    cameras: int = option(1, "cameras per frame (WOD-E2E: 3 front cameras, or 8)", ge=1)
    image: int = option(256, "camera image side in pixels (each VLM resizes to its own)", ge=8)
    batch: int = option(4, "frames per SFT step", ge=1)
    group: int = option(16, "samples per scene group in the GRPO replay (DIAL §4.1: K = 16)", ge=1)
    steps: int = option(NUM_STEPS, "denoising steps of the replayed path (DIAL §4.1)", ge=1)
    repeats: int = option(2, "timed repetitions of each phase after the warm-up", ge=1)
    device: str = option("cpu", "where to run", choices=("cpu", "cuda"))
    quick: bool = option(False, "tiny sizes and no smolvla-500m: checks the wiring only")
    json: Path | None = option(None, "write the benchmark record here")
    child: str = option(
        "",
        "measure only this policy, in this process, and print its figures as one JSON line (how the tool runs each "
        "policy in a fresh process)",
        choices=("", *POLICIES),
    )


def main(argv: list[str] | None = None) -> None:
    args = parse_config(VLABenchConfig, argv, description=__doc__)
    if args.quick:
        args.image, args.batch, args.group, args.steps, args.repeats = 32, 2, 4, 2, 1
    if args.child:  # one policy in this fresh process: its figures as one JSON line
        print(json.dumps(measure(args.child, args)))
        return
    names = list(args.only or (POLICIES[:2] if args.quick else POLICIES))
    if "flow" not in names:
        names = ["flow", *names]  # the baseline of every ratio
    rows, skipped = [], []
    for name in names:
        if name != "flow" and any(importlib.util.find_spec(m) is None for m in ("transformers", "num2words")):
            skipped.append(f"{name} (needs the [vla] extra: pip install 'dial-trl[vla]')")
            continue
        cmd = [sys.executable, __file__, "--child", name, "--device", args.device, "--cameras", str(args.cameras)]
        cmd += ["--image", str(args.image), "--batch", str(args.batch), "--group", str(args.group)]
        cmd += ["--steps", str(args.steps), "--repeats", str(args.repeats)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            last = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}"
            skipped.append(f"{name} (failed: {last})")
            continue
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(
            f"[bench_vla] {name}: SFT {r['sft_s']:.3f} s, {r['sft_mib']:.0f} MiB; GRPO replay {r['grpo_s']:.3f} s, "
            f"{r['grpo_mib']:.0f} MiB",
            flush=True,
        )
    base = next(r for r in rows if r["name"] == "flow")
    print(
        f"\n{args.device}; SFT: {args.batch} frames of {args.cameras} camera(s) at {args.image} px; GRPO: the replay "
        f"of {args.group} samples x {args.steps} steps; ratios against the flow policy\n\n"
        "| policy | params (M) | trainable (M) | prefix (tokens x features) | SFT s | vs flow | SFT MiB | "
        "GRPO s | vs flow | GRPO MiB | process peak MiB |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['name']} | {r['params_m']:.1f} | {r['trainable_m']:.1f} | {r['prefix'][0]} x {r['prefix'][1]} | "
            f"{r['sft_s']:.3f} | {r['sft_s'] / base['sft_s']:.1f}x | {r['sft_mib']:.0f} | {r['grpo_s']:.3f} | "
            f"{r['grpo_s'] / base['grpo_s']:.1f}x | {r['grpo_mib']:.0f} | {r['process_mib']:.0f} |"
        )
    for s in skipped:
        print(f"skipped: {s}")
    if args.json:
        from dial_trl.reproduce.benchmarking import make_record, result, write_record

        results = []
        for r in rows:
            for phase in ("sft", "grpo"):
                results.append(result(f"{r['name']} {phase} s/step", r[f"{phase}_s"], "s"))
                results.append(result(f"{r['name']} {phase} vs flow", r[f"{phase}_s"] / base[f"{phase}_s"], "x"))
                results.append(result(f"{r['name']} {phase} peak memory", r[f"{phase}_mib"], "MiB"))
            results.append(result(f"{r['name']} process peak memory", r["process_mib"], "MiB"))
        write_record(args.json, make_record("vla", results, vars(args) | {"json": str(args.json)}, rows))


if __name__ == "__main__":
    main()
