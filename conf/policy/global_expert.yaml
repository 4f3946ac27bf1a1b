# The clairvoyant centralized controller (evaluation only: there is nothing to train).
defaults:
  - /schema/policy/global_expert@_here_
  - _self_
name: global_expert
