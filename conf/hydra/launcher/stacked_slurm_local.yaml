# The stacked Slurm preset's dry run on this machine: the same submitit code path, each group one
# subprocess of submitit's local executor.   flockrl-train -m hydra/launcher=stacked_slurm_local ...
defaults:
  - stacked
submitit:
  cluster: local
  timeout_min: 120
  cpus_per_task: 2
  nodes: 1
  tasks_per_node: 1
