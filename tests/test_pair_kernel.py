"""The pair kernel against the torch path it replaces (flock_terms of DensePairs, the ideal channel):
the same terms to float rounding on random and awkward flocks, the same env rollouts, and the torch
path, with one warning, where the kernel cannot be built."""

import os
import subprocess
import sys
import warnings

import pytest
import torch

from flockrl import BadInput, CommsConfig, FlockingEnv, GlobalExpert, kernels
from flockrl.sim import pair_kernel
from flockrl.sim.flocking import flock_terms
from flockrl.sim.neighbours import DensePairs

pytestmark = pytest.mark.skipif(not pair_kernel.load(), reason="the pair kernel cannot be built here")


def both(position, velocity, radius, rho, u_max=5.0, messages=None):
    fused = pair_kernel.flock_terms(position, velocity, radius, rho, u_max, messages)
    reference = flock_terms(DensePairs(position, max(radius, rho)), velocity, radius, rho, u_max, messages)
    return fused, reference


def assert_agree(fused, reference):
    """Each term to float rounding of its own scale (the sums of d / s^2 reach 1e4 and more)."""
    for name, a, b in zip(reference._fields, fused, reference):
        if b is None:
            assert a is None, name
            continue
        assert a.shape == b.shape and a.dtype == b.dtype, name
        rtol = 1e-5 if b.dtype == torch.float32 else 1e-12
        scale = float(b[b.isfinite()].abs().max()) if b.isfinite().any() else 1.0
        torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * scale, equal_nan=True, msg=name)


@pytest.mark.fast
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("rho", [1.0, 0.7, 1.5])
@pytest.mark.parametrize("messages", [None, 12])
@pytest.mark.parametrize("shape", [(4, 60), (1, 2), (3, 37), (2, 3, 20)])
def test_random_flocks_agree(shape, messages, rho, dtype):
    g = torch.Generator().manual_seed(sum(shape) + (messages or 0))
    *lead, n = shape
    position = torch.rand(*lead, n, 2, generator=g, dtype=dtype) * max(1.0, n**0.5)
    velocity = torch.randn(*lead, n, 2, generator=g, dtype=dtype)
    sent = None if messages is None else torch.randn(*lead, n, messages, generator=g, dtype=dtype)
    assert_agree(*both(position, velocity, 1.0, rho, messages=sent))


@pytest.mark.fast
def test_isolated_agents_and_saturation():
    # Agent 2 has no neighbour: zero features, degree and received messages; u_max = 0.5 clamps both experts.
    position = torch.tensor([[[0.0, 0.0], [0.3, 0.1], [9.0, 9.0]]])
    velocity = torch.tensor([[[1.0, 0.0], [0.0, -2.0], [3.0, 1.0]]])
    sent = torch.arange(9.0).reshape(1, 3, 3)
    fused, reference = both(position, velocity, 1.0, 1.0, u_max=0.5, messages=sent)
    assert_agree(fused, reference)
    assert fused.degree.tolist() == [[1.0, 1.0, 0.0]]
    assert fused.features[0, 2].abs().sum() == 0 and fused.received[0, 2].abs().sum() == 0
    assert fused.global_action.abs().max() == 0.5


@pytest.mark.fast
def test_agents_at_one_place_give_what_the_torch_path_gives():
    # s_ij = 0: d / s is 0 / 0 for both agents of the pair (NaN), their neighbours' terms stay finite.
    position = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [0.5, 0.0], [5.0, 5.0]]])
    velocity = torch.randn(1, 4, 2, generator=torch.Generator().manual_seed(0))
    fused, reference = both(position, velocity, 1.0, 1.0, messages=torch.ones(1, 4, 6))
    assert_agree(fused, reference)
    assert fused.features[0, :2, 2:].isnan().all() and fused.features[0, 3].isfinite().all()


@pytest.mark.fast
def test_inputs_it_does_not_take():
    position = torch.zeros(1, 3, 2)
    assert pair_kernel.takes(position, position, None)
    assert not pair_kernel.takes(position.half(), position.half(), None)
    assert not pair_kernel.takes(position.requires_grad_(), position, None)


@pytest.mark.parametrize("compile", [pytest.param(False, marks=pytest.mark.fast), True])  # compiled: the op in a graph
def test_rollouts_with_and_without_the_kernel_stay_close(compile):
    rollouts = {}
    for mode in ("on", "off"):
        env = FlockingEnv(num_envs=2, n_agents=20, max_steps=30, pair_kernel=mode, compile=compile, seed=3)
        assert env.dynamics.fused_pairs == (mode == "on")
        rollouts[mode] = env.rollout(30, GlobalExpert())
    for key in (("privileged", "position"), ("agents", "history"), ("privileged", "expert_action")):
        torch.testing.assert_close(rollouts["on"][key], rollouts["off"][key], rtol=1e-4, atol=1e-4)


@pytest.mark.fast
def test_no_kernel_where_it_does_not_apply():
    assert not FlockingEnv(n_agents=10, neighbours="cell_list").dynamics.fused_pairs
    assert not FlockingEnv(n_agents=10, comms=CommsConfig(loss=0.1)).dynamics.fused_pairs


@pytest.mark.fast
def test_a_failed_build_warns_once_and_the_torch_path_steps(monkeypatch):
    def no_compiler():
        raise FileNotFoundError("no C++ compiler 'c++' on PATH")

    monkeypatch.setattr(kernels, "_build", no_compiler)
    monkeypatch.setattr(kernels, "_loaded", None)
    with pytest.warns(UserWarning, match="C\\+\\+ kernels could not be built .*no C\\+\\+ compiler"):
        env = FlockingEnv(n_agents=10, seed=0)
    assert not env.dynamics.fused_pairs
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process
        env.rollout(3, GlobalExpert())
        FlockingEnv(n_agents=10, seed=0)
    with pytest.raises(BadInput, match="pair_kernel='on' is not allowed here: the pair kernel could not be built"):
        FlockingEnv(n_agents=10, pair_kernel="on")


@pytest.mark.fast
def test_bad_mode():
    with pytest.raises(BadInput, match=r"pair_kernel='yes' is not allowed: expected one of \('auto', 'on', 'off'\)"):
        FlockingEnv(n_agents=10, pair_kernel="yes")


def test_no_compiler_in_a_fresh_process(tmp_path):
    # Nothing built yet (an empty extension directory) and no compiler: one warning line, then the torch path.
    code = "from flockrl import FlockingEnv, GlobalExpert; FlockingEnv(n_agents=10).rollout(2, GlobalExpert())"
    env = {**os.environ, "CXX": str(tmp_path / "no-such-c++"), "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext")}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if "kernels could not be built" in line]
    assert len(lines) == 1 and "no C++ compiler" in lines[0], done.stderr
