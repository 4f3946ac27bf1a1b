# @package _global_
# The best recipe of the ablation in RESULTS.md ("Beyond the paper's learner"), at the paper's
# information (same K, R, six features, delayed aggregation): one hidden layer of 64 instead of
# two of 32, and 8 flocks per DAgger round (measured neutral, about 2x faster); the rest is the
# paper's protocol. Over 3 training seeds, K = 3: 24.4 at 200-step episodes (paper's recipe 30.5),
# 28.8 with experiment=reference's 1000-step episodes (40.4). At 200-step episodes
# collector.beta_min=0.0 improves it further (23.4), but it breaks 1000-step training (159).
#   flockrl-train experiment=best policy.K=3
policy:
  hidden: [64]
collector:
  num_envs: 8
