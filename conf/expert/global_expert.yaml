# DAgger imitates the clairvoyant global expert (the paper's choice).
defaults:
  - /expert_global_expert_schema@_here_
  - _self_
name: global_expert
