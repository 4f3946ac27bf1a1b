"""flockrl's C++ kernels beside the torch code they replace: the fast tanh within its stated bound of torch's over
float32's range (and the fused update with it as autograd's), the nearest-neighbour pass bit for bit the torch
formula, and the torch paths where the kernels cannot be built."""

import copy

import pytest
import torch
from tensordict import TensorDict

from flockrl import BadInput, kernels
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.members import MemberUpdates
from flockrl.learn.policy import AggregationGNN
from flockrl.sim import measures, pair_kernel

built = pytest.mark.skipif(not kernels.load(), reason="the C++ kernels cannot be built here")
#: The fast tanh's largest distance from torch's, over every float32 (kernels.tanh_'s docstring says it).
TANH_BOUND = 1.5e-7


def fast_tanh(x):
    y = x.clone()
    torch.ops.flockrl.tanh_(y)
    return y


def awkward_floats():
    """A dense sweep of [-10, 10], the tiny, the huge, the signed zeros, the infinities and NaN."""
    dense = torch.linspace(-10.0, 10.0, 2_000_003)
    magnitudes = torch.logspace(-45, 38, 50_000, dtype=torch.float64).float()
    special = torch.tensor([0.0, -0.0, float("inf"), -float("inf"), float("nan"), 1e-45, 0.5, 9.0, 9.02, 3e38])
    return torch.cat([dense, magnitudes, -magnitudes, special])


@built
@pytest.mark.fast
@pytest.mark.parametrize("length", [1, 7, 8, 9, 100_003])  # the vector code's tails, and threads' chunks
def test_fast_tanh_stays_within_its_bound_of_torchs(length):
    x = awkward_floats()
    x = x[torch.randperm(x.numel(), generator=torch.Generator().manual_seed(length))][:length] if length < 100 else x
    y, expected = fast_tanh(x), torch.tanh(x)
    assert torch.equal(y.isnan(), x.isnan())
    finite = ~x.isnan()
    assert float((y - expected)[finite].abs().max()) <= TANH_BOUND
    assert float(y.abs().max().nan_to_num(0)) <= 1.0


@built
@pytest.mark.fast
def test_fast_tanh_at_its_edges():
    x = torch.tensor([0.0, -0.0, float("inf"), -float("inf"), float("nan"), 1e-30, -1e-30, 10.0, -100.0])
    y = fast_tanh(x)
    assert y[:4].tolist() == [0.0, 0.0, 1.0, -1.0] and torch.signbit(y[:2]).tolist() == [False, True]
    assert y[4].isnan() and y[5:7].tolist() == x[5:7].tolist() and y[7:].tolist() == [1.0, -1.0]
    # The same numbers at any thread count, the tail included: every element takes the same arithmetic.
    x = torch.randn(70_001, generator=torch.Generator().manual_seed(0)) * 3
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        alone = fast_tanh(x)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(alone, fast_tanh(x))
    assert torch.equal(fast_tanh(x[-5:]), alone[-5:])


@pytest.mark.fast
def test_tanh_takes_the_torch_path_where_the_kernel_does_not_apply(monkeypatch):
    x = torch.randn(3, 5, dtype=torch.float64)
    torch.testing.assert_close(kernels.tanh_(x.clone()), torch.tanh(x), rtol=0, atol=0)
    strided = torch.randn(6, 4)[:, ::2]
    expected = torch.tanh(strided)
    assert torch.equal(kernels.tanh_(strided), expected)
    monkeypatch.setattr(kernels, "_loaded", False)  # as where no compiler builds them
    x = torch.randn(100)
    assert torch.equal(kernels.tanh_(x.clone()), torch.tanh(x))


def learner(fused, seed=0):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(1)
    steps = TensorDict(
        {HISTORY: torch.randn(64, 20, 3, 6, generator=g), EXPERT_ACTION: torch.randn(64, 20, 2, generator=g)}, [64]
    )
    made = ImitationLearner(
        AggregationGNN(K=3), label_key=EXPERT_ACTION, action_key=ACTION, capacity=64, fused=fused, lr=1e-3,
        batch_size=8, seed=seed,
    )  # fmt: skip
    made.add(steps)
    return made


@pytest.mark.fast
@pytest.mark.parametrize("kernel", [pytest.param(True, marks=built), False])
def test_the_fused_update_with_either_tanh_gives_autogradss_weights(kernel, monkeypatch):
    if not kernel:
        monkeypatch.setattr(kernels, "_loaded", False)
    trained = {}
    for fused in (True, False):
        made = learner(fused)
        losses = torch.tensor([made.update(10) for _ in range(4)])
        assert made.fused == fused
        trained[fused] = (losses, copy.deepcopy(made.policy.state_dict()))
    torch.testing.assert_close(trained[True][0], trained[False][0], rtol=1e-5, atol=1e-7)
    for name, weight in trained[False][1].items():
        torch.testing.assert_close(trained[True][1][name], weight, rtol=1e-5, atol=1e-6)


@built
@pytest.mark.fast
def test_members_together_take_the_fast_tanh_as_each_alone():
    together = [learner(True, seed) for seed in range(3)]
    MemberUpdates(together).update(12)
    for seed, member in enumerate(together):
        alone = learner(True, seed)
        alone.update(12)
        for name, weight in alone.policy.state_dict().items():
            torch.testing.assert_close(member.policy.state_dict()[name], weight, rtol=1e-5, atol=1e-6)


def torch_squared(position):
    """The torch formula of measures' dense path before its square root: the kernel's reference."""
    flat = position.reshape(-1, *position.shape[-2:])
    return (
        measures._squared(flat.unsqueeze(-2), flat.unsqueeze(-3))
        .masked_fill_(torch.eye(flat.shape[1], dtype=torch.bool), float("inf"))
        .amin(-1)
    )


@built
@pytest.mark.fast
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(5, 100), (1, 1), (2, 2), (3, 9), (1, 257), (40, 37)])
def test_nearest_kernel_is_the_torch_formula_bit_for_bit(shape, dtype):
    g = torch.Generator().manual_seed(sum(shape))
    position = (torch.rand(*shape, 2, generator=g, dtype=dtype) - 0.5) * shape[1] ** 0.5 * 3
    got = torch.ops.flockrl.nearest_squared(position)
    assert got.dtype == dtype and torch.equal(got, torch_squared(position))


@built
@pytest.mark.fast
def test_nearest_kernel_at_one_place_on_a_line_and_with_nan():
    position = torch.tensor(
        [[[0.0, 0.0], [0.0, 0.0], [0.1, 0.3], [1e30, 0.0]], [[1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]]
    )
    assert torch.equal(torch.ops.flockrl.nearest_squared(position), torch_squared(position))
    line = torch.stack([torch.linspace(-1, 1, 50), torch.zeros(50)], -1)[None]
    assert torch.equal(torch.ops.flockrl.nearest_squared(line), torch_squared(line))
    position[0, 2, 1] = float("nan")  # NaN anywhere in a flock: every row of it NaN, as amin gives
    got = torch.ops.flockrl.nearest_squared(position)
    assert got[0].isnan().all() and torch.equal(got[1], torch_squared(position)[1])


@pytest.mark.fast
@pytest.mark.parametrize("kernel", [pytest.param(True, marks=built), False])
def test_dense_and_sparse_nearest_agree_bit_for_bit_either_way(kernel, monkeypatch):
    if not kernel:
        monkeypatch.setattr(kernels, "_loaded", False)
    position = torch.rand(6, 80, 2, generator=torch.Generator().manual_seed(2)) * 9
    dense = measures.nearest_neighbour_distance(position, dense=True)
    assert torch.equal(dense, measures.nearest_neighbour_distance(position, dense=False))
    assert torch.equal(dense, measures._torch_dense_nearest(position))


@pytest.mark.fast
def test_flockrl_kernels_off_gives_the_torch_paths(monkeypatch):
    monkeypatch.setenv("FLOCKRL_KERNELS", "off")
    assert not kernels.load() and kernels.failure() == "FLOCKRL_KERNELS=off"
    x = torch.randn(100)
    assert torch.equal(kernels.tanh_(x.clone()), torch.tanh(x))
    with pytest.raises(BadInput, match=r"pair_kernel='on' is not allowed here: .*\(FLOCKRL_KERNELS=off\)"):
        pair_kernel.load(required=True)
    monkeypatch.setenv("FLOCKRL_KERNELS", "no")
    with pytest.raises(BadInput, match=r"FLOCKRL_KERNELS='no' is not allowed: expected one of \('on', 'off'\)"):
        kernels.load()
