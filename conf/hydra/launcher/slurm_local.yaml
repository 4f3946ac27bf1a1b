# The Slurm preset's dry run on this machine: the same submitit code path and resources, run by
# submitit's local executor (one subprocess per job).   flockrl-train -m hydra/launcher=slurm_local ...
defaults:
  - submitit_local
timeout_min: 120
cpus_per_task: 1
nodes: 1
tasks_per_node: 1
