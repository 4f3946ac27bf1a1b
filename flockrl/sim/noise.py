"""Random numbers a step draws from the state it is given, as Brax carries its key: counter-based,
a pure function of each flock's key and step.

A scenario whose steps are random (``Scenario.random_steps``: quadrotor_lite's dt ~ N(0.12 s,
0.018 s)) draws them from a :class:`FlockNoise`, which hashes (the flock's key, the step, the
draw's number); the env carries the key per flock (``("state", "noise_key")``, drawn at reset
from the env's stream). So stepping twice from the same state gives the same step, on any
back-end, and the env's own stream is touched only by resets.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from flockrl.sim.channel import hash32

#: Keeps these draws apart from the radio's (which hashes its own key with the link and step).
_SALT = 0x6E6F6973


class FlockNoise:
    """Uniform and normal numbers for ``B`` flocks at one step: ``key`` and ``step`` are ``[B]``
    int64 (values below 2^32). Each call draws new numbers (a counter numbers the draws), the
    same ones for the same key, step and sequence of calls."""

    def __init__(self, key: Tensor, step: Tensor):
        self.key, self.step = key, step
        self.drawn = 0

    def _bits(self, shape: tuple[int, ...]) -> Tensor:
        n = math.prod(shape)
        count = torch.arange(self.drawn, self.drawn + n, device=self.key.device, dtype=torch.int64).reshape(shape)
        self.drawn += n
        lead = (-1,) + (1,) * len(shape)
        base = hash32(hash32(self.key ^ _SALT) ^ self.step).reshape(lead)
        return hash32(base ^ count)

    def uniform(self, *shape: int) -> Tensor:
        """``[B, *shape]`` float32 uniforms in (0, 1)."""
        return ((self._bits(shape).to(torch.float64) + 0.5) * (1.0 / 2**32)).to(torch.float32)

    def normal(self, *shape: int) -> Tensor:
        """``[B, *shape]`` float32 standard normals (Box-Muller on two uniforms)."""
        u1 = (self._bits(shape).to(torch.float64) + 0.5) * (1.0 / 2**32)
        u2 = (self._bits(shape).to(torch.float64) + 0.5) * (1.0 / 2**32)
        return ((-2.0 * u1.log()).sqrt() * torch.cos(2 * math.pi * u2)).to(torch.float32)
