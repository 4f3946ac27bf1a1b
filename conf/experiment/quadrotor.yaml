# @package _global_
# Paper Fig. 5 (AirSim): K = 1..4 trained on the stochastic-dt point mass and on the light
# quadrotor, all tested on the light quadrotor, with both experts as bounds.
#   flockrl-train -m experiment=quadrotor && flockrl-report outputs/experiments/quadrotor --x policy.K
defaults:
  - override /record: sweep
  - override /scenario: quadrotor_lite
eval:
  scenario:
    vehicle: quadrotor  # test on the quadrotor whatever the training vehicle
hydra:
  sweep:
    dir: outputs/experiments/quadrotor
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.vehicle: point_mass,quadrotor
