"""FlockingEnv as an RL user takes it (issue 24's friction points 1-4 and 7): observations of
their own, what an agent may observe apart from privileged data, RL-ready bounds as an option, a
step that is a pure function of (state, action), and frames for TorchRL's VideoRecorder."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs import Transform, TransformedEnv
from torchrl.envs.utils import check_env_specs

from flockrl.keys import EXPERT_ACTION, HISTORY, Aggregation
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.evaluate import measure
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.learn.mixture import BetaSchedule
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv

pytestmark = pytest.mark.fast  # the library layer: make test-fast


def _position_key(td):
    """Where this flockrl puts the positions the agents' observations were made of."""
    return ("privileged", "position") if ("privileged", "position") in td.keys(True) else ("agents", "position")


class InPlace(Transform):
    """What a user's normalisation does to the observations: in place (the README once invited it)."""

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])

    def _call(self, td):
        td.get(HISTORY).div_(10)  # normalise the history in place
        position = td.get(_position_key(td))
        position.sub_(position.mean(-2, keepdim=True))  # centre the flock in place
        return td

    def _reset(self, td, td_reset):
        return self._call(td_reset)


def flight(env, steps=25):
    td = env.rollout(steps, GlobalExpert(), break_when_any_done=False)
    return td["next", "state", "agents", "position"], td["next", "state", "agents", "velocity"]


@pytest.mark.parametrize("scenario", ["random_flock", "quadrotor_lite"])
def test_in_place_transforms_of_the_observations_leave_the_dynamics_bit_for_bit(scenario):
    def base():
        return FlockingEnv(scenario, num_envs=2, n_agents=16, max_steps=25, seed=7)

    want = flight(base())
    transformed = TransformedEnv(base(), InPlace())
    got = flight(transformed)
    assert all(torch.equal(g, w) for g, w in zip(got, want))


def test_a_policy_that_writes_into_its_input_changes_no_flock_of_the_fast_rollout():
    """The fast rollout hands a policy copies of what the env carries; what is done to a batch
    afterwards (a postproc normalising it in place) reaches no later batch either."""

    class Rude(AggregationGNN):
        def forward(self, td):
            out = super().forward(td)
            td.get(HISTORY).mul_(0.5)  # an in-place edit of its input, after acting on it
            return out

    def collector(learner, postproc=None):
        env = FlockingEnv(num_envs=2, n_agents=10, max_steps=12, seed=3)
        torch.manual_seed(0)
        return DAggerCollector(
            env, GlobalExpert(), learner, episode_length=6, schedule=BetaSchedule(0.5, 1.0, 0.5), seed=1,
            postproc=postproc,
        )  # fmt: skip

    seen = []

    def scrub(batch):  # a postproc that edits every batch in place, once it has seen it
        seen.append(batch.clone())
        batch.get(HISTORY).zero_()
        batch.get(_position_key(batch)).zero_()
        return batch

    torch.manual_seed(0)
    polite = AggregationGNN(K=3)
    rude = Rude(K=3)
    rude.load_state_dict(polite.state_dict())
    plain, other = collector(polite), collector(rude, postproc=scrub)
    assert other.fast
    for _ in range(3):
        a, _ = next(plain), next(other)
        assert (a == seen[-1]).all()


def test_what_an_agent_may_observe_is_apart_from_the_privileged_data():
    env = FlockingEnv("leaders", num_envs=2, n_agents=10, max_steps=5, seed=0)
    spec = env.observation_spec
    assert set(spec["agents"].keys()) == {"observation", "history"}  # what the GNN reads, nothing else
    assert {"position", "velocity", "expert_action", "local_expert_action", "leader"} <= set(spec["privileged"].keys())
    assert env.agent_observation_keys == [("agents", "observation"), ("agents", "history")]
    assert ("privileged", "expert_action") in env.privileged_keys
    assert set(AggregationGNN(K=3).in_keys) <= set(env.agent_observation_keys)
    assert GlobalExpert.label_key == EXPERT_ACTION == ("privileged", "expert_action")
    assert LocalExpert.label_key[0] == "privileged"
    td = env.rollout(3, GlobalExpert())
    assert set(td["agents"].keys()) == {"observation", "history", "action"}


def test_rl_ready_bounds_and_scaling_are_an_option_and_the_paper_the_default():
    paper = FlockingEnv(num_envs=2, n_agents=12, max_steps=20, seed=5)
    assert paper.action_spec["agents", "action"].space.high.max() == 100.0  # u_max, the paper's
    assert not isinstance(paper.observation_spec["agents", "history"], Bounded)

    def rl_ready():
        return FlockingEnv(num_envs=2, n_agents=12, max_steps=20, seed=5, action_scale=4.0, observation_norm="symlog")

    check_env_specs(rl_ready())
    scaled = rl_ready()
    action = scaled.action_spec["agents", "action"]
    assert isinstance(action, Bounded) and action.space.low.min() == -1.0 and action.space.high.max() == 1.0
    history = scaled.observation_spec["agents", "history"]
    assert isinstance(history, Bounded)
    a, b = paper.reset(), scaled.reset()
    for _ in range(15):
        u = torch.rand(2, 12, 2, generator=torch.Generator().manual_seed(int(a["step_count"][0]))) * 2 - 1
        a["agents", "action"], b["agents", "action"] = 4.0 * u, u  # action 1 asks for the command 4
        a, b = paper.step(a)["next"], scaled.step(b)["next"]
        assert torch.equal(a["state", "agents", "position"], b["state", "agents", "position"])
        raw = a["agents", "history"]
        assert torch.equal(b["agents", "history"], torch.sign(raw) * torch.log1p(raw.abs()))
        assert history.is_in(b["agents", "history"])
        torch.testing.assert_close(b["privileged", "expert_action"], a["privileged", "expert_action"] / 4.0)
    with pytest.raises(ValueError, match="action_scale=0"):
        FlockingEnv(action_scale=0)
    with pytest.raises(ValueError, match="observation_norm='tanh'"):
        FlockingEnv(observation_norm="tanh")


def test_the_reward_is_per_agent_the_flocks_and_sums_to_minus_the_cost():
    env = FlockingEnv(num_envs=3, n_agents=10, max_steps=8, seed=1)
    td = env.rollout(8, LocalExpert())
    reward = td["next", "agents", "reward"]  # [B, T, N, 1]
    assert torch.equal(reward, reward[..., :1, :].expand_as(reward))  # every agent of a flock gets the flock's
    v = td["next", "privileged", "velocity"]
    variance = ((v - v.mean(-2, keepdim=True)) ** 2).sum(-1).mean(-1)
    torch.testing.assert_close(-reward[..., 0, 0], variance)
    shares = FlockingEnv(num_envs=3, n_agents=10, max_steps=8, seed=1, reward="agent").rollout(8, LocalExpert())
    assert torch.equal(shares["next", "privileged", "velocity"], v)  # the same flight, other rewards
    own = -((v - v.mean(-2, keepdim=True)) ** 2).sum(-1, keepdim=True)
    torch.testing.assert_close(shares["next", "agents", "reward"], own)  # each agent its own share ...
    torch.testing.assert_close(shares["next", "agents", "reward"].mean(-2), reward[..., 0, :])  # ... the flock's mean
    with pytest.raises(ValueError, match="reward='flock'"):
        measure(FlockingEnv(num_envs=1, n_agents=5, max_steps=2, reward="agent"), LocalExpert(), 2, 0, ())


@pytest.mark.parametrize("vehicle", ["quadrotor", "point_mass"])
def test_quadrotor_lite_steps_are_a_pure_function_of_the_state(vehicle):
    env = FlockingEnv("quadrotor_lite", vehicle=vehicle, num_envs=3, n_agents=9, max_steps=10, seed=2)
    td = env.reset()
    td["agents", "action"] = torch.full((3, 9, 2), 0.1)
    once, twice = env.step(td.clone())["next"], env.step(td.clone())["next"]
    assert (once == twice).all()  # the same state and action: the same step, dt included
    dts = env.rollout(10, GlobalExpert())["next", "dt"]
    assert dts.std() > 0  # still random: over steps and flocks
    assert not torch.equal(dts[0], dts[1])


def test_render_gives_frames_for_torchrls_video_recorder():
    from torchrl.record import PixelRenderTransform, VideoRecorder
    from torchrl.record.loggers import CSVLogger

    env = FlockingEnv(num_envs=2, n_agents=20, max_steps=6, seed=0)
    td = env.reset()
    frame = env.render(mode="rgb_array", size=2, dpi=40)
    assert frame.dtype == np.uint8 and frame.shape == (80, 80, 3)
    td["agents", "action"] = torch.full((2, 20, 2), 30.0)
    later = env.step(td)["next"]
    assert not np.array_equal(env.render(), frame)  # the last step's state
    assert np.array_equal(env.render(later, flock=1), env.render(later.clone(), flock=1))

    logger = CSVLogger("flock", log_dir="/tmp/flockrl-test-video", video_format="mp4")
    recorder = VideoRecorder(logger, tag="flock", in_keys=["pixels"])
    video = TransformedEnv(
        FlockingEnv(num_envs=1, n_agents=20, max_steps=6, seed=0),
        PixelRenderTransform(pass_tensordict=True, size=2, dpi=40),
    )
    video.append_transform(recorder)
    video.rollout(4, LocalExpert())
    assert len(recorder.obs) == 5 and tuple(recorder.obs[0].shape[-3:]) in {(80, 80, 3), (3, 80, 80)}


def test_the_env_takes_any_aggregation_and_the_spec_says_what_is_bounded():
    env = FlockingEnv(num_envs=1, n_agents=6, aggregation=Aggregation(K=2), max_steps=3, seed=0)
    fake = env.fake_tensordict()
    assert fake["agents", "history"].shape == (1, 6, 2, 6)
    assert isinstance(env.full_observation_spec["privileged"], type(env.full_observation_spec["agents"]))
    assert isinstance(fake, TensorDict)
