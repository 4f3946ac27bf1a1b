# What the sweep presets keep: every 20th episode (all 400 of a training run take 0.5-1.1 GB at
# N = 100); record=all keeps them all.
defaults:
  - /RecordConfig@_here_
  - all
  - _self_
every: 20
