# Each packet lost with probability `loss`, independently per link and step.
defaults:
  - /CommsConfig@_here_
  - _self_
loss: 0.1
