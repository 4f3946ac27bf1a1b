# The decentralized controller over the neighbours N_i (flockrl-eval only).
defaults:
  - /policy_local_expert_schema@_here_
  - _self_
name: local_expert
