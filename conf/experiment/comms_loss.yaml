# @package _global_
# Cost against message loss (0, 10, 30, 50%) for K = 1..4 and the local expert (which hears the
# same packets); the global expert stays the clairvoyant bound. Models: the baseline (trained
# on the ideal channel); for the loss-trained ones add checkpoint=outputs/experiments/lossy_trained
# hydra.sweep.dir=outputs/experiments/comms_loss_lossy_trained.
#   flockrl-eval -m experiment=comms_loss && flockrl-report outputs/experiments/comms_loss
defaults:
  - override /comms: lossy
checkpoint: outputs/experiments/baseline
hydra:
  sweep:
    dir: outputs/experiments/comms_loss
  sweeper:
    params:
      policy.K: 1,2,3,4
      comms.loss: 0,0.1,0.3,0.5
