# flockrl-fly's primary config: config.yaml under the app's name (its --help, its log file
# flockrl-fly.log in the run directory).
defaults:
  - config
  - _self_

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
