# TensorBoard event files in <run dir>/tensorboard (pip install 'flockrl[tensorboard]');
# `tensorboard --logdir outputs` shows every run.
defaults:
  - /LoggerConfig@_here_
  - _self_
