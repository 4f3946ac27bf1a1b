# The decentralized controller over the neighbours N_i (evaluation only).
defaults:
  - /schema/policy/local_expert@_here_
  - _self_
name: local_expert
