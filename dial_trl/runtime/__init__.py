"""The training runtime the recipes run on, not a paper concept: configs and their command line
(:mod:`~dial_trl.runtime.config`), run directories and their lock (:mod:`~dial_trl.runtime.run_dir`), the resumable
run loop (:mod:`~dial_trl.runtime.run_loop`), checkpoints and RNG state (:mod:`~dial_trl.runtime.checkpoint`),
torchrun (:mod:`~dial_trl.runtime.distributed`), CPU threads (:mod:`~dial_trl.runtime.threads`), metric logging to
``metrics.jsonl`` and W&B (:mod:`~dial_trl.runtime.metric_log`), the machine record
(:mod:`~dial_trl.runtime.machine`), benchmarks found or built on first use (:mod:`~dial_trl.runtime.datasets`),
policies from checkpoints (:mod:`~dial_trl.runtime.policy_io`) and LR schedules (:mod:`~dial_trl.runtime.schedule`).

It builds on the library (every other ``dial_trl`` package) and never on :mod:`dial_trl.reproduce`; the library
never imports it (``tests/test_layering.py``).
"""
