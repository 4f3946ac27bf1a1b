# DAgger rounds on TorchRL's Collector: B flocks per round, beta decayed per episode.
defaults:
  - /collector_dagger_schema@_here_
  - _self_
