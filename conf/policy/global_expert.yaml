# The clairvoyant centralized controller (flockrl-eval only: there is nothing to train).
defaults:
  - /policy_global_expert_schema@_here_
  - _self_
name: global_expert
