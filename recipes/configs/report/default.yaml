# The ReportConfig defaults: one seed of all six GRPO recipes at their full length (200 iterations), best-of-K up
# to N = 64, one training at a time. The README main job is --preset quick (a smaller set, listed at its report's
# top); the three-seed comparisons are --preset full and --preset full-paired.
{}
