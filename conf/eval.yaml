# flockrl-eval's primary config: config.yaml under the app's name (its --help, its log file
# flockrl-eval.log in the run directory).
defaults:
  - config
  - _self_

hydra:
  job:
    name: flockrl-eval
  help:
    header: |-
      flockrl-eval: evaluates a controller (checkpoint=PATH with policy=gnn, or an expert:
      policy=local_expert) against the baselines on the same test flocks.

      Usage: flockrl-eval checkpoint=PATH [group=option ...] [key=value ...]
             flockrl-eval policy=local_expert [key=value ...]
