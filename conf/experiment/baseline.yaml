# @package _global_
# The models the transfer experiments start from: K = 1..4 at the paper's baseline
# (random flock, N = 100, R = 1, v_init = 3) and its protocol (400 episodes of 200 steps).
#   flockrl-train -m experiment=baseline
defaults:
  - override /record: sweep
hydra:
  sweep:
    dir: outputs/experiments/baseline
  sweeper:
    params:
      policy.K: 1,2,3,4
