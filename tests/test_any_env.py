"""DAggerCollector on any env TorchRL's collectors take (issue 24's friction points 5 and 6): any
batch shape (SerialEnv and ParallelEnv of batched envs), and an exact resume whatever holds the
random streams (transformed, serial and parallel workers, torch's global stream)."""

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import ParallelEnv, PendulumEnv, SerialEnv, StepCounter, TransformedEnv

from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.experts import GlobalExpert
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.mixture import BetaSchedule
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from tests.linear_env import LinearSystemEnv, expert_module
from tests.pendulum_example import AngleFeatures, swing_up


def flocks(num_envs: int = 3, seed: int = 0) -> FlockingEnv:
    return FlockingEnv(num_envs=num_envs, n_agents=6, max_steps=8, seed=seed)


@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_dagger_collects_batched_flocking_envs_of_any_batch_shape(batched):
    kwargs = {"mp_start_method": "spawn"} if batched is ParallelEnv else {}
    env = batched(2, functools.partial(flocks, 3), **kwargs)
    torch.manual_seed(0)
    gnn = AggregationGNN(K=3)
    collector = DAggerCollector(
        env, GlobalExpert(), gnn, episode_length=8, label_key=EXPERT_ACTION, action_key=ACTION,
        schedule=BetaSchedule(1.0, 0.9, 0.1), total_episodes=12, seed=1,
    )  # fmt: skip
    fit = ImitationLearner(gnn, obs_key=HISTORY, label_key=EXPERT_ACTION, action_key=ACTION, batch_size=4)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and collector.episodes == 12
    batch = batches[1]
    assert batch.batch_size == (2, 3, 8) and batch["agents", "action"].shape == (2, 3, 8, 6, 2)
    betas = batch["beta"][..., 0, 0].reshape(-1)  # each of the 6 episodes of the round, in env order
    torch.testing.assert_close(betas, torch.tensor([0.9 ** (k + 1) for k in range(6, 12)]))
    assert batch["collector", "traj_ids"][..., 0].reshape(-1).tolist() == list(range(6, 12))
    fit.add(batch)
    assert len(fit.buffer) == 48 and fit.update(3) > 0


def pendulums(batched, num_envs: int = 2) -> TransformedEnv:
    """TransformedEnv(Serial/ParallelEnv(TransformedEnv(PendulumEnv))): every worker holds its own rng."""
    kwargs = {"mp_start_method": "spawn"} if batched is ParallelEnv else {}
    workers = batched(num_envs, _pendulum, **kwargs)
    env = TransformedEnv(workers, StepCounter(max_steps=20))  # episodes end mid-batch: the carrier carries on
    env.set_seed(0)
    return env


def _pendulum():
    return TransformedEnv(PendulumEnv(), AngleFeatures())


class GlobalStreamEnv(LinearSystemEnv):
    """Draws from torch's global stream, as VMAS does."""

    def _reset(self, td=None, **kw):
        out = super()._reset(td, **kw)
        out["observation"] = 2 * torch.rand(self.batch_size[0], 2) - 1
        return out


def expert():
    return TensorDictModule(swing_up, in_keys=["observation"], out_keys=["action"])


def learner():
    return TensorDictModule(lambda x: 0.5 * x[..., :1], in_keys=["observation"], out_keys=["action"])


@pytest.mark.fast
@pytest.mark.parametrize(
    "make_env, make_expert, make_learner",
    [
        (functools.partial(pendulums, SerialEnv), expert, learner),
        pytest.param(functools.partial(pendulums, ParallelEnv), expert, learner, marks=pytest.mark.slow),  # 25 s
        (functools.partial(GlobalStreamEnv, 3, 11, 5), expert_module, lambda: expert_module()),
    ],
    ids=["transformed-serial-pendulums", "transformed-parallel-pendulums", "torch-global-stream"],
)
def test_a_resume_of_any_env_continues_exactly(make_env, make_expert, make_learner):
    def collector():
        return DAggerCollector(
            make_env(), make_expert(), make_learner(), episode_length=30, label_key="expert_action",
            schedule=BetaSchedule(1.0, 0.8, 0.2), seed=2,
        )  # fmt: skip

    torch.manual_seed(0)
    first = collector()
    next(first)
    state = first.state_dict()
    expected = [next(first) for _ in range(2)]
    first.shutdown()
    torch.rand(100)  # the process goes on drawing before the run is resumed
    resumed = collector()
    resumed.load_state_dict(state)
    for want, got in zip(expected, (next(resumed) for _ in range(2))):
        assert (want == got).all()
    resumed.shutdown()


@pytest.mark.fast
def test_a_rollout_state_of_another_env_is_refused():
    from flockrl.learn.env_rollout import EnvRollout

    rollout = EnvRollout(pendulums(SerialEnv), learner())
    state = rollout.state_dict()
    state["env_streams"] = {}
    with pytest.raises(ValueError, match="no state of the env's random streams"):
        rollout.load_state_dict(state)
    assert isinstance(state["carrier"], dict) and isinstance(TensorDict.from_dict(state["carrier"]), TensorDict)
