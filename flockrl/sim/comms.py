"""The radio between neighbours, as settings: :class:`CommsConfig` (what ``comms=`` and
``FlockingEnv(comms=...)`` take) and the size of what an agent broadcasts. Torch-free: the app's
config reads it; :mod:`flockrl.sim.channel` carries the packets.
"""

from __future__ import annotations

from dataclasses import dataclass

from flockrl.errors import check, integer, number
from flockrl.options import FAILURES, MESSAGE_DTYPES

#: Bytes per float of a packet's payload.
DTYPE_BYTES = {"float32": 4, "float16": 2}


@dataclass
class CommsConfig:
    """The radio between neighbours (see flockrl.sim.comms); the defaults are the ideal channel."""

    name: str = "ideal"
    loss: float = 0.0  # probability that a packet is lost
    burst_length: int = 1  # steps lost together (1: independent per link and step)
    delay: int = 0  # steps packets travel
    failed_agents: int = 0  # agents per flock that fail
    failure: str = "silent"  # "silent": stop transmitting; "crash": also stop obeying
    fail_step: int = 0  # the step they fail at
    message_dtype: str = "float32"  # the messages' floats on the wire: float32, or float16 (half the bytes)

    def __post_init__(self):
        check(
            "comms",
            [
                (number(self.loss, 0.0, 1.0), "loss", self.loss, "a probability in [0, 1]"),
                (integer(self.burst_length, 1), "burst_length", self.burst_length, "an integer >= 1 (steps)"),
                (integer(self.delay, 0), "delay", self.delay, "an integer >= 0 (steps)"),
                (integer(self.failed_agents, 0), "failed_agents", self.failed_agents, "an integer >= 0"),
                (self.failure in FAILURES, "failure", self.failure, f"one of {FAILURES}"),
                (integer(self.fail_step, 0), "fail_step", self.fail_step, "an integer >= 0"),
                (self.message_dtype in MESSAGE_DTYPES, "message_dtype", self.message_dtype, f"one of {MESSAGE_DTYPES}"),
            ],
        )

    @property
    def faulty(self) -> bool:
        """Whether anything differs from the ideal channel."""
        return self.loss > 0 or self.delay > 0 or self.failed_agents > 0


#: The largest finite float16: a float16 message saturates there (as a careful encoder would), not at inf.
FLOAT16_MAX = 65504.0


def bytes_per_packet(K: int, dtype: str = "float32") -> int:
    """What one agent broadcasts per step: its position and velocity (float32) and its message,
    K - 1 slots of 6 features in ``dtype``."""
    return 4 * 4 + 6 * (K - 1) * DTYPE_BYTES[dtype]
