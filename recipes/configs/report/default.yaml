# = quick: the README main job (1 seed; multi-intent vs the four single-intent recipes).
{}
