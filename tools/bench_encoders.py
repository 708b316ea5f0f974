"""Benchmark: one training step per camera encoder (backend × training mode) at WOD-E2E image sizes — seconds per
step and peak memory — with the small CNN of the embedded benchmark (``tiny_cnn``) as the baseline of the same run.

    python tools/bench_encoders.py                                   # every configuration that can run here
    python tools/bench_encoders.py --only tiny_cnn resnet18-frozen   # some of them
    python tools/bench_encoders.py --image 64 --images 2 --steps 1   # seconds: to check the wiring

Each configuration runs in a fresh process, so its peak memory is its own: the encoder is built with random
weights (the architecture, not the weights, decides the cost), then ``--steps`` training steps run on a batch of
``--images`` uint8 images (one frame's cameras) after one warm-up step: tokens → a squared-mean loss → backward →
Adam on the trainable parameters. ``-cached`` rows use the frozen-feature cache (dial_trl/policy/feature_cache.py)
warmed by the warm-up step, i.e. the cost of every later epoch, rollout and replay of the same frames.

Memory: on CUDA, ``torch.cuda.max_memory_allocated`` during the timed steps; on CPU, the largest resident set
sampled during the warm-up and the steps minus the resident set of the built encoder (Linux ``/proc``): the
step's activations, gradients and optimizer state, not the weights (reported separately as parameters). Times
are medians over the steps. The timm and hf rows need the ``[vision]`` extra and are skipped, and said so, without
it. ViT backbones resize every image to their own input size (224 px here), whatever ``--image`` is.
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dial_trl.runtime.config import option, parse_config

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: DINOv2-S/14 and SigLIP-B/16 at 224 px, as their released configs (built locally, no download).
DINOV2_S = {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6, "intermediate_size": 1536}
SIGLIP_B = {"hidden_size": 768, "num_hidden_layers": 12, "num_attention_heads": 12, "intermediate_size": 3072}

#: name -> (ImageEncoderSpec fields, the package it needs)
CONFIGS: dict[str, tuple[dict, str]] = {
    "tiny_cnn": ({}, "torch"),
    "resnet18-trainable": ({"backend": "torchvision:resnet18"}, "torchvision"),
    "resnet18-last_k": ({"backend": "torchvision:resnet18", "mode": "last_k"}, "torchvision"),
    "resnet18-frozen": ({"backend": "torchvision:resnet18", "mode": "frozen"}, "torchvision"),
    "resnet18-frozen-cached": ({"backend": "torchvision:resnet18", "mode": "frozen", "cache_dir": "*"}, "torchvision"),
    "resnet50-frozen": ({"backend": "torchvision:resnet50", "mode": "frozen"}, "torchvision"),
    "vit_s16-frozen": ({"backend": "timm:vit_small_patch16_224", "mode": "frozen"}, "timm"),
    "vit_s16-lora": ({"backend": "timm:vit_small_patch16_224", "mode": "lora"}, "peft"),
    "vit_s16-trainable-ckpt": (
        {"backend": "timm:vit_small_patch16_224", "grad_checkpointing": True},
        "timm",
    ),
    "dinov2_s14-frozen": (
        {"backend": "hf:dinov2", "mode": "frozen", "config": {**DINOV2_S, "image_size": 224, "patch_size": 14}},
        "transformers",
    ),
    "dinov2_s14-lora": (
        {"backend": "hf:dinov2", "mode": "lora", "config": {**DINOV2_S, "image_size": 224, "patch_size": 14}},
        "peft",
    ),
    "siglip_b16-frozen": (
        {
            "backend": "hf:siglip_vision_model",
            "mode": "frozen",
            "config": {**SIGLIP_B, "image_size": 224, "patch_size": 16},
        },
        "transformers",
    ),
}


def measure(name: str, image: int, images: int, steps: int, dim: int, device: str) -> dict:
    """One configuration, in this process (the child)."""
    import torch

    from dial_trl.policy.encoders import ImageEncoderSpec, make_image_encoder
    from dial_trl.reproduce.benchmarking import PeakRSS, current_rss_mib

    fields, _ = CONFIGS[name]
    with tempfile.TemporaryDirectory() as tmp:
        fields = {k: (tmp if v == "*" else v) for k, v in fields.items()}
        torch.manual_seed(0)
        enc = make_image_encoder(ImageEncoderSpec(**fields), dim=dim).to(device).train()
        trainable = [p for p in enc.parameters() if p.requires_grad]
        opt = torch.optim.Adam(trainable, lr=1e-4)
        batch = torch.randint(0, 256, (images, 3, image, image), dtype=torch.uint8, device=device)

        def step() -> None:
            opt.zero_grad(set_to_none=True)
            enc(batch).float().square().mean().backward()
            opt.step()

        sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
        base = current_rss_mib()  # built; nothing of a step allocated yet
        with PeakRSS() as rss:
            step()  # warm-up (and, with a cache, the one pass that fills it)
            sync()
            if device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            times = []
            for _ in range(steps):
                t0 = time.perf_counter()
                step()
                sync()
                times.append(time.perf_counter() - t0)
        peak = torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else max(rss.peak - base, 0.0)
    return {
        "name": name,
        "step_s": statistics.median(times),
        "peak_mib": peak,
        "params_m": sum(p.numel() for p in enc.parameters()) / 1e6,
        "trainable_m": sum(p.numel() for p in trainable) / 1e6,
        "tokens": list(enc(batch[:1]).shape[1:]),
    }


@dataclasses.dataclass
class EncoderBenchConfig:
    """The backbones and sizes tools/bench_encoders.py times."""

    only: tuple[str, ...] = option((), "configurations to run (default: all)", choices=sorted(CONFIGS))
    image: int = option(224, "image side in pixels (WOD-E2E crops are resized to it)", ge=8)
    images: int = option(8, "images per step (WOD-E2E: 8 cameras of one frame)", ge=1)
    steps: int = option(3, "timed steps after the warm-up", ge=1)
    dim: int = option(128, "token width (the flow head's; the recipe default)", ge=1)
    device: str = option("cpu", "where to run", choices=("cpu", "cuda"))
    json: Path | None = option(None, "write the benchmark record here")
    child: str = option(
        "",
        "measure only this configuration, in this process, and print its figures as one JSON line (how the tool runs "
        "each configuration in a fresh process)",
        choices=("", *sorted(CONFIGS)),
    )


def main(argv: list[str] | None = None) -> None:
    args = parse_config(EncoderBenchConfig, argv, description=__doc__)
    if args.child:  # one configuration in this fresh process: its figures as one JSON line
        print(json.dumps(measure(args.child, args.image, args.images, args.steps, args.dim, args.device)))
        return
    rows, skipped = [], []
    names = args.only or list(CONFIGS)
    if "tiny_cnn" not in names:
        names = ["tiny_cnn", *names]  # the baseline of every ratio
    for name in names:
        package = CONFIGS[name][1]
        if importlib.util.find_spec(package) is None:
            skipped.append(f"{name} (needs {package}: pip install 'dial-trl[vision]')")
            continue
        cmd = [sys.executable, __file__, "--child", name, "--image", str(args.image), "--images", str(args.images)]
        cmd += ["--steps", str(args.steps), "--dim", str(args.dim), "--device", args.device]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            skipped.append(
                f"{name} (failed: {done.stderr.strip().splitlines()[-1] if done.stderr else done.returncode})"
            )
            continue
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(f"[bench_encoders] {name}: {rows[-1]['step_s']:.3f} s/step, {rows[-1]['peak_mib']:.0f} MiB", flush=True)
    base = next(r for r in rows if r["name"] == "tiny_cnn")
    print(
        f"\n{args.images} images of {args.image} x {args.image} per step, {args.device}; ratios against tiny_cnn\n\n"
        "| encoder | params (M) | trainable (M) | tokens | s / step | vs tiny_cnn | peak step memory (MiB) |\n"
        "|---|---|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['name']} | {r['params_m']:.2f} | {r['trainable_m']:.2f} | {r['tokens'][0]} x {r['tokens'][1]} | "
            f"{r['step_s']:.3f} | {r['step_s'] / base['step_s']:.1f}x | {r['peak_mib']:.0f} |"
        )
    for s in skipped:
        print(f"skipped: {s}")
    if args.json:
        from dial_trl.reproduce.benchmarking import make_record, result, write_record

        results = []
        for r in rows:
            results.append(result(f"{r['name']} s/step", r["step_s"], "s"))
            results.append(result(f"{r['name']} vs tiny_cnn", r["step_s"] / base["step_s"], "x"))
            results.append(result(f"{r['name']} peak step memory", r["peak_mib"], "MiB"))
        write_record(args.json, make_record("encoders", results, vars(args) | {"json": str(args.json)}, rows))


if __name__ == "__main__":
    main()
