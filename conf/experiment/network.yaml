# @package _global_
# Paper Fig. 3d: cost against the network's widths and depths at K = 3 (N = 100, R = 1, v_init = 3).
#   flockrl-train -m experiment=network && flockrl-report outputs/experiments/network
policy:
  K: 3
record:  # every 20th episode: all 400 take 0.5-1.1 GB a run at N = 100 (K = 1..4)
  every: 20
hydra:
  sweep:
    dir: outputs/experiments/network
  sweeper:
    params:
      policy.hidden: "[16],[32],[64],[16,16],[32,32],[64,64],[32,32,32]"
