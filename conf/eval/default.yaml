# 20 test episodes, the same flocks for every controller.
defaults:
  - /schema/eval/default@_here_
  - _self_
