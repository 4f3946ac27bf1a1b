# @package _global_
# Paper Fig. 4b: the baseline models tested on a grid with radial velocities, N = 50..250.
#   flockrl-eval -m experiment=transfer_grid && flockrl-report outputs/experiments/transfer_grid
defaults:
  - override /scenario: grid_radial
checkpoint: outputs/experiments/baseline
hydra:
  sweep:
    dir: outputs/experiments/transfer_grid
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.n_agents: 50,100,150,200,250
