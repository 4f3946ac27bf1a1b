# @package _global_
# Paper Fig. 3a: cost against the initial velocity, K = 1..4 and both experts (N = 100, R = 1).
#   flockrl-train -m experiment=velocity && flockrl-report outputs/experiments/velocity
defaults:
  - override /record: sweep
hydra:
  sweep:
    dir: outputs/experiments/velocity
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.v_init: 0.5,1.5,2.5,3.5,4.5
