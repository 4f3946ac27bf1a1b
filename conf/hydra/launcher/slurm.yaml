# One Slurm job per sweep job (submitit; pip install 'flockrl[slurm]').
#   flockrl-train -m hydra/launcher=slurm hydra.launcher.partition=gpu experiment=velocity
defaults:
  - submitit_slurm
timeout_min: 120
cpus_per_task: 4
mem_gb: 16
nodes: 1
tasks_per_node: 1
