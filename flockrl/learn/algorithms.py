"""The algorithm registry: flockrl's own (:data:`flockrl.options.ALGORITHMS`: ``dagger``,
``ippo`` and ``mappo``) and every installed plugin's, an entry point of group
``flockrl.algorithms`` naming an :class:`~flockrl.learn.algorithm.Algorithm` subclass whose
``Config`` (a dataclass deriving from ``flockrl.app.config.algorithm_schemas.AlgorithmConfig``) is its
config group option ``algorithm=<name>``, as a scenario plugin's is. A new algorithm is one
module (the class, its Config and ``from_run``) and one entry point, or one yaml in
``conf/algorithm/`` for flockrl's own. Torch-free: the classes are imported when asked for.

    # pyproject.toml of a plugin package
    [project.entry-points."flockrl.algorithms"]
    my_algo = "my_package.my_algo:MyAlgo"
"""

from __future__ import annotations

from importlib.metadata import EntryPoint

from flockrl.errors import BadInput
from flockrl.options import ALGORITHMS
from flockrl.sim.plugins import load_entry_point, plugin_entry_points

ENTRY_POINT_GROUP = "flockrl.algorithms"
#: flockrl's own algorithms' classes (their options are conf/algorithm/<name>.yaml).
_PPO = "flockrl.learn.ppo_algorithm:PPO"
OWN = dict(zip(ALGORITHMS, ("flockrl.learn.dagger:DAgger", _PPO, _PPO)))


def plugin_algorithms() -> dict[str, EntryPoint]:
    """The installed algorithm plugins, by name (flockrl's own names are not theirs to take)."""
    return {name: ep for name, ep in plugin_entry_points(ENTRY_POINT_GROUP).items() if name not in OWN}


def available_algorithms() -> tuple[str, ...]:
    """Every algorithm flockrl-train can run: flockrl's own, then the plugins'."""
    return ALGORITHMS + tuple(sorted(plugin_algorithms()))


def algorithm_class(name: str) -> type:
    """The Algorithm subclass of ``algorithm=name``."""
    own = {n: EntryPoint(n, value, ENTRY_POINT_GROUP) for n, value in OWN.items()}
    cls = load_entry_point("algorithm", ENTRY_POINT_GROUP, name, own | plugin_algorithms())
    from flockrl.learn.algorithm import Algorithm

    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise BadInput(f"algorithm plugin {name!r}: {cls!r} is not an Algorithm subclass (flockrl.learn.algorithm)")
    return cls
