# flockrl-train and flockrl-eval: every value of a run. Types and descriptions are the dataclass
# schemas in flockrl/app/config.py (flockrl-train --help lists them); scenarios come from the
# installed scenario plugins, with their own defaults.
defaults:
  - AppConfig
  - scenario: random_flock
  - policy: gnn
  - algorithm: dagger
  - expert: global_expert
  - comms: ideal
  - collector: dagger
  - record: all
  - logger: none
  - viewer: none
  - _self_
  - experiment: null
  - override hydra/help: flockrl

seed: 0
device: cpu
threads: null
checkpoint: null
archive: null

env:
  neighbours: auto
  compile: true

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

# flockrl-export: the per-agent step of a checkpoint's GNN as a standalone controller.
export:
  format: onnx
  max_neighbours: 32
  out: null

# flockrl-fly: one process per robot over zenoh, a world process for physics and motion capture.
fly:
  mode: lockstep
  robots: 10
  steps: 200
  seconds: 30.0
  rate_hz: 20.0
  max_age: 3
  max_neighbours: 32
  kill_at: {}
  restart_at: {}
  start: null
  listen: []
  swarm: null
  live: false
  ready_timeout: 60.0
  lockstep_timeout: 10.0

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
      _target_: flockrl.app.paths.CheckPaths
