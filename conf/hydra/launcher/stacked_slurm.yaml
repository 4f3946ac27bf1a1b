# The stacked launcher with one Slurm job per group (submitit; pip install 'flockrl[slurm]'):
#   flockrl-train -m hydra/launcher=stacked_slurm hydra.launcher.submitit.slurm_partition=cpu seed=0,1,2
defaults:
  - stacked
submitit:
  cluster: slurm
  timeout_min: 120
  cpus_per_task: 4
  mem_gb: 16
  nodes: 1
  tasks_per_node: 1
