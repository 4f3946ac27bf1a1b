"""Imitation learning from DAgger batches, for any env: a FIFO replay buffer, Adam and MSE.

The buffer keeps only what learning needs (the learner's input and the expert's label) per env
step, in a TorchRL :class:`~torchrl.data.ReplayBuffer` over a circular ``LazyTensorStorage``: the
oldest steps are overwritten first.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

from flockrl.errors import BadInput


class ImitationLearner:
    """Fits ``policy`` (a TensorDict module ``obs_key -> action_key``) to ``label_key``."""

    def __init__(
        self,
        policy: nn.Module,
        *,
        obs_key,
        label_key,
        action_key,
        lr: float = 5e-5,
        batch_size: int = 20,
        capacity: int = 10_000,
        device="cpu",
        seed: int = 0,
    ):
        if capacity < batch_size:
            raise BadInput(f"buffer capacity={capacity} is smaller than the batch of {batch_size} steps")
        self.policy = policy
        self.obs_key, self.label_key, self.action_key = obs_key, label_key, action_key
        self.batch_size = batch_size
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=lr, betas=(0.9, 0.999), fused=True)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device),
            sampler=RandomSampler(),
            generator=torch.Generator().manual_seed(seed),
        )

    def add(self, batch: TensorDictBase) -> None:
        """Store every step of a collected batch (any batch shape): learner input and label."""
        self.buffer.extend(batch.select(self.obs_key, self.label_key).reshape(-1))

    def update(self, n_updates: int) -> float:
        """``n_updates`` Adam steps on batches of ``batch_size`` steps; returns the mean loss.

        The batches are drawn in one go (with replacement, as independent draws would be), which
        keeps the replay buffer's per-call cost out of the loop.
        """
        if n_updates <= 0 or len(self.buffer) == 0:
            return float("nan")
        draws = self.buffer.sample(n_updates * self.batch_size)
        draws = draws.reshape(n_updates, self.batch_size)
        total = torch.zeros(())
        self.policy.train()
        for k in range(n_updates):
            sample = draws[k]
            prediction = self.policy(sample.select(self.obs_key)).get(self.action_key)
            loss = nn.functional.mse_loss(prediction, sample.get(self.label_key))
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            total += loss.detach()
        return float(total) / n_updates

    def state_dict(self) -> dict:
        """Adam's state and the batches' random stream: with the buffer's content, an exact resume."""
        return {"optimizer": self.optimizer.state_dict(), "sampling_rng": self.buffer._rng.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer._rng.set_state(state["sampling_rng"])
