# TorchRL's CSV logger: <run dir>/csv/scalars/<metric>.csv, one "step,value" line per record.
defaults:
  - /logger_csv_schema@_here_
  - _self_
name: csv
