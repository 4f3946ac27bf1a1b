"""Names of the learner's options, free of torch and Hydra: the config checks them (it must import
without torch) and :mod:`flockrl.learn.imitation` implements them (it must import without Hydra)."""

#: What the learner minimizes (trainer.loss): the paper's MSE, or torch's Huber loss.
LOSSES = ("mse", "huber")
#: How its step size moves over the run (trainer.lr_schedule).
LR_SCHEDULES = ("constant", "cosine")
