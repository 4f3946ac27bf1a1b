# The clairvoyant centralized controller (flockrl-eval only: there is nothing to train).
defaults:
  - /ExpertConfig@_here_
  - _self_
