# Nothing watched live (the default); the archive holds every step for Foxglove afterwards.
defaults:
  - /ViewerConfig@_here_
  - _self_
host: 127.0.0.1
port: 8765
max_hz: 30.0
