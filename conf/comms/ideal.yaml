# Every packet arrives at once (the paper's assumption).
defaults:
  - /comms_ideal_schema@_here_
  - _self_
name: ideal
