# DAgger rounds on TorchRL's Collector: B flocks per round, beta decayed per episode (the paper's
# schedule: from 1, times 0.993 per episode, down to 0.5).
defaults:
  - /DAggerConfig@_here_
  - _self_
num_envs: 1
beta_start: 1.0
beta_decay: 0.993
beta_min: 0.5
backend: direct
num_workers: 2
