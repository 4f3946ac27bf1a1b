"""A delay line: what went in ``length`` steps ago comes out, for per-agent tensors.

The env carries the line's content in its state as a queue ``[B, N, length, F]``, oldest first,
so that it is a pure function of the tensordict (TorchRL's stateless-env convention). Both
delays of the env use it: observations that arrive late (a scenario's ``observation_delay``)
and packets in flight on a delayed radio (:class:`flockrl.sim.comms.Channel`).
"""

from __future__ import annotations

import torch
from torch import Tensor

#: The queue's slot axis: after the batch and agent dimensions.
SLOT_DIM = 2


class DelayLine:
    def __init__(self, length: int):
        if length < 1:
            raise ValueError(f"a delay line holds length >= 1 steps, not {length}")
        self.length = length

    def queue_shape(self, value_shape: tuple[int, ...]) -> tuple[int, ...]:
        """The carried queue's shape for values of ``value_shape`` ``[B, N, F]``."""
        return (*value_shape[:SLOT_DIM], self.length, *value_shape[SLOT_DIM:])

    def start(self, value: Tensor) -> Tensor:
        """A queue as if ``value`` had gone in at every one of the last ``length`` steps."""
        return value.unsqueeze(SLOT_DIM).expand(self.queue_shape(tuple(value.shape))).clone()

    @staticmethod
    def push(queue: Tensor, value: Tensor) -> tuple[Tensor, Tensor]:
        """``value`` goes in; returns what went in ``length`` steps ago, and the new queue."""
        rest = queue.narrow(SLOT_DIM, 1, queue.shape[SLOT_DIM] - 1)
        return queue.select(SLOT_DIM, 0), torch.cat([rest, value.unsqueeze(SLOT_DIM)], SLOT_DIM)
