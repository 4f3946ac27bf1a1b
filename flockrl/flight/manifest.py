"""The manifest: the JSON file beside an exported controller that says how to call it.

It is written by :mod:`flockrl.flight.export` and read by the robot process, so it imports the
standard library only. Its fields (``manifest.json``)::

    flockrl_flight        format number of this manifest (1)
    format, model         "onnx" or "c", and the model file's name (beside the manifest)
    source                the checkpoint (path, sha256), the scenario it was exported for
    K, shift              slots of the aggregation sequence z_i, and the shift operator (mean|sum)
    radius                R (m): a neighbour counts when ||r_j - r_i|| < R
    command_scale         l: the policy sees SI / l and its output is multiplied by l
    u_max                 per-axis saturation of the action (m/s^2)
    max_neighbours        M, the padded neighbour count of the inputs
    policy                the MLP: hidden widths, activation, input normalization (inside the model)
    message               the outgoing message z_i(n) minus its last slot: slots (K - 1), floats per
                          slot (6), dtype on the wire (float32|float16), bytes
    inputs, outputs       per tensor: name, shape ("batch" is free in ONNX, 1 in C), dtype, units,
                          meaning (sign conventions included)

Units: positions m, velocities m/s, actions m/s^2, world frame (x, y). The features and
messages are in the policy's units (SI / l), as the batched env's history.
"""

from __future__ import annotations

import json
from pathlib import Path

from flockrl.errors import BadInput
from flockrl.options import MESSAGE_DTYPES
from flockrl.sim.comms import DTYPE_BYTES

FORMAT = 1
NAME = "manifest.json"
FEATURES = 6


def tensors(K: int, M: int) -> tuple[list[dict], list[dict]]:
    """The controller's inputs and outputs, in call order (K = 1 has no message tensors)."""
    inputs = [
        {
            "name": "velocity",
            "shape": ["batch", 2],
            "dtype": "float32",
            "units": "m/s",
            "meaning": "v_i, the agent's own velocity, world frame",
        },
        {
            "name": "neighbour_position",
            "shape": ["batch", M, 2],
            "dtype": "float32",
            "units": "m",
            "meaning": "r_j - r_i: where each sensed neighbour is, relative to the agent (world axes); the features "
            "use d_ij = r_i - r_j, the negative of this",
        },
        {
            "name": "neighbour_velocity",
            "shape": ["batch", M, 2],
            "dtype": "float32",
            "units": "m/s",
            "meaning": "v_j: each sensed neighbour's own velocity, world frame (not relative)",
        },
        {
            "name": "neighbour_mask",
            "shape": ["batch", M],
            "dtype": "bool",
            "units": "",
            "meaning": "true where slot j holds a sensed robot; slots past the robots sensed are false and may hold "
            "anything. The model itself keeps only those with ||r_j - r_i|| < R",
        },
    ]
    outputs = [
        {
            "name": "action",
            "shape": ["batch", 2],
            "dtype": "float32",
            "units": "m/s^2",
            "meaning": "u_i, the acceleration command as the env applies it: l * pi(z_i), clipped per axis to "
            "[-u_max, u_max]",
        },
    ]
    if K > 1:
        inputs += [
            {
                "name": "messages",
                "shape": ["batch", M, K - 1, FEATURES],
                "dtype": "float32",
                "units": "policy (SI / l)",
                "meaning": "z_j(n-1) minus its last slot, as neighbour j sent it one period ago; slot j of the same "
                "neighbour as neighbour_position[j]",
            },
            {
                "name": "message_mask",
                "shape": ["batch", M],
                "dtype": "bool",
                "units": "",
                "meaning": "true where messages[j] holds a fresh message (a neighbour that is sensed but silent is "
                "counted in the features, not in the aggregation); at period 0 every sensed neighbour's "
                "message is zeros, as the env's history at reset",
            },
        ]
        outputs += [
            {
                "name": "message",
                "shape": ["batch", K - 1, FEATURES],
                "dtype": "float32",
                "units": "policy (SI / l)",
                "meaning": "z_i(n) minus its last slot: slot 0 = x_i(n), slot k = S_n applied to the neighbours' slot "
                "k - 1; what the neighbours need next period",
            },
        ]
    return inputs, outputs


def message_layout(K: int, dtype: str) -> dict:
    require_dtype(dtype)
    slots = K - 1
    return {
        "slots": slots,
        "floats_per_slot": FEATURES,
        "dtype": dtype,
        "bytes": slots * FEATURES * DTYPE_BYTES[dtype],
        "order": "slot-major, little-endian",
    }


def require_dtype(dtype: str) -> None:
    if dtype not in MESSAGE_DTYPES:
        raise BadInput(f"message_dtype={dtype!r} is not allowed: expected one of {MESSAGE_DTYPES}")


def write(folder: Path, manifest: dict) -> Path:
    path = Path(folder) / NAME
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def read(path: str | Path) -> dict:
    """The manifest of an exported controller: ``path`` is the manifest, its folder or the model file."""
    given = path = Path(path)
    if path.is_dir():
        path = path / NAME
    elif path.suffix != ".json":
        path = path.with_name(NAME)
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise BadInput(
            f"model={str(given)!r}: {path} cannot be read ({type(err).__name__}): "
            f"give the folder python -m flockrl.flight.export wrote"
        ) from None
    if not isinstance(manifest, dict) or manifest.get("flockrl_flight") != FORMAT:
        raise BadInput(f"{path} is not a flockrl flight manifest of format {FORMAT}: export the checkpoint again")
    manifest["path"] = str(path)
    return manifest


def model_path(manifest: dict) -> Path:
    return Path(manifest["path"]).with_name(manifest["model"])
