# DAgger imitates the global expert (the paper's choice).
defaults:
  - /expert_global_schema@_here_
  - _self_
name: global
