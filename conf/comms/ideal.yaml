# Every packet arrives at once (the paper's assumption).
defaults:
  - /CommsConfig@_here_
  - _self_
