# DAgger imitates the local expert.
defaults:
  - /ExpertConfig@_here_
  - _self_
