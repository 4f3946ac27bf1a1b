# DAgger, the paper's method: the GNN imitates the expert (trainer.* is its learner; collector=dagger
# flies the rounds, collector=offline replays an archive).
defaults:
  - /DAggerAlgorithmConfig@_here_
  - _self_
