# flockrl-export's primary config: config.yaml under the app's name (its --help, its log file
# flockrl-export.log in the run directory).
defaults:
  - config
  - _self_

hydra:
  run:
    dir: outputs/exports/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: flockrl-export
  help:
    header: |-
      flockrl-export: writes a checkpoint's per-agent controller (one robot's control period of the
      GNN, Algorithm 1) as an ONNX model or a dependency-free C file, with its manifest.

      Usage: flockrl-export checkpoint=PATH [export.format=onnx|c] [key=value ...]
