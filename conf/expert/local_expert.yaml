# DAgger imitates the local expert.
defaults:
  - /expert_local_expert_schema@_here_
  - _self_
name: local_expert
