# The stochastic-step window's quality (not in DIAL; dial_trl/policy/samplers.py, reports/perf.md): multi-intent
# GRPO and the plain Flow-GRPO control with noise on the first 1 of the CPS steps (W = 1), three GRPO seeds, each from SFT
# seed 0, on the default benchmark. The presets window-whole, window-w2 and window-w1 differ only in
# --sampler.window and share their SFT models (sft_prefix); reports/window/README.md reads them side by side.
name: w1
reports_root: reports/window
sft_prefix: window-
seeds: [0, 1, 2]
strategies: [multi, none]
grpo_args: [--sampler.window, 1]
jobs: 2
closed_loop_episodes: 0
