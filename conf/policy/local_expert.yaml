# The decentralized controller over the neighbours N_i (flockrl-eval only).
defaults:
  - /ExpertConfig@_here_
  - _self_
