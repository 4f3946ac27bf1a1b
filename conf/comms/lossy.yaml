# Each packet lost with probability `loss`, independently per link and step.
defaults:
  - /comms_lossy_schema@_here_
  - _self_
name: lossy
loss: 0.1
