"""The radio between neighbours, as settings: :class:`CommsConfig` (what ``comms=`` and
``FlockingEnv(comms=...)`` take) and the size of what an agent broadcasts. Torch-free: the app's
config reads it; :mod:`flockrl.sim.channel` carries the packets.
"""

from __future__ import annotations

from dataclasses import dataclass

from flockrl.errors import check, integer, number, require
from flockrl.options import FAILURES, MESSAGE_DTYPES

#: Bytes per float of a packet's payload.
DTYPE_BYTES = {"float32": 4, "float16": 2}


@dataclass
class CommsConfig:
    """The radio between neighbours: packet loss, delay and failing agents; the defaults are the ideal channel.

    What ``comms=`` and ``FlockingEnv(comms=...)`` take; :mod:`flockrl.sim.channel` carries the packets.

    Args:
        name (str, optional): what the radio is called (the ``comms`` option it came from). Defaults to ``"ideal"``.
        loss (float, optional): the probability that a packet is lost. Defaults to ``0.0``.
        burst_length (int, optional): the steps lost together (1: independent per link and step). Defaults to ``1``.
        delay (int, optional): the steps packets travel. Defaults to ``0``.
        failed_agents (int, optional): the agents per flock that fail. Defaults to ``0``.
        failure (str, optional): ``"silent"``: failed agents stop transmitting; ``"crash"``: they also stop obeying.
            Defaults to ``"silent"``.
        fail_step (int, optional): the step they fail at. Defaults to ``0``.
        message_dtype (str, optional): the messages' floats on the wire, ``"float32"`` or ``"float16"`` (half the
            bytes). Defaults to ``"float32"``.

    Examples:
        >>> from flockrl import CommsConfig, FlockingEnv, LocalExpert
        >>> lossy = CommsConfig(name="lossy", loss=0.3, delay=1)
        >>> env = FlockingEnv("random_flock", num_envs=2, n_agents=10, comms=lossy, compile=False, seed=0)
        >>> env.rollout(5, LocalExpert())["next", "agents", "reward"].shape
        torch.Size([2, 5, 10, 1])
    """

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
                (isinstance(self.name, str) and bool(self.name), "name", self.name, "a name, e.g. 'lossy'"),
                (number(self.loss, 0.0, 1.0), "loss", self.loss, "a probability in [0, 1]"),
                (integer(self.burst_length, 1), "burst_length", self.burst_length, "an integer >= 1 (steps)"),
                (integer(self.delay, 0), "delay", self.delay, "an integer >= 0 (steps)"),
                (integer(self.failed_agents, 0), "failed_agents", self.failed_agents, "an integer >= 0"),
                (self.failure in FAILURES, "failure", self.failure, f"one of {FAILURES}"),
                (integer(self.fail_step, 0), "fail_step", self.fail_step, "an integer >= 0"),
                (self.message_dtype in MESSAGE_DTYPES, "message_dtype", self.message_dtype, f"one of {MESSAGE_DTYPES}"),
            ],
        )

    def fits(self, n_agents: int, max_steps: int, where: str = "scenario") -> None:
        """The radio can show something in episodes of ``max_steps`` steps of ``n_agents`` agents
        (``where``: how they are named): a packet that travels the whole episode never arrives,
        agents that fail after it never fail, and a flock has only so many agents to fail."""
        require(
            self.delay < max_steps,
            "comms.delay",
            self.delay,
            f"fewer steps than the episodes of {where}.max_steps={max_steps} (a packet that travels "
            "the whole episode never arrives: every agent would fly alone)",
        )
        require(
            self.failed_agents <= n_agents,
            "comms.failed_agents",
            self.failed_agents,
            f"at most the flock's {where}.n_agents={n_agents}",
        )
        if self.failed_agents:
            require(
                self.fail_step < max_steps,
                "comms.fail_step",
                self.fail_step,
                f"a step within the episodes of {where}.max_steps={max_steps}",
            )
        everyone = self.failed_agents == n_agents and self.fail_step == 0
        require(
            not (everyone and self.failure == "crash"),
            "comms.failed_agents",
            self.failed_agents,
            f"fewer than the flock's {where}.n_agents={n_agents}, or a later comms.fail_step, with "
            "comms.failure=crash (no agent would ever obey a command: every controller would cost the same)",
        )

    def silence(self, n_agents: int) -> str | None:
        """Why no packet ever arrives on this radio, where none does: the flock without its radio,
        which a user may mean (a baseline), so the app says it in one line rather than refusing."""
        if self.loss == 1:
            return "comms.loss=1: every packet is lost, so every agent flies alone (the flock without its radio)"
        if self.failed_agents == n_agents and self.fail_step == 0:
            return (
                f"comms.failed_agents={n_agents} at comms.fail_step=0: every agent is silent from the start, so "
                "every agent flies alone (the flock without its radio)"
            )
        return None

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
