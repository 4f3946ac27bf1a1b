"""The exported per-agent step (ONNX and C) against the batched env, its manifest and its errors."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from flockrl.errors import BadInput
from flockrl.flight import csource, wire
from flockrl.flight.controller import Inputs, OnnxController
from flockrl.flight.export import export
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from tests.flight_support import TOLERANCE, TRAINED, flown, mixed_error, replay, rollout, write_checkpoint


def _onnx_step(folder):
    controller = OnnxController(folder)

    def step(*arrays):
        action, message = controller.step(*arrays)
        return action[0], (message[0] if message is not None else None)

    return controller, step


def _c_step(folder, K, M):
    library = csource.compile_shared(folder / "controller.c")
    c = csource.CController(library, K, M)
    return lambda *arrays: c.step(*[a[0] for a in arrays])


def test_onnx_and_c_equal_the_batched_env_over_a_200_step_episode(tmp_path):
    data = torch.load(TRAINED, weights_only=True)
    policy = AggregationGNN(**data["policy"]["arch"])
    policy.load_state_dict(data["policy"]["state_dict"])
    positions, velocities, expected = rollout(policy, "random_flock", 200, seed=3, n_agents=12, max_steps=200)
    assert np.abs(expected).max() > 5.0  # the flock is steered, not idle
    export(*flown(), tmp_path / "onnx")
    export(*flown(), tmp_path / "c", format="c")
    controller, onnx_step = _onnx_step(tmp_path / "onnx")
    K, M = controller.K, controller.M
    assert mixed_error(replay(onnx_step, positions, velocities, K, M, 1.0), expected) <= TOLERANCE
    c_step = _c_step(tmp_path / "c", K, M)
    assert mixed_error(replay(c_step, positions, velocities, K, M, 1.0), expected) <= TOLERANCE
    # The control: without the neighbours' messages the actions are far off, so the messages are tested too.
    control = replay(onnx_step, positions[:50], velocities[:50], K, M, 1.0, messages=False)
    assert mixed_error(control, expected[:50]) > 1e-2


# Untrained policies let agents pass close: within 0.1 m the features reach 1/r^3 ~ 1e3, whose float32
# rounding alone (6e-5) parts any two summation orders by more than 1e-5. These flocks start 0.3 m apart;
# the trained policy (above) keeps its distance at the training's 0.1 m.
APART = {"min_distance": 0.3}
ARCHITECTURES = [
    ({"K": 2, "shift": "sum", "activation": "relu", "input_norm": "symlog"}, "random_flock", APART),
    (
        {"K": 4, "shift": "mean", "activation": "gelu", "input_norm": "running", "hidden": [16, 24, 8]},
        "random_flock",
        APART,
    ),
    ({"K": 1, "activation": "elu"}, "leaders", APART),
    ({"K": 3, "activation": "silu"}, "quadrotor_lite", {"vehicle": "point_mass"}),  # l = 6, u_max = 3
]


@pytest.mark.parametrize(
    "arch,scenario,params", ARCHITECTURES, ids=["K2-sum-symlog", "K4-gelu-running", "K1-leaders", "K3-quadrotor-l6"]
)
def test_every_architecture_and_scale_equals_the_batched_env(tmp_path, arch, scenario, params):
    torch.manual_seed(7)
    policy = AggregationGNN(**arch)
    params = {"n_agents": 12, "max_steps": 60, **params}
    if arch.get("input_norm") == "running":  # statistics of real histories, as training gathers them
        env = FlockingEnv(scenario, aggregation=policy.aggregation, seed=1, **params)
        with torch.no_grad():
            policy.observe(env.rollout(60, policy)[0])
    checkpoint = write_checkpoint(tmp_path / "checkpoint.pt", policy, {"name": scenario, **params})
    positions, velocities, expected = rollout(policy, scenario, 60, **params)
    assert np.abs(expected).max() > 0.05
    export(*flown(checkpoint=checkpoint), tmp_path / "onnx")
    export(*flown(checkpoint=checkpoint), tmp_path / "c", format="c")
    controller, onnx_step = _onnx_step(tmp_path / "onnx")
    m = controller.manifest
    args = (positions, velocities, m["K"], m["max_neighbours"], m["radius"])
    assert mixed_error(replay(onnx_step, *args), expected) <= TOLERANCE
    assert mixed_error(replay(_c_step(tmp_path / "c", m["K"], m["max_neighbours"]), *args), expected) <= TOLERANCE


@pytest.mark.fast
def test_manifest_states_the_layouts_and_matches_the_graph(tmp_path):
    path = export(*flown(), tmp_path / "f32")
    m = json.loads(path.read_text())
    assert (m["K"], m["shift"], m["radius"], m["command_scale"], m["u_max"]) == (3, "mean", 1.0, 1.0, 100.0)
    assert m["message"] == {
        "slots": 2,
        "floats_per_slot": 6,
        "dtype": "float32",
        "bytes": 48,
        "order": "slot-major, little-endian",
    }
    half = json.loads(export(*flown(), tmp_path / "f16", message_dtype="float16").read_text())["message"]
    assert half["bytes"] == 24 and wire.output_size(2, "float16") <= 60 < wire.output_size(2, "float32")
    session = OnnxController(tmp_path / "f32").session
    graph = {t.name: t.shape for t in session.get_inputs() + session.get_outputs()}
    declared = {t["name"]: t["shape"] for t in m["inputs"] + m["outputs"]}
    assert graph == declared
    assert all(t["units"] is not None and t["meaning"] for t in m["inputs"] + m["outputs"])
    model = onnx.load(tmp_path / "f32" / "controller.onnx")
    assert len(model.graph.node) <= 45 and {o.domain for o in model.opset_import} == {""}


@pytest.mark.fast
def test_the_model_ignores_what_its_masks_leave_out_and_applies_R_itself(tmp_path):
    export(*flown(), tmp_path)
    controller = OnnxController(tmp_path)
    rng = np.random.default_rng(0)
    positions = rng.uniform(-1.2, 1.2, (8, 2)).astype(np.float32)
    velocities = rng.normal(size=(8, 2)).astype(np.float32)
    inputs = controller.inputs()
    near = inputs.fill(0, positions, velocities)
    for slot in range(len(near)):
        inputs.set_message(slot, rng.normal(size=(2, 6)).astype(np.float32))
    clean = [a.copy() for a in controller.step(*inputs.arrays())]
    n = len(near)
    inputs.neighbour_position[0, n:] = np.nan  # unsensed slots hold garbage
    inputs.neighbour_velocity[0, n:] = np.inf
    inputs.messages[0, n:] = np.nan
    inputs.neighbour_position[0, n] = (0.5, 0.5)  # a sensed slot beyond R is ignored by the model itself
    inputs.neighbour_position[0, n + 1] = (3.0, 0.0)
    inputs.neighbour_mask[0, n + 1] = True
    inputs.message_mask[0, n + 1] = True
    inputs.messages[0, n + 1] = 1.0
    for got, want in zip(controller.step(*inputs.arrays()), clean):
        np.testing.assert_array_equal(got, want)


@pytest.mark.fast
def test_inputs_keep_the_nearest_M_and_count_the_others():
    inputs = Inputs(K=2, max_neighbours=3, radius=1.0)
    positions = np.array([[0, 0], [0.9, 0], [0.1, 0], [0, 0.5], [0.3, 0.3], [2, 2]], np.float32)
    near = inputs.fill(0, positions, np.zeros_like(positions))
    assert list(near) == [2, 4, 3] and inputs.overflow == 1
    np.testing.assert_array_equal(inputs.neighbour_position[0, 0], positions[2] - positions[0])  # r_j - r_i


@pytest.mark.fast
def test_c_file_is_self_contained(tmp_path):
    export(*flown(), tmp_path, format="c")
    source = (tmp_path / "controller.c").read_text()
    includes = [line for line in source.splitlines() if line.startswith("#include")]
    assert includes == ["#include <math.h>", "#include <stddef.h>"]
    assert "malloc" not in source and "0x" in source  # weights inlined as exact hex floats
    csource.compile_shared(tmp_path / "controller.c")  # -std=c99 -Wall -Werror


@pytest.mark.fast
@pytest.mark.parametrize(
    "kwargs,named",
    [
        ({"format": "tflite"}, "format='tflite'"),
        ({"max_neighbours": 0}, "max_neighbours=0"),
        ({"message_dtype": "int8"}, "message_dtype='int8'"),
    ],
)
def test_bad_export_arguments_are_one_clear_error(tmp_path, kwargs, named):
    with pytest.raises(BadInput, match=named.replace("(", r"\(")):
        export(*flown(), tmp_path, **kwargs)
