# `failed_agents` agents per flock crash at `fail_step`: no packets and no control, they coast.
defaults:
  - /CommsConfig@_here_
  - _self_
failed_agents: 5
failure: crash
