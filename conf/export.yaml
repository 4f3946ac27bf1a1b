# flockrl-export's primary config: what every app composes (config.yaml), the checkpoint and the export,
# under the app's name (its --help, its log file flockrl-export.log in the run directory). A preset
# (experiment=...) comes last: it may set any of it.
defaults:
  - ExportAppConfig
  - config
  - _self_
  - experiment: null

checkpoint: null

# flockrl-export: the per-agent step of a checkpoint's GNN as a standalone controller.
export:
  format: onnx
  max_neighbours: 32
  out: null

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
