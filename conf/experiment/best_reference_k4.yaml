# @package _global_
# best_reference at K = 4 with 800 DAgger episodes: of the K = 4 recipes measured at the original
# code's protocol (RESULTS.md) the best on the 100 validation flocks (26.3 ± 0.9; 400 episodes
# 30.8, [256] 29.3), and on the test flocks 26.0 ± 2.0 over 4 training seeds (the original code
# 38.3). About twice best_reference's training time.
#   flockrl-train experiment=best_reference_k4
defaults:
  - best_reference
policy:
  K: 4
trainer:
  episodes: 800
