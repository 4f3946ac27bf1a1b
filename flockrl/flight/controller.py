"""An exported ONNX controller run by onnxruntime on numpy arrays: what a robot process calls.

Imports numpy, onnxruntime and the standard library only (the robot process must not load
torch). :class:`OnnxController` loads ``manifest.json`` and its model; :meth:`OnnxController.step`
is one control period of one agent (or of a batch of agents: the batch dimension is free).
:class:`Inputs` holds one agent's padded input arrays, allocated once and refilled each period.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from flockrl.errors import BadInput
from flockrl.flight import manifest as manifests


class Inputs:
    """One agent's model inputs (batch 1), filled from what it senses.

    :meth:`fill` puts the sensed robots within R into the first slots, nearest first; where more
    than M are within R, the M nearest are kept and :attr:`overflow` counts the others (a flight
    with overflow is not the batched env's computation: export with a larger M).
    """

    def __init__(self, K: int, max_neighbours: int, radius: float):
        M, self.K, self.radius = max_neighbours, K, radius
        self.velocity = np.zeros((1, 2), np.float32)
        self.neighbour_position = np.zeros((1, M, 2), np.float32)
        self.neighbour_velocity = np.zeros((1, M, 2), np.float32)
        self.neighbour_mask = np.zeros((1, M), np.bool_)
        self.messages = np.zeros((1, M, max(K - 1, 1), 6), np.float32)
        self.message_mask = np.zeros((1, M), np.bool_)
        self.slot_ids = np.full(M, -1, np.int64)  # the robot in each slot
        self.overflow = 0

    def fill(self, me: int, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Sense the world: ``position``, ``velocity`` ``[N, 2]`` (float32, m and m/s), robot ``me``.

        Returns the ids of the neighbours placed, in slot order; the messages are left empty for
        :meth:`set_message`.
        """
        M = self.neighbour_mask.shape[1]
        offset = position - position[me]  # r_j - r_i, float32 as the env's d_ij (up to sign)
        sq = (offset * offset).sum(-1)
        sq[me] = np.inf
        near = np.flatnonzero(sq < self.radius * self.radius)
        if len(near) > M:
            self.overflow = len(near) - M
            near = near[np.argsort(sq[near], kind="stable")[:M]]
        else:
            self.overflow = 0
        n = len(near)
        self.velocity[0] = velocity[me]
        self.neighbour_position[0, :n] = offset[near]
        self.neighbour_velocity[0, :n] = velocity[near]
        self.neighbour_mask[0] = False
        self.neighbour_mask[0, :n] = True
        self.message_mask[0] = False
        self.slot_ids[:] = -1
        self.slot_ids[:n] = near
        return near

    def set_message(self, slot: int, message: np.ndarray | None) -> None:
        """The message of the neighbour in ``slot`` (``[K-1, 6]``); None: zeros, fresh (period 0)."""
        if message is None:
            self.messages[0, slot] = 0.0
        else:
            self.messages[0, slot] = message
        self.message_mask[0, slot] = True

    def arrays(self) -> tuple[np.ndarray, ...]:
        base = (self.velocity, self.neighbour_position, self.neighbour_velocity, self.neighbour_mask)
        return base + ((self.messages, self.message_mask) if self.K > 1 else ())


class OnnxController:
    """An exported controller (its folder, manifest or model file) in one onnxruntime session.

    ``threads`` is onnxruntime's intra-op thread count: 1 (the default) is fastest for this tiny
    graph and leaves the other cores to the other robots.
    """

    def __init__(self, model: str | Path, threads: int = 1):
        self.manifest = manifests.read(model)
        if self.manifest["format"] != "onnx":
            raise BadInput(f"model={str(model)!r} is a {self.manifest['format']!r} export: the robot runs ONNX ones")
        self.K, self.M = self.manifest["K"], self.manifest["max_neighbours"]
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        path = manifests.model_path(self.manifest)
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as err:  # noqa: BLE001 - any unloadable model gets one clear line
            raise BadInput(
                f"model={str(path)!r} cannot be loaded by onnxruntime ({type(err).__name__}): export again"
            ) from None
        self.input_names = [t["name"] for t in self.manifest["inputs"]]
        self.output_names = [t["name"] for t in self.manifest["outputs"]]

    def inputs(self) -> Inputs:
        return Inputs(self.K, self.M, self.manifest["radius"])

    def step(self, *arrays: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(action [B, 2], message [B, K-1, 6] or None)`` from the inputs in the manifest's order."""
        out = self.session.run(self.output_names, dict(zip(self.input_names, arrays)))
        return out[0], (out[1] if self.K > 1 else None)

    def bind(self, inputs: Inputs) -> Bound:
        """A call bound to ``inputs``' arrays and to preallocated outputs (what a robot runs each period)."""
        return Bound(self, inputs)


class Bound:
    """One agent's step with its inputs and outputs bound in place (onnxruntime's IOBinding):
    :meth:`run` reads ``inputs``' arrays as they are now and writes :attr:`action` ``[1, 2]`` and
    :attr:`message` ``[1, K-1, 6]``. It saves the per-call conversions of ``session.run`` (about
    a third of a call on this small graph)."""

    def __init__(self, controller: OnnxController, inputs: Inputs):
        self.session, self.inputs = controller.session, inputs
        self.action = np.zeros((1, 2), np.float32)
        self.message = np.zeros((1, max(controller.K - 1, 1), 6), np.float32) if controller.K > 1 else None
        self.binding = self.session.io_binding()
        for name, array in zip(controller.input_names, inputs.arrays()):
            self.binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(array))
        for name, array in zip(controller.output_names, (self.action, self.message)):
            self.binding.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(array))

    def run(self) -> None:
        # No RunOptions: onnxruntime's graph-capture probe of a RunOptions costs more than the call itself.
        self.session.run_with_iobinding(self.binding)
