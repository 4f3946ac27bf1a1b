# Packets arrive `delay` steps late.
defaults:
  - /CommsConfig@_here_
  - _self_
delay: 1
