# DAgger rounds on TorchRL's Collector: B flocks per round, beta decayed per episode.
defaults:
  - /schema/collector/dagger@_here_
  - _self_
