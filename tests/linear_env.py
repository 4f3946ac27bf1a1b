"""A second, non-flocking TorchRL env for the DAgger tests: x' = A x + B u, expert u = -G x."""

import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

A = torch.tensor([[1.0, 0.1], [0.0, 1.0]])
B = torch.tensor([[0.0], [0.1]])
GAIN = torch.tensor([[3.0, 2.5]])  # a stabilizing linear feedback


class LinearSystemEnv(EnvBase):
    def __init__(self, num_envs=4, episode_length=40, seed=0):
        super().__init__(batch_size=torch.Size([num_envs]))
        self.episode_length = episode_length
        self.rng = torch.Generator().manual_seed(seed)
        n = num_envs
        self.observation_spec = Composite(
            observation=Unbounded((n, 2)), step_count=Unbounded((n, 1), dtype=torch.int64), shape=(n,)
        )
        self.action_spec = Composite(action=Unbounded((n, 1)), shape=(n,))
        self.reward_spec = Composite(reward=Unbounded((n, 1)), shape=(n,))
        done = Categorical(2, (n, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=(n,))

    def _reset(self, td=None, **kw):
        n = self.batch_size[0]
        x = 2 * torch.rand(n, 2, generator=self.rng) - 1
        zeros = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": x,
                "step_count": torch.zeros(n, 1, dtype=torch.int64),
                "done": zeros,
                "terminated": zeros.clone(),
                "truncated": zeros.clone(),
            },
            self.batch_size,
        )

    def _step(self, td):
        x = td["observation"] @ A.T + td["action"] @ B.T
        count = td["step_count"] + 1
        done = count >= self.episode_length
        return TensorDict(
            {
                "observation": x,
                "reward": -(x**2).sum(-1, keepdim=True),
                "step_count": count,
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done,
            },
            self.batch_size,
        )

    def _set_seed(self, seed):
        self.rng.manual_seed(seed)


def expert_module():
    from tensordict.nn import TensorDictModule

    return TensorDictModule(lambda x: -x @ GAIN.T, in_keys=["observation"], out_keys=["action"])
