# DAgger imitates the local expert.
defaults:
  - /schema/expert/local@_here_
  - _self_
name: local
