# @package _global_
# The best recipe of the ablation in RESULTS.md ("Beyond the paper's learner") for the paper's
# 200-step episodes, at the paper's information (same K, R, six features, delayed aggregation):
# one hidden layer of 128 instead of two of 32, Adam's lr 2e-4 decayed along a cosine to 0
# instead of a constant 5e-5, beta decayed to 0 instead of 0.5, 800 DAgger episodes instead of
# 400, 8 flocks per round (measured neutral, about 2x faster). Over 3 training seeds, K = 3:
# 19.1 on the test flocks (the paper's recipe 30.5, the global expert 13.8), about 220 s of
# training on one core. With 400 episodes (trainer.episodes=400) 21.0 in half the time.
# Do not use beta_min=0 with 1000-step episodes (it diverges there): experiment=best_reference.
#   flockrl-train experiment=best policy.K=3
policy:
  hidden: [128]
trainer:
  lr: 2e-4
  lr_schedule: cosine
  lr_final: 0.0
  episodes: 800
collector:
  num_envs: 8
  beta_min: 0.0
