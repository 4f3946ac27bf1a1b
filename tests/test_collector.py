"""DAggerCollector on FlockingEnv: the fast rollout gives the generic path's batches bit for bit,
and the generic path TorchRL's Collector's; worker backends share the schedule and resume exactly."""

import functools
import warnings

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from flockrl.errors import BadInput
from flockrl.keys import ACTION, BETA, LOCAL_EXPERT_ACTION, TRAJ_IDS, Aggregation
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.learn.mixture import BetaSchedule
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.comms import CommsConfig
from flockrl.sim.env import FlockingEnv
from tests.linear_env import LinearSystemEnv, expert_module

STEPS = 8
# Low betas, so that the learner acts at most steps of most flocks.
SCHEDULE = BetaSchedule(start=0.7, decay=0.8, minimum=0.2)


def assert_identical(a: TensorDictBase, b: TensorDictBase) -> None:
    """The same keys, nested batch sizes, devices, dtypes and values, bit for bit."""
    assert a.batch_size == b.batch_size and a.device == b.device
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True):
        x, y = a.get(key), b.get(key)
        if isinstance(x, TensorDictBase):
            assert x.batch_size == y.batch_size, key
        else:
            assert x.dtype == y.dtype and x.shape == y.shape, key
            assert torch.equal(x, y), f"{key} differs"


def collectors(scenario="random_flock", *, expert=GlobalExpert, comms=None, label_key=None, **params):
    """A generic and a fast DAggerCollector on identical envs and identical GNNs."""
    made = []
    for fast in (False, True):
        torch.manual_seed(0)
        env = FlockingEnv(
            scenario,
            num_envs=3,
            n_agents=12,
            max_steps=STEPS,
            aggregation=Aggregation(K=3),
            comms=comms,
            seed=7,
            **params,
        )
        made.append(
            DAggerCollector(
                env,
                expert(),
                AggregationGNN(K=3),
                episode_length=STEPS,
                schedule=SCHEDULE,
                action_key=ACTION,
                label_key=label_key,
                seed=5,
                fast_path=fast,
            )  # fmt: skip
        )
    generic, fast = made
    assert not generic.fast and fast.fast
    return generic, fast


SCENARIOS = {
    "random_flock": {},
    "leaders": {"scenario": "leaders", "n_leaders": 3},  # extra state, agents that ignore commands
    "quadrotor": {"scenario": "quadrotor_lite"},  # stochastic dt, attitude state, observations a step late
    "faulty_radio": {"comms": CommsConfig(loss=0.3, delay=2, failed_agents=2, failure="crash", fail_step=3)},
    "local_expert": {"expert": LocalExpert, "label_key": LOCAL_EXPERT_ACTION},
}


@pytest.mark.parametrize("case", sorted(SCENARIOS))
def test_the_fast_rollout_gives_the_generic_batches_bit_for_bit(case):
    generic, fast = collectors(**SCENARIOS[case])
    for _ in range(3):  # three rounds: the carrier, trajectory ids and schedule carry over
        assert_identical(next(generic), next(fast))
    a, b = generic.state_dict()["source"], fast.state_dict()["source"]
    assert a["rollout"]["next_trajectory"] == b["rollout"]["next_trajectory"] == 12
    for name, value in a["rollout"]["env_streams"].items():
        assert torch.equal(value, b["rollout"]["env_streams"][name]), name
    for name, value in a["mixture"].items():
        assert torch.equal(value, b["mixture"][name]) if torch.is_tensor(value) else value == b["mixture"][name], name
    assert generic.episodes == fast.episodes == 9


@pytest.mark.fast
def test_the_learner_acted_and_beta_follows_the_schedule():
    _, fast = collectors()
    batch = next(fast)
    assert not batch["expert_acted"].all()  # the learner was in the loop
    assert batch[BETA][:, :, 0].tolist() == [[torch.tensor(SCHEDULE.value(b)).item()] * STEPS for b in range(3)]
    assert batch[TRAJ_IDS].tolist() == [[b] * STEPS for b in range(3)]


def test_fast_and_generic_batches_follow_one_another():
    """A state saved by one path resumes in the other: their carriers and states are the same."""
    generic, fast = collectors()
    next(generic), next(fast)
    fast.load_state_dict(generic.state_dict())
    assert_identical(next(generic), next(fast))


@pytest.mark.slow
def test_the_fast_rollout_matches_bit_for_bit_with_a_compiled_env():
    generic, fast = collectors()
    for c in (generic, fast):
        c.source.env.compile()
    for _ in range(2):
        assert_identical(next(generic), next(fast))


@pytest.mark.fast
def test_the_fast_rollout_applies_to_bare_flocking_envs_only():
    from torchrl.envs import StepCounter, TransformedEnv

    gnn, expert = AggregationGNN(K=3), GlobalExpert()
    env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, seed=0)
    assert DAggerCollector(env, expert, gnn, episode_length=5, action_key=ACTION).fast
    with pytest.raises(BadInput, match="batches of 4 steps do not divide the env's episodes of 5"):
        DAggerCollector(env, expert, gnn, episode_length=4, action_key=ACTION, fast_path=True)
    wrapped = TransformedEnv(FlockingEnv(num_envs=2, n_agents=10, max_steps=5, seed=0), StepCounter())
    with pytest.raises(BadInput, match="not a bare FlockingEnv"):
        DAggerCollector(wrapped, expert, gnn, episode_length=5, action_key=ACTION, fast_path=True)
    assert next(DAggerCollector(wrapped, expert, gnn, episode_length=5, action_key=ACTION)).shape == (2, 5)
    reads_positions = TensorDictModule(nn.Linear(2, 2), in_keys=[("privileged", "position")], out_keys=[ACTION])
    assert DAggerCollector(env, expert, reads_positions, episode_length=5, action_key=ACTION).fast
    reads_state = TensorDictModule(nn.Linear(2, 2), in_keys=[("state", "privileged", "position")], out_keys=[ACTION])
    with pytest.raises(BadInput, match="does not hand it"):
        DAggerCollector(env, expert, reads_state, episode_length=5, action_key=ACTION, fast_path=True)


def test_process_workers_share_the_schedule_without_warnings():
    """Worker w's k-th episode flies with the schedule's (k * workers + w)-th beta, and TorchRL
    warns about nothing (the endless bound is a multiple of the batch)."""
    schedule = BetaSchedule(start=1.0, decay=0.9, minimum=0.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        collector = DAggerCollector(
            functools.partial(_linear_env, 2), expert_module(), expert_module(), episode_length=5,
            schedule=schedule, backend="process", num_workers=2,
        )  # fmt: skip
        batches = [next(collector) for _ in range(2)]
        collector.shutdown()
    assert not [w for w in caught if "divisible" in str(w.message)], [str(w.message) for w in caught]
    assert [b.shape for b in batches] == [torch.Size([4, 5])] * 2
    betas = sorted(round(float(beta), 6) for b in batches for beta in b[BETA][:, 0, 0])
    assert betas == sorted(round(float(torch.tensor(schedule.value(k))), 6) for k in range(8))
    assert collector.episodes == 8


def _linear_env(num_envs: int, worker: int) -> LinearSystemEnv:
    return LinearSystemEnv(num_envs=num_envs, episode_length=5, seed=worker)
