# @package _global_
# Paper Fig. 3c: cost against the flock size, K = 1..4 and both experts (R = 1, v_init = 3).
#   flockrl-train -m experiment=agents && flockrl-report outputs/experiments/agents
record:  # every 20th episode: all 400 take 0.5-1.1 GB a run at N = 100 (K = 1..4)
  every: 20
hydra:
  sweep:
    dir: outputs/experiments/agents
  sweeper:
    params:
      policy.K: 1,2,3,4
      scenario.n_agents: 50,75,100,125,150
