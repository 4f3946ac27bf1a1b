# Sweep jobs as Ray tasks, on a local Ray instance or an existing cluster (pip install 'flockrl[ray]').
#   flockrl-train -m hydra/launcher=ray_jobs experiment=velocity
defaults:
  - ray
ray:
  init:
    num_cpus: 2
    include_dashboard: false
  remote:
    num_cpus: 1
