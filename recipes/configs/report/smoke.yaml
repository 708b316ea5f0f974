# Seconds on the smoke benchmark (the tests' preset): every stage of the report, each as small as it goes.
name: smoke
sft_preset: smoke
runs_root: runs/report-smoke
best_of_k_samples: 16
grpo_args: [--optim.iterations, "2", --eval.every, "1", --groups.scenes_per_batch, "2", --sampler.num_steps, "2",
            --eval.num_steps, "2"]
gallery_frames: 2
num_steps: 2
strategies: [multi, random, none]
reward_variants: [A]
samples_per_intent: [1]
closed_loop_episodes: 1
closed_loop_scenarios: [merge]
closed_loop_workers: 1
sft_ablation: ["drop=--loss.p_scene_drop 0.5"]
