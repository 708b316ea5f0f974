# Three seeds, plus the reward ablation (DIAL Table 4) and the S sweep at C = 8 (DIAL Figure 4).
name: full
seeds: [0, 1, 2]
reward_variants: [A, B, C, D, tau0.5, mean]
samples_per_intent: [1, 3, 4]
best_of_k_samples: 128
jobs: 2  # trainings side by side, as in the quick preset
# The SFT ablation (what makes the intent steer): five seeds of the default recipe beside five of the
# two rows that chose it (reports/notes/2026-12-17-intents-that-steer.md). Rows are relative to the recipes/sft.py defaults (detached classifier + scene
# dropout 0.1). The one-seed variant rows (scene dropout 0.2, CFG dropout 0.2,
# intent-balanced sampling, a separate intent token, label margin 0.1) were measured against the earlier default
# (the "coupled" row) in the 2026-12-17 full report, kept as reports/full-coupled/; add them back here to re-measure
# them against today's default (each SFT seed is ~17 min of a 1-thread slot).
sft_seeds: [0, 1, 2, 3, 4]
sft_ablation:
  - "coupled@0,1,2,3,4=--loss.classifier_trains_encoder true --loss.p_scene_drop 0"
  - "detach@0,1,2,3,4=--loss.p_scene_drop 0"
