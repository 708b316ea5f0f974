# Ordinary SFT: the same model and budget, never conditioned on an intent (DIAL §4.2's mode-collapse baseline).
run:
  exp_name: default-uncond
loss:
  unconditional: true
