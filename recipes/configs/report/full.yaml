# Three seeds, plus the reward ablation (DIAL Table 4) and the S sweep at C = 8 (DIAL Figure 4).
name: full
seeds: [0, 1, 2]
reward_variants: [A, B, C, D, tau0.5, mean]
samples_per_intent: [1, 3, 4]
best_of_k_samples: 128
jobs: 2  # trainings side by side, as in the quick preset
# The SFT ablation of issue #19 (what makes the intent steer), beside three seeds of the default recipe. Rows are
# relative to today's recipes/sft.py defaults (since session 14: detached classifier + scene dropout 0.1); the
# committed reports/full/report.md was written under the earlier default (joint classifier, no scene dropout), so
# its rows were relative to that one ("coupled" below).
sft_seeds: [0, 1, 2]
sft_ablation:
  - "coupled@0,1,2=--loss.classifier_trains_encoder true --loss.p_scene_drop 0"
  - "coupled_scene01@0,1,2=--loss.classifier_trains_encoder true"
  - "detach@0,1,2=--loss.p_scene_drop 0"
  - "scene02=--loss.p_scene_drop 0.2"
  - "pdrop02=--loss.p_drop 0.2"
  - "bal05=--data.intent_balance 0.5"
  - "token=--model.conditioning adaln_token"
  - "margin01@0,1,2=--data.label_margin 0.1"
