# The delayed aggregation GNN: the paper's K = 3, two hidden layers of 32, tanh, mean shift.
defaults:
  - /GNNConfig@_here_
  - _self_
K: 3
hidden: [32, 32]
activation: tanh
shift: mean
input_norm: none
