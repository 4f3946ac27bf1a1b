# @package _global_
# The original code's protocol: 1000-step episodes for training and test, seed 11.
seed: 11
scenario:
  max_steps: 1000
trainer:
  episodes: 400
eval:
  episodes: 20
  snapshot_steps: [0, 300]  # the original code's figure
