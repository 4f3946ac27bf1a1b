# @package _global_
# Paper Fig. 3c: cost against the flock size, K = 1..4 and both experts (R = 1, v_init = 3).
#   flockrl-train -m experiment=agents && flockrl-report outputs/experiments/agents
defaults:
  - override /record: sweep
hydra:
  sweep:
    dir: outputs/experiments/agents
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.n_agents: 50,75,100,125,150
