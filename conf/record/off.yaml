# No archive.
defaults:
  - /RecordConfig@_here_
  - all
  - _self_
name: "off"  # quoted: YAML reads a bare off as false
enabled: false
