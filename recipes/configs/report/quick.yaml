# The README main job: 1 seed; multi-intent GRPO vs the four single-intent recipes, same budget.
# Two trainings side by side at 1 thread each on 2 cores: GRPO 1.45x and SFT ~1.85x the throughput of one
# 2-thread training (tools/bench_distributed.py, reports/perf.md).
jobs: 2
