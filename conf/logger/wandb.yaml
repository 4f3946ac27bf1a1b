# Weights & Biases (pip install 'flockrl[wandb]'):  flockrl-train logger=wandb logger.project=swarms
defaults:
  - /WandbConfig@_here_
  - _self_
experiment: null
project: flockrl
entity: null
group: null
tags: []
offline: false
