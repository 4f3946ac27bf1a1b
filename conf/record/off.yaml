# No archive.
defaults:
  - /RecordConfig@_here_
  - all
  - _self_
enabled: false
