# DAgger imitates the local expert.
defaults:
  - /expert_local_schema@_here_
  - _self_
name: local
