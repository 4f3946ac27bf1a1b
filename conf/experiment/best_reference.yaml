# @package _global_
# The original code's protocol (experiment=reference: 1000-step training and test episodes,
# seed 11) with the best recipe that is stable there (RESULTS.md, "Beyond the paper's
# learner"): one hidden layer of 128, Adam's lr 2e-4 decayed along a cosine to 0, 8 flocks per
# round; beta keeps the paper's floor of 0.5 (decayed to 0 it diverges at this episode length).
# Over 4 training seeds (0, 1, 2, 11), tested at 1000 steps: K = 3 29.7 ± 2.6 (the paper's recipe
# 43.0 ± 1.8, the original code 41.0); at K = 4 it gives 30.7 ± 2.4, and best_reference_k4 (800
# episodes, the validation's choice) 26.0 ± 2.0 (the original code 38.3).
#   flockrl-train experiment=best_reference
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
