# @package _global_
# Paper Fig. 3d: cost against the network's widths and depths at K = 3 (N = 100, R = 1, v_init = 3).
#   flockrl-train -m experiment=network && flockrl-report outputs/experiments/network
defaults:
  - override /record: sweep
policy:
  K: 3
hydra:
  sweep:
    dir: outputs/experiments/network
  sweeper:
    params:
      policy.hidden: "[16],[32],[64],[16,16],[32,32],[64,64],[32,32,32]"
