# Weights & Biases (pip install 'flockrl[wandb]'):  flockrl-train logger=wandb logger.project=swarms
defaults:
  - /WandbConfig@_here_
  - _self_
name: wandb
experiment: null
project: flockrl
entity: null
group: null
tags: []
offline: false
