# The README main job: 1 seed; multi-intent GRPO vs the four single-intent recipes, same budget.
{}
