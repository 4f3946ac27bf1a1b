# What every app composes: its primary config (train.yaml, eval.yaml, export.yaml, fly.yaml) adds
# the app's own sections and schema. Types and descriptions are the dataclass schemas in
# flockrl/app/config/__init__.py (each app's --help lists the options it reads); scenarios come from the
# installed scenario plugins, with their own defaults.
defaults:
  - scenario: random_flock
  - policy: gnn
  - expert: global_expert
  - comms: ideal
  - record: all
  - logger: none
  - viewer: none
  - _self_
  - override hydra/help: flockrl

seed: 0
device: cpu
threads: null

env:
  neighbours: auto
  compile: true
  pair_kernel: auto

eval:
  episodes: 20
  steps: null
  seed: 1234
  baselines: [local_expert, global_expert]
  snapshot_steps: null  # the first and the last step
  plots: true
  scenario: {}
  validation_episodes: 0
  validation_seed: 777

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    check_paths:  # hydra.run.dir and hydra.sweep.dir, before they are made: one line where they cannot be
      _target_: flockrl.app.rundir.callback.CheckPaths
