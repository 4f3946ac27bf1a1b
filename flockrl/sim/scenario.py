"""The scenario interface and the plugin registry.

A scenario decides, and only decides:

* its parameters and their defaults (a dataclass, ``Config``): at least N, R, rho, dt, u_max and
  the episode length, which every scenario has (:class:`ScenarioConfig`), plus its own;
* the initial state (:meth:`Scenario.initial_state`);
* which agents obey commands (:meth:`Scenario.obeys_commands`; leaders, for instance, do not);
* the dynamics variant: how dt is drawn (:meth:`Scenario.draw_dt`, from the state's own noise), how commands are scaled
  (:attr:`Scenario.command_scale`, the l of ``u = l * pi(x / l)``) and clipped (``u_max``), the
  vehicle's response (:meth:`Scenario.move`, a point mass by default) and how many steps late
  observations arrive (:attr:`Scenario.observation_delay`).

The env does everything else: neighbours, features, experts, history, cost, specs, resets.

Scenarios are found through the Python entry-point group ``flockrl.scenarios`` (name -> class;
the registry and its config schema cache are in flockrl.sim.plugins and
flockrl.app.config.schema_cache); the built-in ones in ``scenarios/`` are registered exactly that
way, in flockrl's own ``pyproject.toml``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from flockrl.errors import BadInput, PluginError, integer, number, require
from flockrl.sim.flocking import point_mass_step
from flockrl.sim.noise import FlockNoise
from flockrl.sim.plugins import available_scenarios, load_plugin, scenario_entry_points

__all__ = [
    "Scenario",
    "ScenarioConfig",
    "available_scenarios",
    "load_scenario_class",
    "make_scenario",
    "scenario_entry_points",
]

#: Bounds on a scenario's parameters: far beyond any flock, and within them a float32 state stays finite.
MAX_AGENTS = 10**6
MAX_LENGTH = 1e6  # m: radii, spacings, discs
MAX_SPEED = 1e6  # m/s (speeds), m/s^2 (accelerations)
MAX_DT = 10.0  # s
MAX_STEPS = 10**7
#: float32's resolution at 1: a change of a velocity of 1 m/s (or of a position 1 radius out) below
#: this is lost in the rounding, so a flock that cannot change more than this shows nothing.
RESOLUTION = 2.0**-23


def smallest_dt(u_max: float, max_steps: int, radius: float) -> float:
    """The smallest time step at which a command can move a flock measurably: per step, the largest
    command changes a velocity of 1 m/s by float32's resolution, and over an episode it moves an
    agent from rest by that resolution of the radius (``1/2 u_max (max_steps dt)^2``)."""
    return max(RESOLUTION / u_max, (2 * RESOLUTION * radius / u_max) ** 0.5 / max_steps)


@dataclass
class ScenarioConfig:
    """The parameters every scenario has; a scenario's ``Config`` subclasses it with its own.

    Each field is a Hydra option, ``scenario.<field>``, whose description is the comment beside it.

    Args:
        name (str, optional): the scenario's entry-point name, set when it is built by name. Defaults to ``None``.
        n_agents (int, optional): N, the agents per flock. Defaults to ``100``.
        radius (float, optional): R, the communication and sensing radius (m). Defaults to ``1.0``.
        rho (float, optional): the collision potential's cut-off (m); None means rho = R. Defaults to ``None``.
        dt (float, optional): the sampling time T_s (s). Defaults to ``0.01``.
        u_max (float, optional): the per-axis saturation of the applied command (m/s^2). Defaults to ``100.0``.
        max_steps (int, optional): the episode length. Defaults to ``1000``.

    Examples:
        >>> from flockrl import ScenarioConfig
        >>> ScenarioConfig(n_agents=10, max_steps=5)
        ScenarioConfig(name=None, n_agents=10, radius=1.0, rho=None, dt=0.01, u_max=100.0, max_steps=5)
        >>> ScenarioConfig(n_agents=1)
        Traceback (most recent call last):
        ...
        flockrl.errors.BadInput: scenario.n_agents=1 is not allowed: expected an integer in [2, 1000000]
    """

    name: str | None = None  # the scenario's entry-point name (set when it is built by name)
    n_agents: int = 100  # N: agents per flock
    radius: float = 1.0  # R: communication and sensing radius (m)
    rho: float | None = None  # cut-off of the collision potential; None means rho = R
    dt: float = 0.01  # sampling time T_s (s)
    u_max: float = 100.0  # per-axis saturation of the applied command (m/s^2)
    max_steps: int = 1000  # episode length

    def __post_init__(self):
        self.check(integer(self.n_agents, 2, MAX_AGENTS), "n_agents", f"an integer in [2, {MAX_AGENTS}]")
        self.check(number(self.radius, 0, MAX_LENGTH, above=True), "radius", f"a radius in (0, {MAX_LENGTH:g}] m")
        self.check(
            self.rho is None or number(self.rho, 0, MAX_LENGTH, above=True),
            "rho",
            f"a cut-off in (0, {MAX_LENGTH:g}] m, or None for rho = radius",
        )
        self.check(number(self.dt, 0, MAX_DT, above=True), "dt", f"a time step in (0, {MAX_DT:g}] s")
        self.check(number(self.u_max, 0, MAX_SPEED, above=True), "u_max", f"a saturation in (0, {MAX_SPEED:g}] m/s^2")
        self.check(integer(self.max_steps, 1, MAX_STEPS), "max_steps", f"an episode length in [1, {MAX_STEPS}] steps")
        self.check(self.name is None or isinstance(self.name, str), "name", "the scenario's entry-point name, or None")
        least = smallest_dt(self.u_max, self.max_steps, self.radius)
        self.check(
            self.dt >= least,
            "dt",
            f"a time step >= {least:.3g} s with scenario.u_max={self.u_max:g}, scenario.max_steps={self.max_steps} and "
            f"scenario.radius={self.radius:g}: below it no command moves the flock measurably in float32 "
            "(every controller would cost the same)",
        )

    def check(self, ok: bool, name: str, allowed: str) -> None:
        """The error a bad parameter gets, naming it as the config does: ``scenario.<name>``."""
        require(ok, f"scenario.{name}", getattr(self, name), allowed)


class Scenario:
    """The base class of a scenario plugin: its parameters, initial state and dynamics variant.

    The module docstring says what a scenario decides. A plugin is one class: ``Config`` and :meth:`initial_state`;
    the other hooks have the paper's defaults. Its name is the one its entry point gives it (``self.name``). The
    attributes below are class defaults that ``__init__`` may set per instance from the config (e.g. a vehicle model
    chosen by a parameter).

    Args:
        config (ScenarioConfig): its parameters, an instance of the class's ``Config``.

    Examples:
        >>> import dataclasses, torch
        >>> from flockrl import FlockingEnv, Scenario, ScenarioConfig
        >>> @dataclasses.dataclass
        ... class LineConfig(ScenarioConfig):
        ...     spacing: float = 0.5  # m between neighbours
        >>> class Line(Scenario):  # agents in a row, at random velocities
        ...     Config = LineConfig
        ...     def initial_state(self, n_flocks, generator, device):
        ...         x = torch.arange(self.config.n_agents, device=device) * self.config.spacing
        ...         position = torch.stack([x, torch.zeros_like(x)], -1).expand(n_flocks, -1, -1).clone()
        ...         velocity = torch.rand(position.shape, generator=generator, device=device)
        ...         return {"position": position, "velocity": velocity}
        >>> env = FlockingEnv(Line(LineConfig(n_agents=10, max_steps=5)), num_envs=2, compile=False, seed=0)
        >>> env.rollout(5)["privileged", "position"].shape
        torch.Size([2, 5, 10, 2])
    """

    Config: ClassVar[type[ScenarioConfig]] = ScenarioConfig
    #: The policy and the experts see positions and velocities divided by l and their command
    #: is multiplied by l: ``u = l * pi(x / l)``.
    command_scale: float = 1.0
    #: Observations (features, graph, experts) are computed from the state this many steps ago.
    observation_delay: int = 0
    #: Per-agent state the scenario carries besides position and velocity: name -> (trailing
    #: shape, dtype). It lives under ("agents", name) in the env's tensordicts.
    extra_state: dict[str, tuple[tuple[int, ...], torch.dtype]] = {}
    #: Whether :meth:`draw_dt` draws random step lengths (the env then carries a noise key per flock).
    random_steps: bool = False
    #: The config fields only :meth:`initial_state` reads: flocks of configs that differ in nothing
    #: else step alike, in one transition (flockrl's stacked launcher stacks a sweep over them).
    reset_only: tuple[str, ...] = ()

    def step_config(self) -> dict:
        """The config's fields but :attr:`reset_only`: what the flocks' steps depend on."""
        return {k: v for k, v in dataclasses.asdict(self.config).items() if k not in self.reset_only}

    @property
    def action_limit(self) -> float:
        """The bound of the policy's action per axis: the command's u_max, in the policy's units."""
        return self.config.u_max / self.command_scale

    def __init__(self, config: ScenarioConfig):
        require(
            isinstance(config, type(self).Config),
            "config",
            config,
            f"a {type(self).Config.__name__} (the scenario {type(self).__name__}'s parameters)",
        )
        self.config = config

    @property
    def name(self) -> str | None:
        return self.config.name

    def initial_state(self, n_flocks: int, generator: torch.Generator, device: torch.device) -> dict[str, Tensor]:
        """``position`` and ``velocity`` ``[n_flocks, N, 2]`` plus any :attr:`extra_state`."""
        raise NotImplementedError

    def draw_dt(self, n_flocks: int, noise: FlockNoise | None, device: torch.device) -> Tensor:
        """The length of the coming step for each flock, ``[n_flocks]``.

        A scenario whose steps are random sets :attr:`random_steps` and draws them from ``noise``
        (:class:`~flockrl.sim.noise.FlockNoise`: counter-based, from the key each flock carries
        and the step), so the step stays a pure function of the state; otherwise ``noise`` is None.
        """
        return torch.full((n_flocks,), self.config.dt, device=device)

    def obeys_commands(self, state: Any) -> Tensor | None:
        """``[B, N]`` bool of the agents that apply their command (None: all of them).

        ``state`` holds the ("agents", ...) entries of the current step.
        """
        return None

    def move(self, state: Any, command: Tensor, dt: Tensor) -> dict[str, Tensor]:
        """Advance the vehicles by ``dt`` under the (scaled, clipped) ``command``.

        ``state`` holds the ("agents", ...) entries of the current step; returns the new
        ``position``, ``velocity`` and extra state. The default is the paper's point mass.
        """
        position, velocity = point_mass_step(state["position"], state["velocity"], command, dt)
        return {"position": position, "velocity": velocity}


def load_scenario_class(name: str) -> type[Scenario]:
    """The scenario class registered as ``name``, with a clear error when it cannot be had."""
    cls = load_plugin(name)
    if not (isinstance(cls, type) and issubclass(cls, Scenario)):
        value = scenario_entry_points()[name].value
        raise PluginError(f"entry point {name!r} = '{value}' is not a flockrl.sim.scenario.Scenario subclass")
    return cls


def make_scenario(name: str = "random_flock", **params: Any) -> Scenario:
    """Build a scenario from its name (an entry point of ``flockrl.scenarios``) and its parameters.

    Args:
        name (str, optional): the scenario's name. Defaults to ``"random_flock"``.
        **params: its parameters, fields of its ``Config``; ``None`` values keep the defaults.

    Examples:
        >>> from flockrl import make_scenario
        >>> scenario = make_scenario("leaders", n_agents=10, max_steps=None)
        >>> scenario.name, scenario.config.n_agents, scenario.config.max_steps, scenario.config.n_leaders
        ('leaders', 10, 200, 2)
    """
    require(isinstance(name, str), "scenario", name, f"a scenario's name: one of {available_scenarios()}")
    cls = load_scenario_class(name)
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(params) - fields)
    if unknown:
        raise BadInput(
            f"scenario {name!r} has no parameter(s) {unknown}; its parameters are {sorted(fields - {'name'})}"
        )
    given = {k: v for k, v in params.items() if v is not None}
    given["name"] = name
    return cls(cls.Config(**given))
