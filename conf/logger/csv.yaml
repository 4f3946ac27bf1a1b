# TorchRL's CSV logger: <run dir>/csv/scalars/<metric>.csv, one "step,value" line per record.
defaults:
  - /LoggerConfig@_here_
  - _self_
