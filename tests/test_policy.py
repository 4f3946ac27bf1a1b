"""The GNN's input transforms: what they compute, and that checkpoints rebuild them exactly."""

import pytest
import torch
from tensordict import TensorDict

from flockrl.learn.policy import AggregationGNN, RunningNorm

pytestmark = pytest.mark.fast  # the library layer: make test-fast


def test_running_norm_merges_batches_into_the_exact_statistics():
    x = torch.randn(1000, 4, generator=torch.Generator().manual_seed(0)) * torch.tensor([1.0, 10.0, 100.0, 0.1]) + 3
    norm = RunningNorm(4)
    assert torch.equal(norm(x), x)  # nothing observed yet: the identity
    for part in x.split([1, 299, 700]):
        norm.observe(part)
    torch.testing.assert_close(norm.mean, x.double().mean(0))
    torch.testing.assert_close((norm.m2 / norm.count).sqrt(), x.double().std(0, correction=0))
    z = norm(x)
    torch.testing.assert_close(z.mean(0), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(0, correction=0), torch.ones(4), atol=1e-4, rtol=0)


@pytest.mark.parametrize("input_norm", ["running", "symlog"])
def test_a_rebuilt_policy_acts_the_same(input_norm):
    policy = AggregationGNN(K=2, input_norm=input_norm)
    history = torch.randn(3, 7, 2, 6) * 50
    td = TensorDict({"agents": TensorDict({"history": history}, [3, 7])}, [3])
    policy.observe(td)
    again = AggregationGNN(**policy.config())
    again.load_state_dict(policy.state_dict())
    assert torch.equal(again(td.clone())["agents", "action"], policy(td.clone())["agents", "action"])
    assert policy.config()["input_norm"] == input_norm


def test_unknown_input_norm_is_named():
    with pytest.raises(ValueError, match="input_norm='batch'"):
        AggregationGNN(input_norm="batch")
