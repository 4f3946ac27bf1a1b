# flockrl-eval's primary config: what every app composes (config.yaml) and the checkpoint,
# under the app's name (its --help, its log file flockrl-eval.log in the run directory). A preset
# (experiment=...) comes last: it may set any of it.
defaults:
  - EvalAppConfig
  - config
  - _self_
  - experiment: null

checkpoint: null

hydra:
  job:
    name: flockrl-eval
  help:
    header: |-
      flockrl-eval: evaluates a controller (checkpoint=PATH with policy=gnn, or an expert:
      policy=local_expert) against the baselines on the same test flocks.

      Usage: flockrl-eval checkpoint=PATH [group=option ...] [key=value ...]
             flockrl-eval policy=local_expert [key=value ...]
