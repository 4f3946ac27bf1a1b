# Training from an MCAP archive alone (archive=PATH): its DAgger episodes replayed in order.
defaults:
  - /collector_offline_schema@_here_
  - _self_
name: offline
epochs: 1
sources: [dagger]
