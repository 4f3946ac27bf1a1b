# The run streamed live through foxglove-sdk's WebSocket server (pip install 'flockrl[fly]'):
# in Foxglove, Open connection, ws://127.0.0.1:8765.  flockrl-train viewer=foxglove viewer.port=8765
defaults:
  - none
  - _self_
