# No experiment tracking (the default): metrics.jsonl and results.json in the run directory hold
# every figure.
defaults:
  - /LoggerConfig@_here_
  - _self_
