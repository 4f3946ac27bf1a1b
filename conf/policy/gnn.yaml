# The delayed aggregation GNN (the paper's default: K = 3, two hidden layers of 32, tanh).
defaults:
  - /policy_gnn_schema@_here_
  - _self_
