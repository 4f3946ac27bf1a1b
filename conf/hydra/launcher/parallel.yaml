# Jobs side by side on this machine (joblib's loky processes); each job gets cores / n_jobs
# torch threads unless `threads` is set.   flockrl-train -m hydra/launcher=parallel ...
defaults:
  - joblib
n_jobs: 2
