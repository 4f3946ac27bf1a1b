# @package _global_
# Paper Fig. 4a: the baseline models (flockrl-train -m experiment=baseline), trained without
# leaders, tested on a flock with two leaders over the initial velocity.
#   flockrl-eval -m experiment=transfer_leaders && flockrl-report outputs/experiments/transfer_leaders
defaults:
  - override /scenario: leaders
checkpoint: outputs/experiments/baseline  # the run with the asked policy.K is picked
hydra:
  sweep:
    dir: outputs/experiments/transfer_leaders
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.v_init: 0.5,1.5,2.5,3.5,4.5
