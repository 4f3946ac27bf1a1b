# @package _global_
# Paper Fig. 3b: cost against the communication radius, K = 1..4 and both experts (N = 100, v_init = 3).
#   flockrl-train -m experiment=radius && flockrl-report outputs/experiments/radius
defaults:
  - override /record: sweep
hydra:
  sweep:
    dir: outputs/experiments/radius
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.radius: 1,1.5,2,2.5,3,4
