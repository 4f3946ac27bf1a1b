# Packets lost in bursts: blocks of `burst_length` steps per link, each lost with probability `loss`.
defaults:
  - /CommsConfig@_here_
  - _self_
loss: 0.1
burst_length: 10
