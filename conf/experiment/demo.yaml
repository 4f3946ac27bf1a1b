# @package _global_
# make demo: the GNN with K = 3 trained by DAgger for 100 episodes of 200 steps (4 flocks per
# round), then evaluated against both experts on 20 test flocks. About 40 s on 2 cores.
policy:
  K: 3
collector:
  num_envs: 4
trainer:
  episodes: 100
  eval_every: 20
eval:
  episodes: 20
hydra:
  run:
    dir: outputs/demo/${now:%Y-%m-%d_%H-%M-%S}
