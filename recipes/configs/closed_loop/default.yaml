# recipes/closed_loop.py defaults: 17 held-out episodes of each of the six scenarios (102), one video each.
{}
