# @package _global_
# flockrl-train experiment=rl_demo: IPPO (clipped PPO, TorchRL's ClipPPOLoss and GAE) trains the
# aggregation GNN with K = 3 on the default random flock (N = 100, 200-step episodes) for 80
# episodes, 4 flocks per round, then evaluates it against both experts on the 20 test flocks.
# The actor reads symlog of its history (policy.input_norm=symlog: the raw sums reach 1e8 under
# random actions). About 2 minutes on 2 cores. algorithm=mappo experiment=rl_demo: MAPPO.
defaults:
  - override /algorithm: ippo
policy:
  K: 3
  input_norm: symlog
collector:
  num_envs: 4
trainer:
  episodes: 80
  eval_every: 20
eval:
  episodes: 20
hydra:
  run:
    dir: outputs/rl_demo/${now:%Y-%m-%d_%H-%M-%S}
