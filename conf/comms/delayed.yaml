# Packets arrive `delay` steps late.
defaults:
  - /CommsConfig@_here_
  - _self_
name: delayed
delay: 1
