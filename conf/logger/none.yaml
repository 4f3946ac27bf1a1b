# No experiment tracking (the default): metrics.jsonl and results.json in the run directory hold
# every figure.
defaults:
  - /logger_none_schema@_here_
  - _self_
name: none
