# The original protocol: FIFO buffer of 10,000 steps, 200 Adam updates (lr 5e-5, batches of
# 20 steps with all agents) after each episode.
defaults:
  - /trainer_default_schema@_here_
  - _self_
