"""The tiny preset, defined once: the smallest job the apps run, and :func:`tiny_preset` for a
test's own variant of it (a few options changed, added or left out)."""

from __future__ import annotations

#: The tiny preset: a round of one flock of 5 agents for 4 steps, one update, one episode of each
#: test; compiling the env (seconds per run) is left off.
TINY = [
    "env.compile=false",
    "scenario.n_agents=5",
    "scenario.max_steps=4",
    "trainer.episodes=1",
    "trainer.updates_per_episode=1",
    "trainer.eval_episodes=1",
    "eval.episodes=1",
]


def key(override: str) -> str:
    """The option an override sets (``+eval.scenario.v_init=1`` sets eval.scenario.v_init)."""
    return override.split("=", 1)[0].lstrip("+~")


def tiny_preset(*changes: str, without: tuple[str, ...] = ()) -> list[str]:
    """TINY with ``changes`` (each ``key=value`` replaces TINY's value of that key, or is added) and
    without the options whose key starts with one of ``without`` (``"trainer."``: every trainer option).

    >>> tiny_preset("scenario.n_agents=8", "seed=3", without=("trainer.",))
    ['env.compile=false', 'scenario.n_agents=8', 'scenario.max_steps=4', 'eval.episodes=1', 'seed=3']
    """
    by_key = {key(c): c for c in changes}
    kept = [by_key.pop(key(o), o) for o in TINY if not key(o).startswith(without) or key(o) in by_key]
    return [*kept, *by_key.values()]
