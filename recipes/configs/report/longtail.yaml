# The long-tail benchmark (not in DIAL; dial_trl.benchmark.events, datasets/highway_e2e_longtail): DIAL's six
# recipes x 3 seeds, paired over SFT seeds (GRPO seed i starts from SFT seed i of the intent and of the ordinary
# model), with the premise section. The benchmark design was frozen before any GRPO run on it
# (dial_trl.benchmark.build.FROZEN_DESIGNS).
name: longtail
seeds: [0, 1, 2]
paired: true
strategies: [multi, none, gt, top_rater, predicted, random]
sft_args: [--data.dataset, datasets/highway_e2e_longtail, --data.dataset_preset, longtail]
best_of_k_samples: 128
jobs: 2  # trainings side by side, as in the quick preset
# the closed loop drives the three rare events (their held-out episode seeds)
closed_loop_scenarios: [lt_cut_in, lt_lead_brake, lt_stalled]
