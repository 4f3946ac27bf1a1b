"""Every rule a value must follow, written once: the config's dataclasses (``flockrl/app/config/schemas.py``,
``config.py``) check their options against these, and the library's constructors and methods
their arguments, so ``trainer.lr=inf`` on the command line and ``ImitationLearner(lr=inf)`` are
refused alike, in the same words, each naming its own option or argument. Torch-free.

The rules of the scenario's and the radio's parameters live with their classes
(:class:`~flockrl.sim.scenario.ScenarioConfig`, :class:`~flockrl.sim.comms.CommsConfig`),
which the config and the library share; the lists of allowed values are :mod:`flockrl.options`'.
"""

from __future__ import annotations

from collections.abc import Mapping

from flockrl.errors import Rule, integer, number
from flockrl.options import (
    ACTIVATIONS,
    COLLECTOR_BACKENDS,
    CRITICS,
    INPUT_NORMS,
    KERNELS_SWITCH,
    LOSSES,
    LR_SCHEDULES,
    NEIGHBOUR_BACKENDS,
    OBSERVATION_NORMS,
    PAIR_KERNEL_MODES,
    RECORD_TOPICS,
    REWARDS,
    SHIFTS,
)

#: The largest seed: seeds are offset per collector worker and hashed for the radio, in 64 bits.
MAX_SEED = 2**62
#: Beyond this (action units) the Huber loss is the MSE / 2.
MAX_HUBER_DELTA = 1e6
MAX_K = 64
MAX_WIDTH = 65536


def one_of(allowed: tuple[str, ...]) -> Rule:
    return Rule(lambda v: isinstance(v, str) and v in allowed, f"one of {allowed}")


def counted(what: str = "") -> Rule:
    """An integer >= 1 (``what``: of what)."""
    return Rule(lambda v: integer(v, 1), "an integer >= 1" + (f" ({what})" if what else ""))


def natural(what: str = "") -> Rule:
    """An integer >= 0."""
    return Rule(lambda v: integer(v, 0), "an integer >= 0" + (f" ({what})" if what else ""))


def instance(kind: type | tuple[type, ...], what: str) -> Rule:
    return Rule(lambda v: isinstance(v, kind), what)


def _key(value) -> bool:
    """A TensorDict key: a non-empty string, or a non-empty tuple of them."""
    if isinstance(value, str):
        return bool(value)
    return isinstance(value, tuple) and len(value) > 0 and all(isinstance(k, str) and k for k in value)


def _widths(value) -> bool:
    return not isinstance(value, (str, bytes, Mapping)) and all(integer(h, 1, MAX_WIDTH) for h in list(value))


def _steps(value) -> bool:
    return not isinstance(value, (str, bytes, Mapping)) and all(integer(n, 0) for n in list(value))


def _policy(value) -> bool:
    """A TensorDict policy: callable, with the keys it reads and writes."""
    return callable(value) and hasattr(value, "in_keys") and hasattr(value, "out_keys")


# ------------------------------------------------------------------------ numbers
COUNT = counted()
NATURAL = natural()
#: A run's seed (the config's): below 2^62, as it is offset per collector worker.
SEED = Rule(lambda v: integer(v, 0, MAX_SEED), f"an integer in [0, {MAX_SEED}]")
#: A seed of torch's generators (the library's: an env's, the coin flips', the batches').
RANDOM_SEED = Rule(lambda v: integer(v, 0, 2**63 - 1), "an integer in [0, 2^63)")
PROBABILITY = Rule(lambda v: number(v, 0.0, 1.0), "a probability in [0, 1]")
FLAG = Rule(lambda v: isinstance(v, bool), "true or false")
#: Adam's step size: beyond 1 (or not finite) the first update turns every weight to NaN.
LR = Rule(lambda v: number(v, 0.0, 1.0, above=True), "Adam's step size, a number in (0, 1]")
HUBER_DELTA = Rule(
    lambda v: number(v, 0.0, MAX_HUBER_DELTA, above=True),
    f"a number in (0, {MAX_HUBER_DELTA:g}] (action units; beyond, huber is MSE / 2)",
)
BETA_DECAY = Rule(lambda v: number(v, 0.0, 1.0, above=True), "0 < decay <= 1")
#: The command an action of 1 asks for (None: the paper's units, actions in m/s^2).
ACTION_SCALE = Rule(lambda v: number(v, 0.0, above=True), "a number > 0 (the command an action of 1 asks for)")
VIEW_HZ = Rule(lambda v: number(v, 0.0), "a rate >= 0 (0: every step)")
#: Steps of an episode at which something is looked at (snapshots): each one at most the episode's length.
STEP_LIST = Rule(_steps, "a list of steps >= 0")

# ------------------------------------------------------------------------ choices
SHIFT = one_of(SHIFTS)
ACTIVATION = one_of(ACTIVATIONS)
INPUT_NORM = one_of(INPUT_NORMS)
LOSS = one_of(LOSSES)
LR_SCHEDULE = one_of(LR_SCHEDULES)
BACKEND = one_of(COLLECTOR_BACKENDS)
NEIGHBOURS = one_of(NEIGHBOUR_BACKENDS)
OBSERVATION_NORM = one_of(OBSERVATION_NORMS)
PAIR_KERNEL = one_of(PAIR_KERNEL_MODES)
KERNELS = one_of(KERNELS_SWITCH)
REWARD = one_of(REWARDS)
RECORD_TOPIC = one_of(RECORD_TOPICS)

# ------------------------------------------------------------------- architecture
# PPO (algorithm.* of ippo and mappo, and flockrl.learn.ppo's arguments).
CRITIC = one_of(CRITICS)
DISCOUNT = Rule(lambda v: number(v, 0.0, 1.0), "a discount in [0, 1]")
GAE_LAMBDA = Rule(lambda v: number(v, 0.0, 1.0), "a number in [0, 1]")
CLIP_EPSILON = Rule(lambda v: number(v, 0.0, 1.0, above=True), "a number in (0, 1]")
ENTROPY_COEFF = Rule(lambda v: number(v, 0.0, 1e3), "a number in [0, 1000]")
EPOCHS = Rule(lambda v: integer(v, 1, 10_000), "an integer in [1, 10000]")
MAX_GRAD_NORM = Rule(lambda v: number(v, 0.0, 1e9, above=True), "a number > 0")
SCALE = Rule(lambda v: number(v, 0.0, 1e6, above=True), "a number in (0, 1e6]")

K = Rule(lambda v: integer(v, 1, MAX_K), f"an integer in [1, {MAX_K}] (slots of the aggregation sequence)")
HIDDEN = Rule(_widths, f"a list of layer widths in [1, {MAX_WIDTH}]")

# ---------------------------------------------------------------------- the library
KEY = Rule(_key, "a TensorDict key: a non-empty string or a tuple of them, e.g. ('agents', 'action')")
KEYS = Rule(lambda v: not isinstance(v, (str, tuple)) and len(list(v)) > 0 and all(map(_key, v)), "a list of keys")
POLICY = Rule(_policy, "a TensorDict policy (a module with in_keys and out_keys, e.g. a TensorDictModule)")
CALLABLE = Rule(callable, "a function")
PATH = Rule(lambda v: (isinstance(v, str) and bool(v)) or hasattr(v, "__fspath__"), "a path (a string or a Path)")
MCAP_PATH = Rule(lambda v: str(v).endswith(".mcap"), "a file.mcap")
NAME = Rule(lambda v: isinstance(v, str) and bool(v), "a non-empty string")


def at_most(limit: int, what: str) -> Rule:
    """An integer in [1, ``limit``] (``what``: the limit's name)."""
    return Rule(lambda v: integer(v, 1, limit), f"an integer in [1, {what}={limit}]")


def steps_within(length: int, what: str) -> Rule:
    """A list of steps in [0, ``length``]: an episode of ``length`` steps has no step beyond
    (``what`` says where the length comes from)."""
    return Rule(lambda v: _steps(v) and all(n <= length for n in v), f"a list of steps in [0, {length}]: {what}")


def floor_at_most(start: float, what: str) -> Rule:
    """beta = max(start * decay^n, floor): a floor above the start makes the start meaningless."""
    return Rule(lambda v: number(v, 0.0, 1.0) and v <= start, f"a floor <= {what}={start}")


def final_lr(lr: float, what: str) -> Rule:
    return Rule(lambda v: number(v, 0.0, lr), f"a number in [0, {what}={lr}]")
