# @package _global_
# K = 1..4 trained under 30% packet loss (otherwise the baseline), for the robustness tables.
#   flockrl-train -m experiment=lossy_trained
defaults:
  - override /record: sweep
  - override /comms: lossy
comms:
  loss: 0.3
hydra:
  sweep:
    dir: outputs/experiments/lossy_trained
  sweeper:
    params:
      policy.K: 1,2,3,4
