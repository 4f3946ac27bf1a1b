# TensorBoard event files in <run dir>/tensorboard (pip install 'flockrl[tensorboard]');
# `tensorboard --logdir outputs` shows every run.
defaults:
  - /logger_tensorboard_schema@_here_
  - _self_
name: tensorboard
