# Packets arrive `delay` steps late.
defaults:
  - /comms_delayed_schema@_here_
  - _self_
name: delayed
delay: 1
