# @package _global_
# The original code's protocol (experiment=reference: 1000-step training and test episodes,
# seed 11) with the best recipe that is stable there (RESULTS.md, "Beyond the paper's
# learner"): one hidden layer of 128, Adam's lr 2e-4 decayed along a cosine to 0, 8 flocks per
# round; beta keeps the paper's floor of 0.5 (decayed to 0 it diverges at this episode length).
# Over 3 training seeds: K = 3 23.6, K = 4 23.7 on the test flocks (the paper's recipe 40.4, the
# original code 41.0 and 38.3), about 190 s of training on one core.
#   flockrl-train experiment=best_reference policy.K=4
defaults:
  - reference
policy:
  hidden: [128]
trainer:
  lr: 2e-4
  lr_schedule: cosine
  lr_final: 0.0
collector:
  num_envs: 8
