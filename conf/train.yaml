# flockrl-train's primary config: what every app composes (config.yaml), how the policy learns
# (algorithm, collector, trainer, archive), under the app's name (its --help, its log file
# flockrl-train.log in the run directory). A preset (experiment=...) comes last: it may set any of it.
defaults:
  - TrainAppConfig
  - config
  - algorithm: dagger
  - collector: dagger
  - _self_
  - experiment: null

archive: null

# The paper's learner: a FIFO buffer of 10,000 steps, 200 Adam updates (lr 5e-5, batches of 20
# steps with all agents) after each of 400 episodes.
trainer:
  episodes: 400
  lr: 5e-5
  updates_per_episode: 200
  batch_size: 20
  buffer_capacity: 10000
  eval_every: 50
  eval_episodes: 4
  checkpoint_every: 1
  resume: null
  loss: mse
  huber_delta: 1.0
  clip_prediction: false
  lr_schedule: constant
  lr_final: 0.0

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
