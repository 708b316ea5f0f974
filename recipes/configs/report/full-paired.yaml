# The default benchmark read the way the long-tail one is (recipes/configs/report/longtail.yaml): DIAL's six recipes
# x 3 seeds, paired over SFT seeds (GRPO seed i starts from SFT seed i of the intent and of the ordinary model, so a
# better start cannot pass for a better recipe), with the premise section on every SFT seed pair, best-of-K up to
# N = 128 (DIAL §4.2) and the closed loop on all six scenarios. The comparisons of reports/full/ that start from
# SFT seed 0 only (the reward ablation of DIAL Table 4, the S sweep of DIAL Figure 4, the SFT ablation) are not
# rerun: pairing does not change them.
name: full-paired
seeds: [0, 1, 2]
paired: true
strategies: [multi, none, gt, top_rater, predicted, random]
best_of_k_samples: 128
jobs: 2  # trainings side by side, as in the quick preset
