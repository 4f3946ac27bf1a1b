# flockrl-fly's primary config: what every app composes (config.yaml), the checkpoint and the flight,
# under the app's name (its --help, its log file flockrl-fly.log in the run directory). A preset
# (experiment=...) comes last: it may set any of it.
defaults:
  - FlyAppConfig
  - config
  - _self_
  - experiment: null

checkpoint: null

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
    dir: outputs/flights/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: flockrl-fly
  help:
    header: |-
      flockrl-fly: flies a checkpoint's controller as one process per robot over zenoh, a world
      process standing in for the physics and the motion capture; writes flight.json and the
      flight's archive.

      Usage: flockrl-fly checkpoint=PATH [fly.mode=lockstep|realtime] [fly.robots=N] [key=value ...]
