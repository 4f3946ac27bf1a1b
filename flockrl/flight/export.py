"""A checkpoint's per-agent step of Algorithm 1 as a standalone controller: ONNX or C.

One call of the exported model is one robot's control period n. Given what the robot senses
(its velocity, its neighbours' relative positions and velocities, padded to M slots with a mask)
and the messages z_j(n-1) its neighbours sent one period ago, it computes, in the policy's units
(SI / l, l the scenario's command scale):

1. x_i = [sum (v_i - v_j), sum d_ij / s_ij^2, sum d_ij / s_ij], d_ij = r_i - r_j,
   s_ij = ||d_ij||^2, over the sensed slots with ||d_ij|| < R (the model applies R itself);
2. z_i(n) = [x_i; S_n m_1; ...; S_n m_{K-1}], where S_n is the mean (or sum, as the policy's
   ``shift``) over the neighbours within R whose message is fresh, of their message slots;
3. the GNN's input map (``policy.preprocess``: RunningNorm as (z - mean) / std, or SymLog) and MLP;
4. u_i = clip(l * pi(z_i), -u_max, u_max) (what FlockingEnv applies), and the outgoing message
   z_i(n) minus its last slot.

The batched env (``FlockingEnv`` with ideal comms, ``AggregationGNN``) computes exactly this for
every agent at once; the tests replay batched rollouts agent by agent through both formats and
agree to 1e-5. The RunningNorm is two elementwise ops, not merged into the first layer: merged,
it would cancel catastrophically in float32 where |mean| >> std.

Formats: ``onnx`` (a graph built with the ``onnx`` helper API, opset 17, a free batch dimension:
about 40 nodes) and ``c`` (:mod:`flockrl.flight.csource`: one dependency-free C99 file, weights
inlined as exact hex floats). Either comes with ``manifest.json`` (:mod:`flockrl.flight.manifest`).
``flockrl-export checkpoint=RUN`` (flockrl.app.export_app) exports a trained checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from torch import nn

from flockrl.errors import BadInput
from flockrl.flight import csource, manifest
from flockrl.flight.plan import check_export
from flockrl.keys import N_FEATURES
from flockrl.learn.policy import ACTIVATION_CLASSES, AggregationGNN, RunningNorm, SymLog
from flockrl.sim.scenario import Scenario

OPSET = 17
MAX_NEIGHBOURS = 32


@dataclass(frozen=True)
class ControllerSpec:
    """Everything the exported step computes with: the numbers of one policy in one scenario."""

    K: int
    shift: str
    radius: float  # R, m
    scale: float  # l
    u_max: float  # m/s^2
    max_neighbours: int  # M
    activation: str
    layers: list[tuple[np.ndarray, np.ndarray]]  # (W [out, in], b [out]), float32
    norm: str  # "none", "running" or "symlog"
    norm_mean: np.ndarray | None  # float32 [6K], with norm == "running"
    norm_std: np.ndarray | None


def controller_spec(policy: AggregationGNN, scenario: Scenario, max_neighbours: int = MAX_NEIGHBOURS) -> ControllerSpec:
    """The spec of ``policy`` flown in ``scenario`` with at most ``max_neighbours`` neighbours."""
    check_export("onnx", max_neighbours)
    layers, wanted = [], ACTIVATION_CLASSES[policy.activation]
    for module in policy.mlp:
        if isinstance(module, nn.Linear):
            layers.append((_f32(module.weight), _f32(module.bias)))
        elif not isinstance(module, wanted):
            raise BadInput(
                f"the policy's MLP holds a {type(module).__name__}: export handles Linear and {wanted.__name__}"
            )
    norm, mean, std = "none", None, None
    pre = policy.preprocess
    if isinstance(pre, RunningNorm) and float(pre.count) > 0:
        norm, mean = "running", _f32(pre.mean)
        std = _f32((pre.m2 / pre.count + pre.eps).sqrt())  # as RunningNorm.forward: float64, then float32
    elif isinstance(pre, SymLog):
        norm = "symlog"
    c = scenario.config
    return ControllerSpec(
        K=policy.K,
        shift=policy.aggregation.shift,
        radius=float(c.radius),
        scale=float(scenario.command_scale),
        u_max=float(c.u_max),
        max_neighbours=max_neighbours,
        activation=policy.activation,
        layers=layers,
        norm=norm,
        norm_mean=mean,
        norm_std=std,
    )


def _f32(tensor) -> np.ndarray:
    return tensor.detach().cpu().numpy().astype(np.float32)


# ----------------------------------------------------------------------------- ONNX
class _Graph:
    """A small builder: named nodes and constants, in order."""

    def __init__(self):
        self.nodes, self.consts, self._n = [], [], 0

    def const(self, value, dtype=np.float32) -> str:
        name = f"c{len(self.consts)}"
        self.consts.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, out: str | None = None, **attrs) -> str:
        self._n += 1
        out = out or f"t{self._n}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=f"{op_type}_{self._n}", **attrs))
        return out


def _activation(g: _Graph, name: str, x: str) -> str:
    if name == "tanh":
        return g.op("Tanh", x)
    if name == "relu":
        return g.op("Relu", x)
    if name == "elu":
        return g.op("Elu", x, alpha=1.0)
    if name == "silu":
        return g.op("Mul", x, g.op("Sigmoid", x))
    # gelu, exact (torch's default): x / 2 (1 + erf(x / sqrt 2))
    erf = g.op("Erf", g.op("Mul", x, g.const(1 / np.sqrt(2))))
    return g.op("Mul", g.op("Mul", x, g.const(0.5)), g.op("Add", erf, g.const(1.0)))


def onnx_model(spec: ControllerSpec) -> onnx.ModelProto:
    """The ONNX graph of one control period (see the module docstring), checked by onnx.checker.

    Few nodes (onnxruntime's cost is mostly per node): per slot j, [-v_j, d_ij / s_ij^2, d_ij / s_ij]
    (zero unless j is sensed within R) summed over the slots in one reduction, plus |N_i| v_i, is
    x_i; the messages are summed likewise over the fresh ones. Multiplications by l = 1 are left out.
    """
    K, M, F = spec.K, spec.max_neighbours, N_FEATURES
    S = K - 1
    g = _Graph()
    zero, one = g.const(0.0), g.const(1.0)
    ax1, ax2 = g.const([1], np.int64), g.const([2], np.int64)

    def scaled(x: str, factor: float) -> str:
        return x if factor == 1.0 else g.op("Mul", x, g.const(factor))

    # Policy units: d_ij = (r_i - r_j) / l = -(r_j - r_i) / l; velocities / l. Per-slot scalars are [B, M, 1].
    d = g.op("Neg", "neighbour_position") if spec.scale == 1.0 else scaled("neighbour_position", -1.0 / spec.scale)
    s = g.op("ReduceSum", g.op("Mul", d, d), ax2, keepdims=1)
    radius = spec.radius / spec.scale
    near = g.op("And", g.op("Unsqueeze", "neighbour_mask", ax2), g.op("Less", s, g.const(radius * radius)))
    inv = g.op("Reciprocal", g.op("Where", near, s, one))
    v_j = scaled("neighbour_velocity", 1.0 / spec.scale)
    per_slot = g.op("Concat", g.op("Neg", v_j), g.op("Mul", d, g.op("Mul", inv, inv)), g.op("Mul", d, inv), axis=2)
    sums = g.op("ReduceSum", g.op("Where", near, per_slot, zero), ax1, keepdims=1)  # [B, 1, 6]; unsensed: anything
    # x_i = [|N_i| v_i - sum v_j, ...]: the env's own arithmetic (sum (v_i - v_j) would round otherwise).
    degree = g.op("ReduceSum", g.op("Cast", near, to=TensorProto.FLOAT), ax1, keepdims=1)  # [B, 1, 1]
    own = g.op("Mul", degree, g.op("Unsqueeze", scaled("velocity", 1.0 / spec.scale), ax1))
    x = g.op("Add", g.op("Pad", own, g.const([0, 0, 0, 0, 0, 4], np.int64)), sums)
    if S:
        fresh = g.op("And", near, g.op("Unsqueeze", "message_mask", ax2))
        received = g.op(
            "ReduceSum",
            g.op("Where", g.op("Unsqueeze", fresh, g.const([3], np.int64)), "messages", zero),
            ax1,
            keepdims=0,
        )  # [B, K-1, 6]
        if spec.shift == "mean":  # the mean over the fresh messages (0 when there is none)
            count = g.op("ReduceSum", g.op("Cast", fresh, to=TensorProto.FLOAT), ax1, keepdims=1)  # [B, 1, 1]
            received = g.op("Div", received, g.op("Max", count, one))
        z = g.op("Concat", x, received, axis=1)  # [B, K, 6]
        g.op("Slice", z, g.const([0], np.int64), g.const([S], np.int64), ax1, out="message")
    else:
        z = x
    h = g.op("Reshape", z, g.const([-1, K * F], np.int64))
    if spec.norm == "running":
        h = g.op("Div", g.op("Sub", h, g.const(spec.norm_mean)), g.const(spec.norm_std))
    elif spec.norm == "symlog":
        h = g.op("Mul", g.op("Sign", h), g.op("Log", g.op("Add", g.op("Abs", h), one)))
    for k, (w, b) in enumerate(spec.layers):
        h = g.op("Gemm", h, g.const(w), g.const(b), transB=1)
        if k < len(spec.layers) - 1:
            h = _activation(g, spec.activation, h)
    g.op("Clip", scaled(h, spec.scale), g.const(-spec.u_max), g.const(spec.u_max), out="action")

    types = {"float32": TensorProto.FLOAT, "bool": TensorProto.BOOL}
    ins, outs = manifest.tensors(K, M)

    def value_info(t):
        return helper.make_tensor_value_info(t["name"], types[t["dtype"]], t["shape"])

    graph = helper.make_graph(
        g.nodes, "flockrl_agent_step", [value_info(t) for t in ins], [value_info(t) for t in outs], g.consts
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="flockrl.flight")
    model.ir_version = 8  # opset 17's IR: what onnxruntime releases back to 1.13 load
    onnx.checker.check_model(model, full_check=True)
    return model


# ---------------------------------------------------------------------------- export
def export(
    policy: AggregationGNN,
    scenario: Scenario,
    out_dir: str | Path,
    *,
    format: str = "onnx",
    max_neighbours: int = MAX_NEIGHBOURS,
    message_dtype: str = "float32",
    source: dict | None = None,
) -> Path:
    """Export one robot's step of ``policy`` flown in ``scenario``, as ONNX or C, with its manifest.

    Writes into ``out_dir`` the model (``controller.onnx`` or ``controller.c``) and ``manifest.json`` (its inputs,
    outputs, message layout and the numbers it was built with); returns the manifest's path.

    Args:
        policy (AggregationGNN): the controller.
        scenario (Scenario): where it flies: R, the command scale and u_max go into the model.
        out_dir (str or Path): the folder written (made if missing).

    Keyword Args:
        format (str, optional): ``"onnx"`` or ``"c"`` (one dependency-free C99 file). Defaults to ``"onnx"``.
        max_neighbours (int, optional): M, the neighbour slots the model takes (the nearest within R are kept).
            Defaults to ``32``.
        message_dtype (str, optional): the messages' floats on the wire, ``"float32"`` or ``"float16"``. Defaults
            to ``"float32"``.
        source (dict, optional): where the policy comes from (its checkpoint and that file's sha256, say),
            recorded in the manifest. Defaults to ``None``.

    Examples:
        >>> import json, tempfile
        >>> from flockrl import AggregationGNN, export, make_scenario
        >>> folder = tempfile.TemporaryDirectory()
        >>> path = export(AggregationGNN(K=3), make_scenario(n_agents=10), folder.name, format="onnx")
        >>> sorted(p.name for p in path.parent.iterdir())
        ['controller.onnx', 'manifest.json']
        >>> json.loads(path.read_text())["K"]
        3
        >>> folder.cleanup()
    """
    check_export(format, max_neighbours)
    manifest.require_dtype(message_dtype)
    spec = controller_spec(policy, scenario, max_neighbours)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = f"controller.{format}"
    if format == "onnx":
        (out / name).write_bytes(onnx_model(spec).SerializeToString())
    else:
        (out / name).write_text(csource.c_source(spec))
    ins, outs = manifest.tensors(spec.K, spec.max_neighbours)
    if format == "c":  # one agent per call: the batch is 1, and K = 1 passes NULL for the message pointers
        for t in ins + outs:
            t["shape"] = [1 if s == "batch" else s for s in t["shape"]]
    arch = policy.config()
    return manifest.write(
        out,
        {
            "flockrl_flight": manifest.FORMAT,
            "format": format,
            "model": name,
            "source": {**(source or {}), "scenario": scenario.name},
            "K": spec.K,
            "shift": spec.shift,
            "radius": spec.radius,
            "command_scale": spec.scale,
            "u_max": spec.u_max,
            "max_neighbours": spec.max_neighbours,
            "policy": {"hidden": arch["hidden"], "activation": spec.activation, "input_norm": spec.norm},
            "message": manifest.message_layout(spec.K, message_dtype),
            "inputs": ins,
            "outputs": outs,
            **({"c_function": csource.SIGNATURE} if format == "c" else {"opset": OPSET}),
        },
    )
