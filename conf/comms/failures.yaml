# `failed_agents` agents per flock fall silent from `fail_step` on: no packets, but they keep flying.
defaults:
  - /CommsConfig@_here_
  - _self_
failed_agents: 5
failure: silent
