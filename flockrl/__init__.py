"""flockrl: decentralized flocking controllers learned by imitation, on TorchRL.

The public names, importable from here (loaded on first use, so that ``import flockrl`` costs
nothing and the torch-free config path stays torch-free); each documents its arguments and
runs its example (tests/test_docs.py):

* the simulator: :class:`FlockingEnv`, :class:`Scenario`, :class:`ScenarioConfig`,
  :func:`make_scenario`, :class:`CommsConfig`, :class:`Aggregation`;
* learning: :class:`AggregationGNN`, :class:`GlobalExpert`, :class:`LocalExpert`,
  :class:`MixturePolicy`, :class:`BetaSchedule`, :class:`DAggerCollector`,
  :class:`ImitationLearner`, :class:`MemberUpdates`, :class:`OfflineCollector`, :func:`evaluate`,
  :func:`measure`;
* reinforcement learning: :class:`PPOLearner`, :class:`PPOMemberUpdates`, :func:`make_critic`,
  :class:`PolicyCollector`;
* the round loop's algorithms: :class:`Algorithm`, :class:`DAgger`, :class:`PPO`;
* flight: :func:`export` (a robot's step as ONNX or C), :class:`Flight` (one process per robot);
* :class:`BadInput`, the error bad input gets.

The layout: ``flockrl.sim`` (the env and its math), ``flockrl.learn`` (policies, DAgger, PPO, the
learners, evaluation), ``flockrl.archive`` (MCAP), ``flockrl.flight`` (export and flight),
``flockrl.app`` (the Hydra apps).
"""

import importlib

_PUBLIC = {
    "FlockingEnv": "flockrl.sim.env",
    "Scenario": "flockrl.sim.scenario",
    "ScenarioConfig": "flockrl.sim.scenario",
    "make_scenario": "flockrl.sim.scenario",
    "CommsConfig": "flockrl.sim.comms",
    "Aggregation": "flockrl.keys",
    "AggregationGNN": "flockrl.learn.policy",
    "GlobalExpert": "flockrl.learn.experts",
    "LocalExpert": "flockrl.learn.experts",
    "MixturePolicy": "flockrl.learn.mixture",
    "BetaSchedule": "flockrl.learn.mixture",
    "DAggerCollector": "flockrl.learn.collector",
    "ImitationLearner": "flockrl.learn.imitation",
    "MemberUpdates": "flockrl.learn.members",
    "evaluate": "flockrl.learn.evaluate",
    "measure": "flockrl.learn.evaluate",
    "OfflineCollector": "flockrl.learn.offline",
    "PolicyCollector": "flockrl.learn.onpolicy",
    "PPOLearner": "flockrl.learn.ppo",
    "PPOMemberUpdates": "flockrl.learn.ppo_members",
    "make_critic": "flockrl.learn.ppo",
    "Algorithm": "flockrl.learn.algorithm",
    "DAgger": "flockrl.learn.dagger",
    "PPO": "flockrl.learn.ppo_algorithm",
    "export": "flockrl.flight.export",
    "Flight": "flockrl.flight.world",
    "BadInput": "flockrl.errors",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'flockrl' has no attribute {name!r}")


def __dir__():
    return __all__
