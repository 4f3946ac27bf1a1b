# flockrl-train and flockrl-eval. Every group option is backed by a dataclass schema
# (flockrl/config.py); scenarios come from the installed scenario plugins.
defaults:
  - app_schema
  - scenario: random_flock
  - policy: gnn
  - expert: global
  - comms: ideal
  - collector: dagger
  - trainer: default
  - eval: default
  - _self_
  - experiment: null

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
