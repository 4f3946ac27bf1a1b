# DAgger imitates the global expert (the paper's choice).
defaults:
  - /schema/expert/global@_here_
  - _self_
name: global
