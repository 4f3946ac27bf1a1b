# Training from an MCAP archive alone (archive=PATH): its DAgger episodes replayed in order.
defaults:
  - /OfflineConfig@_here_
  - _self_
epochs: 1
sources: [dagger]
