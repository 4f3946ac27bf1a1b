# The delayed aggregation GNN (the paper's default: K = 3, two hidden layers of 32, tanh).
defaults:
  - /schema/policy/gnn@_here_
  - _self_
