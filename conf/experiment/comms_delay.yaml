# @package _global_
# Cost against message delay (0, 1, 2, 5 steps) for K = 1..4 and the local expert.
#   flockrl-eval -m experiment=comms_delay && flockrl-report outputs/experiments/comms_delay
defaults:
  - override /comms: delayed
checkpoint: outputs/experiments/baseline
hydra:
  sweep:
    dir: outputs/experiments/comms_delay
  sweeper:
    params:
      policy.K: 1,2,3,4
      comms.delay: 0,1,2,5
