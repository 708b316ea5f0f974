# Three seeds, plus the reward ablation (DIAL Table 4) and the S sweep at C = 8 (DIAL Figure 4).
name: full
seeds: [0, 1, 2]
reward_variants: [A, B, C, D, tau0.5, mean]
samples_per_intent: [1, 3, 4]
best_of_k_samples: 128
jobs: 2  # trainings side by side, as in the quick preset
