# Every episode, the training data and the Foxglove view, into <run dir>/archive.mcap.
defaults:
  - /RecordConfig@_here_
  - _self_
enabled: true
every: 1
topics: all
view_hz: 50.0
path: null
