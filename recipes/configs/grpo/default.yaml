# recipes/grpo_multi_intent.py defaults: DIAL's main run, multi-intent GRPO with C = 8, S = 2, K = 16 (DIAL §4.1).
{}
