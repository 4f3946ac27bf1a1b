# flockrl-train's primary config: config.yaml under the app's name (its --help, its log file
# flockrl-train.log in the run directory).
defaults:
  - config
  - _self_

hydra:
  job:
    name: flockrl-train
  help:
    header: |-
      flockrl-train: trains a decentralized flocking controller (the aggregation GNN) by DAgger, or
      from an archive (collector=offline), or by PPO (algorithm=ippo or algorithm=mappo), then
      evaluates it against the experts.

      Usage: flockrl-train [group=option ...] [key=value ...]    one run, under outputs/runs/
             flockrl-train -m key=a,b [...]                      a sweep, under outputs/multirun/
