# DAgger imitates the clairvoyant global expert (the paper's choice).
defaults:
  - /ExpertConfig@_here_
  - _self_
