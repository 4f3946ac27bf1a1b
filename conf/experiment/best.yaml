# @package _global_
# The best recipe of the ablation in RESULTS.md ("Beyond the paper's learner"), at the same
# information as the paper (same K, R, six features, delayed aggregation): one hidden layer of 64
# and beta decayed to 0 instead of 0.5 (the learner flies more of its own states), 8 flocks per
# DAgger round (measured neutral, about 2x faster). Everything else is the paper's protocol.
#   flockrl-train experiment=best policy.K=3
policy:
  hidden: [64]
collector:
  num_envs: 8
  beta_min: 0.0
