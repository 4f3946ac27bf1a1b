# @package _global_
# K = 1..4 trained under 30% packet loss (otherwise the baseline), for the robustness tables.
#   flockrl-train -m experiment=lossy_trained
defaults:
  - override /comms: lossy
comms:
  loss: 0.3
record:  # every 20th episode: all 400 take 0.5-1.1 GB a run at N = 100 (K = 1..4)
  every: 20
hydra:
  sweep:
    dir: outputs/experiments/lossy_trained
  sweeper:
    params:
      policy.K: 1,2,3,4
