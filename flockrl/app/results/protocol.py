"""What a result is measured on, and how flockrl-eval keeps a checkpoint's.

A cost means something only beside its protocol: the test scenario (every parameter, the
episode length among them), the test flocks (how many, from which seed) and the radio. Every
``results.json`` records the evaluation's protocol (``scenario``, ``eval``, ``comms``) and the
training's (``training``: the scenario the policy was trained on, its radio and its own test).

``flockrl-eval checkpoint=RUN`` starts from the configuration the checkpoint was trained with:
:func:`from_checkpoint` takes from it every protocol option the command line did not ask for,
so that a plain ``flockrl-eval checkpoint=RUN`` repeats the training run's own test and an
override (``scenario.n_agents=1000``, ``scenario=leaders``) changes only what it names. An
option counts as asked when the command line names it, or when a preset it names
(``experiment=...``) gives it another value than the default. A scenario or radio option other
than the checkpoint's (``scenario=leaders``) comes with its own defaults.

Torch-free: the apps read this before anything heavy loads.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict

from flockrl.app.config.comparison import flatten
from flockrl.sim.comms import CommsConfig

#: The groups whose option, when another than the checkpoint's, brings its own defaults.
GROUPS = ("scenario", "comms")
#: The evaluation settings a checkpoint's own test fixes (``eval.*``; the snapshot steps are no
#: part of it: they only pick what a plot shows, and an episode of another length has others).
EVAL_KEYS = (
    "episodes",
    "steps",
    "seed",
    "baselines",
    "plots",
    "scenario",
    "validation_episodes",
    "validation_seed",
)
_MISSING = object()


def asked(composed: dict, defaults: dict, named: Iterable[str]) -> set[str]:
    """The options the command line set: those it ``named`` and those its presets changed
    (``composed`` against the app's ``defaults``, both resolved configs)."""
    now, before = flatten(composed), flatten(defaults)
    return set(named) | {key for key, value in now.items() if before.get(key, _MISSING) != value}


def _is_asked(key: str, asked_keys: set[str]) -> bool:
    """``key`` or a key under it (``eval.scenario`` for ``eval.scenario.v_init``) was asked."""
    return key in asked_keys or any(k.startswith(key + ".") for k in asked_keys)


def from_checkpoint(composed: dict, trained: dict, asked_keys: set[str]) -> dict:
    """The values flockrl-eval takes from the config ``trained`` of the checkpoint it evaluates,
    as a nested dict to merge over ``composed`` (its own resolved config): every protocol option
    (scenario, radio, expert, policy, the test settings) the command line did not ask for."""
    updates: dict[str, dict] = {}
    same = {}
    for group in GROUPS:
        theirs = trained.get(group) or {}
        same[group] = theirs.get("name") == composed[group].get("name")
        if same[group]:
            updates[group] = {
                k: v
                for k, v in theirs.items()
                if k in composed[group] and k != "name" and not _is_asked(f"{group}.{k}", asked_keys)
            }
    expert = (trained.get("expert") or {}).get("name")
    if expert is not None and not _is_asked("expert", asked_keys):  # the labels the policy learned
        updates["expert"] = {"name": expert}
    policy = trained.get("policy") or {}
    if policy.get("name") == composed["policy"].get("name"):  # the architecture the checkpoint holds
        updates["policy"] = {
            k: v
            for k, v in policy.items()
            if k in composed["policy"] and k != "name" and not _is_asked(f"policy.{k}", asked_keys)
        }
    theirs = trained.get("eval") or {}
    test = {k: theirs[k] for k in EVAL_KEYS if k in theirs and not _is_asked(f"eval.{k}", asked_keys)}
    if not same["scenario"]:  # the training's test-only changes belong to its own scenario
        test.pop("steps", None)
        test.pop("scenario", None)
    else:
        if _is_asked("scenario.max_steps", asked_keys):  # the asked episode length is the test's
            test.pop("steps", None)
        if "scenario" in test:  # a test-only change of the checkpoint's, unless the command line set the parameter
            test["scenario"] = {
                k: v for k, v in (test["scenario"] or {}).items() if not _is_asked(f"scenario.{k}", asked_keys)
            }
    updates["eval"] = test
    return {group: values for group, values in updates.items() if values}


def training(config: dict, checkpoint: str | None = None) -> dict:
    """The training protocol of a run's resolved ``config``: what ``results.json`` records under
    ``training`` (the scenario trained on, its radio and expert, how it learned (``algorithm``: dagger, mappo or
    ippo), its episodes and its own test)."""
    e = config.get("eval", {})
    return {
        "checkpoint": checkpoint,
        "scenario": config.get("scenario"),
        "comms": config.get("comms"),
        "expert": (config.get("expert") or {}).get("name"),
        "algorithm": (config.get("algorithm") or {}).get("name", "dagger"),
        "episodes": (config.get("trainer") or {}).get("episodes"),
        "test": {k: e.get(k) for k in ("episodes", "seed", "steps", "scenario")},
    }


def differences(summary: dict) -> list[str]:
    """How the evaluation of ``summary`` (results.json's ``scenario``, ``eval``, ``comms`` and
    ``training``) differs from the protocol its policy was trained under, each as ``what here,
    what there``: ``episodes of 200 steps, trained on 1000``."""
    trained = summary.get("training")
    if not trained or not trained.get("scenario"):
        return []
    scenario, theirs = summary["scenario"], trained["scenario"]
    said = []
    if scenario.get("name") != theirs.get("name"):
        said.append(f"scenario={scenario.get('name')}, trained on {theirs.get('name')}")
    if scenario.get("max_steps") != theirs.get("max_steps"):
        said.append(f"episodes of {scenario.get('max_steps')} steps, trained on {theirs.get('max_steps')}")
    for key, value in scenario.items():  # the parameters both scenarios have
        if key not in ("name", "max_steps") and key in theirs and value != theirs[key]:
            said.append(f"scenario.{key}={value!r}, trained on {theirs[key]!r}")
    comms, their_comms = summary.get("comms") or {}, trained.get("comms") or {}
    if their_comms:
        # An option a run of an older flockrl did not record had its default then.
        their_comms = {**asdict(CommsConfig()), **their_comms}
        if comms.get("name") != their_comms["name"]:
            said.append(f"comms={comms.get('name')}, trained on {their_comms['name']}")
        for key, value in comms.items():
            if key != "name" and key in their_comms and value != their_comms[key]:
                said.append(f"comms.{key}={value!r}, trained on {their_comms[key]!r}")
    e, test = summary["eval"], trained.get("test") or {}
    if test.get("episodes") is not None and (e["episodes"], e["seed"]) != (test["episodes"], test.get("seed")):
        said.append(
            f"{e['episodes']} test flocks of eval.seed={e['seed']}, its own test {test['episodes']} of "
            f"eval.seed={test.get('seed')}"
        )
    return said


def describe(summary: dict) -> str:
    """One line: the evaluation's protocol, and what differs from the training's."""
    e, s = summary["eval"], summary["scenario"]
    what = (
        f"{e['episodes']} test flocks (eval.seed={e['seed']}), episodes of {e['steps']} steps, "
        f"{s['name']} N={s['n_agents']} R={s['radius']:g}"
    )
    if not summary.get("training"):
        return what
    said = differences(summary)
    if not said:
        return f"{what}: the protocol it was trained under"
    return f"{what}; not the protocol it was trained under: " + "; ".join(said)
