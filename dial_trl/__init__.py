"""dial_trl: DIAL (Driving-Intent-Amplified reinforcement Learning) on TorchRL.

Stage 1 trains an intent-conditioned flow-matching trajectory head with classifier-free guidance (DIAL §3.1);
stage 2 runs multi-intent GRPO over intent-balanced rollout groups scored by the WOD-E2E Rater Feedback Score
(DIAL §3.2–3.4). Modules are named after the paper's concepts: :mod:`dial_trl.intents`,
:mod:`dial_trl.rewards.rfs`, :mod:`dial_trl.flow_time`, :mod:`dial_trl.keys`, :mod:`dial_trl.splits`.
"""

__version__ = "0.1.0"
