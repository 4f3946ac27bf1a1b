# IPPO: clipped PPO (TorchRL's ClipPPOLoss, GAE) with the aggregation GNN as the actor (what the GNN
# observes, nothing privileged) and, per agent, a critic of its own history; each agent rewarded
# with minus its own share of the flock's velocity variance. collector.num_envs flocks per round.
defaults:
  - /IPPOConfig@_here_
  - _self_
critic: local
centralised: false
reward: agent
gamma: 0.9
lmbda: 0.9
clip_epsilon: 0.2
entropy_coeff: 0.0
epochs: 4
minibatch_frames: 100
lr: 3e-4
max_grad_norm: 40.0
action_unit: 10.0
init_sigma: 3.0
critic_hidden: [64, 64]
critic_activation: tanh
