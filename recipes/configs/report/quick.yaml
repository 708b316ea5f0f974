# The README main job, sized to finish in about 30 minutes from a fresh clone on 2 CPU cores (timed in
# reports/perf.md): one seed; the intent and the ordinary SFT model at the recipe defaults; multi-intent GRPO, the
# strongest single-intent baseline of DIAL §4.4 (random) and the plain Flow-GRPO control, 60 iterations each
# (the recipe default is 200); best-of-K up to N = 32 proposals (DIAL: 128) and 2 closed-loop episodes per
# scenario (the default is 4). The report lists these reductions at its top; every comparison at full size is
# --preset full.
# Two trainings side by side at 1 thread each on 2 cores: GRPO 1.45x and SFT ~1.85x the throughput of one
# 2-thread training (tools/bench_distributed.py, reports/perf.md).
jobs: 2
# the SFT runs evaluate once, at their end (the mid-run evaluation at step 1000 only adds a point to their curve and
# costs ~80 s of the intent model's run; eval.every changes no step's computation)
sft_args: [--eval.every, "2000"]
strategies: [multi, random, none]
grpo_args: [--optim.iterations, "60"]
best_of_k_samples: 32
closed_loop_episodes: 2
