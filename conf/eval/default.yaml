# 20 test episodes, the same flocks for every controller.
defaults:
  - /eval_default_schema@_here_
  - _self_
