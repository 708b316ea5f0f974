"""Benchmark: frames/s of the vectorised RFS against a per-frame NumPy loop in the official style.

    python tools/bench_rfs.py [--frames 4096] [--trajectories 16] [--loop_frames 256]

Both run in the same process on the same data; the loop is timed on a subset (it is slow) and scaled per frame.
The loop's scores are checked against the vectorised ones on that subset before any figure is printed.
"""

from __future__ import annotations

from dial_trl.runtime.threads import set_wait_policy  # isort: skip

set_wait_policy()  # before torch loads: OpenMP reads its wait policy once (dial_trl/runtime/threads.py)

import dataclasses
import time

import numpy as np
import torch

from dial_trl.reproduce.benchmarking import make_record, result, write_record
from dial_trl.rewards.rfs import rater_feedback_score
from dial_trl.runtime.config import option, parse_config


def numpy_frame_rfs(pred: np.ndarray, raters: np.ndarray, labels: np.ndarray, v: float) -> np.ndarray:
    """One frame, [I, T, 2] predictions, the way the official per-frame code is organised."""
    scale = np.clip(0.5 + 0.5 * (v - 1.4) / (11 - 1.4), 0.5, 1.0)
    lat = scale * np.array([1.0, 1.8])
    lng = 4.0 * lat
    idx = np.array([11, 19])
    steps = np.diff(np.concatenate([np.zeros((raters.shape[0], 1, 2)), raters], axis=1), axis=1)
    dirs = np.zeros_like(steps)
    for j in range(raters.shape[0]):
        last = np.array([1.0, 0.0])
        for k in range(steps.shape[1]):
            n = np.linalg.norm(steps[j, k])
            if n > 0:
                last = steps[j, k] / n
            dirs[j, k] = last
    out = np.empty(pred.shape[0])
    for i in range(pred.shape[0]):
        err = pred[i, idx][None] - raters[:, idx]  # [R, A, 2]
        u = dirs[:, idx]
        d_lng = np.abs((err * u).sum(-1))
        d_lat = np.abs(-err[..., 0] * u[..., 1] + err[..., 1] * u[..., 0])
        d = np.maximum(d_lng / lng, d_lat / lat)
        per = labels[:, None] * 0.1 ** np.maximum(d - 1, 0)
        raw = per.max(0).mean()
        inside = (d <= 1).all(-1).any()
        out[i] = raw if inside else max(4.0, raw)
    return out


@dataclasses.dataclass
class RFSBenchConfig:
    """The sizes tools/bench_rfs.py scores."""

    frames: int = option(4096, "frames scored per call", ge=1)
    trajectories: int = option(16, "trajectories per frame (K)", ge=1)
    loop_frames: int = option(256, "frames of the per-frame Python reference loop", ge=1)
    repeats: int = option(5, "timed repeats (the median is printed)", ge=1)
    json: str = option("", "also write the figures to this JSON file (dial_trl.reproduce.benchmarking)")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(RFSBenchConfig, argv, description=__doc__)
    g = torch.Generator().manual_seed(0)
    b, i = args.frames, args.trajectories
    tt = torch.arange(1, 21) * 0.25
    v = torch.rand(b, generator=g) * 20
    raters = torch.stack(
        [v[:, None, None] * tt * torch.ones(b, 3, 1), torch.randn(b, 3, 1, generator=g) * tt / 5], dim=-1
    )
    labels = torch.randint(0, 11, (b, 3), generator=g).float()
    preds = raters[:, :1] + torch.randn(b, i, 20, 2, generator=g)

    rater_feedback_score(preds, raters, labels, v)  # warm-up
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        res = rater_feedback_score(preds, raters, labels, v)
    torch_s = (time.perf_counter() - t0) / args.repeats

    n = min(args.loop_frames, b)
    pn, rn, ln, vn = preds[:n].double().numpy(), raters[:n].double().numpy(), labels[:n].numpy(), v[:n].numpy()
    t0 = time.perf_counter()
    loop = np.stack([numpy_frame_rfs(pn[f], rn[f], ln[f], float(vn[f])) for f in range(n)])
    loop_s = (time.perf_counter() - t0) / n * b
    max_err = float(np.abs(loop - res.score[:n].double().numpy()).max())
    if max_err > 1e-3:
        raise SystemExit(f"loop and vectorised RFS disagree by {max_err}")

    print(f"RFS benchmark: B={b} frames x I={i} trajectories, torch threads={torch.get_num_threads()}")
    print(f"  vectorised torch : {torch_s * 1e3:9.2f} ms/batch  {b / torch_s:12.0f} frames/s")
    print(f"  NumPy frame loop : {loop_s * 1e3:9.2f} ms/batch  {b / loop_s:12.0f} frames/s (timed on {n} frames)")
    print(f"  speed-up         : {loop_s / torch_s:9.1f}x   (max |diff| on the subset {max_err:.2e})")
    if args.json:
        results = [
            result(f"vectorised RFS, {b} frames x {i} trajectories", b / torch_s, "frames/s"),
            result("per-frame NumPy loop (same data)", b / loop_s, "frames/s"),
            result("vectorised / loop", loop_s / torch_s, "x"),
        ]
        write_record(args.json, make_record("rfs", results, vars(args), {"max_abs_diff": max_err}))


if __name__ == "__main__":
    main()
