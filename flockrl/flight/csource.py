"""The exported step as one dependency-free C99 file (a microcontroller target), and its loader.

:func:`c_source` writes the same computation as the ONNX graph of :mod:`flockrl.flight.export`
for one agent per call, with the weights inlined as exact hex-float literals, no allocation, no
globals that change, and ``<math.h>`` only (``tanhf``, ``expf``, ``erff``, ``log1pf``, ``expm1f``)::

    int flockrl_step(const float velocity[2],
                     const float neighbour_position[M][2],     // r_j - r_i (m)
                     const float neighbour_velocity[M][2],     // v_j (m/s)
                     const unsigned char neighbour_mask[M],    // 1: a sensed robot
                     const float messages[M][K-1][6],          // z_j(n-1) minus its last slot
                     const unsigned char message_mask[M],      // 1: messages[j] is fresh
                     float action[2],                          // u_i (m/s^2)
                     float message[K-1][6]);                   // z_i(n) minus its last slot

It returns the count of neighbours within R. With K = 1 the three message pointers are unused
(pass NULL). :func:`compile_shared` builds it with the machine's C compiler into a shared library;
:class:`CController` calls that through ctypes (what the tests compare with the batched env).
"""

from __future__ import annotations

import ctypes
import hashlib
import shutil
import subprocess
from pathlib import Path

import numpy as np

from flockrl.errors import BadInput

SIGNATURE = (
    "int flockrl_step(const float *velocity, const float *neighbour_position, const float *neighbour_velocity, "
    "const unsigned char *neighbour_mask, const float *messages, const unsigned char *message_mask, "
    "float *action, float *message)"
)
_ACTIVATIONS = {
    "tanh": "tanhf(v)",
    "relu": "(v > 0.0f ? v : 0.0f)",
    "elu": "(v > 0.0f ? v : expm1f(v))",
    "silu": "(v / (1.0f + expf(-v)))",
    "gelu": "(0.5f * v * (1.0f + erff(v * 0x1.6a09e6p-1f)))",
}


def _floats(values: np.ndarray) -> str:
    """float32 values as exact C hex literals, 6 per line."""
    flat = [f"{float(v).hex()}f" for v in np.asarray(values, np.float32).reshape(-1)]
    return ",\n    ".join(", ".join(flat[i : i + 6]) for i in range(0, len(flat), 6))


def c_source(spec) -> str:
    """The C file of a :class:`flockrl.flight.export.ControllerSpec`."""
    K, M = spec.K, spec.max_neighbours
    S = K - 1
    width = max(w.shape[0] for w, _ in spec.layers)
    radius = spec.radius / spec.scale
    out = [
        "/* flockrl.flight: the per-agent step of Algorithm 1 (Tolstaya et al., CoRL 2019), generated from a",
        f" * checkpoint. K = {K}, shift = {spec.shift}, R = {spec.radius!r} m, l = {spec.scale!r},"
        f" u_max = {spec.u_max!r} m/s^2, M = {M}.",
        f" * {SIGNATURE}; see manifest.json. C99, <math.h> only. */",
        "#include <math.h>",
        "#include <stddef.h>",
        "",
        f"#define FLOCKRL_K {K}",
        f"#define FLOCKRL_MAX_NEIGHBOURS {M}",
        "#define FLOCKRL_FEATURES 6",
        "",
    ]
    for k, (w, b) in enumerate(spec.layers):
        out += [
            f"static const float W{k}[{w.shape[0]} * {w.shape[1]}] = {{\n    {_floats(w)}}};",
            f"static const float B{k}[{b.shape[0]}] = {{\n    {_floats(b)}}};",
        ]
    if spec.norm == "running":
        out += [
            f"static const float NORM_MEAN[{K * 6}] = {{\n    {_floats(spec.norm_mean)}}};",
            f"static const float NORM_STD[{K * 6}] = {{\n    {_floats(spec.norm_std)}}};",
        ]
    f = lambda v: f"{float(np.float32(v)).hex()}f"  # noqa: E731 - a literal, as the ONNX graph's constants
    out += [
        "",
        "int flockrl_step(const float *velocity, const float *neighbour_position,",
        "                 const float *neighbour_velocity, const unsigned char *neighbour_mask,",
        "                 const float *messages, const unsigned char *message_mask, float *action, float *message) {",
        f"    const float inv_l = {f(1.0 / spec.scale)}, neg_inv_l = {f(-1.0 / spec.scale)};",
        f"    const float r2 = {f(radius * radius)};",
        f"    float z[{K * 6}] = {{0}}, h[{width}], g[{width}];",
        "    float degree = 0.0f, vx = 0.0f, vy = 0.0f;",
        "    int j, k, o, i;",
        *(["    float fresh = 0.0f;"] if S else []),
        f"    for (j = 0; j < {M}; ++j) {{",
        "        float dx, dy, s, inv;",
        "        if (!neighbour_mask[j]) continue;",
        "        dx = neighbour_position[2 * j] * neg_inv_l;",
        "        dy = neighbour_position[2 * j + 1] * neg_inv_l;",
        "        s = dx * dx + dy * dy;",
        "        if (!(s < r2)) continue;",
        "        inv = 1.0f / s;",
        "        degree += 1.0f;",
        "        vx += neighbour_velocity[2 * j] * inv_l;",
        "        vy += neighbour_velocity[2 * j + 1] * inv_l;",
        "        z[2] += dx * (inv * inv); z[3] += dy * (inv * inv);",
        "        z[4] += dx * inv; z[5] += dy * inv;",
    ]
    if S:
        out += [
            "        if (message_mask[j]) {",
            "            fresh += 1.0f;",
            f"            for (k = 0; k < {S * 6}; ++k) z[6 + k] += messages[{S * 6} * j + k];",
            "        }",
        ]
    out += [
        "    }",
        "    z[0] = degree * (velocity[0] * inv_l) - vx;",
        "    z[1] = degree * (velocity[1] * inv_l) - vy;",
    ]
    if S and spec.shift == "mean":
        out += [f"    if (fresh > 1.0f) for (k = 6; k < {K * 6}; ++k) z[k] /= fresh;"]
    if S:
        out += [f"    for (k = 0; k < {S * 6}; ++k) message[k] = z[k];"]
    else:
        out += ["    (void)messages; (void)message_mask; (void)message; (void)k;"]
    if spec.norm == "running":
        out += [f"    for (k = 0; k < {K * 6}; ++k) z[k] = (z[k] - NORM_MEAN[k]) / NORM_STD[k];"]
    elif spec.norm == "symlog":
        out += [
            f"    for (k = 0; k < {K * 6}; ++k) {{",
            "        float a = z[k];",
            "        z[k] = a > 0.0f ? log1pf(a) : (a < 0.0f ? -log1pf(-a) : a);",
            "    }",
        ]
    src = "z"
    for n, (w, _) in enumerate(spec.layers):
        rows, cols = w.shape
        dst = "h" if n % 2 == 0 else "g"
        last = n == len(spec.layers) - 1
        act = "v" if last else _ACTIVATIONS[spec.activation]
        out += [
            f"    for (o = 0; o < {rows}; ++o) {{",
            f"        float v = B{n}[o];",
            f"        for (i = 0; i < {cols}; ++i) v += W{n}[{cols} * o + i] * {src}[i];",
            f"        {dst}[o] = {act};",
            "    }",
        ]
        src = dst
    out += [
        "    for (o = 0; o < 2; ++o) {",
        f"        float u = {src}[o] * {f(spec.scale)};",
        f"        action[o] = u < {f(-spec.u_max)} ? {f(-spec.u_max)} : (u > {f(spec.u_max)} ? {f(spec.u_max)} : u);",
        "    }",
        "    return (int)degree;",
        "}",
        "",
    ]
    return "\n".join(out)


def compile_shared(c_file: str | Path, out: str | Path | None = None, compiler: str = "cc") -> Path:
    """Build ``c_file`` into a shared library (``-O2 -std=c99``, no fast math) with the machine's compiler.

    By default the library is named after the source's hash (``controller-<sha>.so``): a process
    that loaded one library keeps it for that path (``dlopen``), so a rebuilt model needs a new name.
    """
    c_file = Path(c_file)
    digest = hashlib.sha256(c_file.read_bytes()).hexdigest()[:12]
    out = Path(out) if out is not None else c_file.with_name(f"{c_file.stem}-{digest}.so")
    cc = shutil.which(compiler) or shutil.which("gcc")
    if cc is None:
        raise BadInput(f"compiler={compiler!r} is not on PATH: install a C compiler (gcc) to build {c_file}")
    cmd = [cc, "-O2", "-std=c99", "-Wall", "-Werror", "-shared", "-fPIC", "-o", str(out), str(c_file), "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise BadInput(f"{c_file} did not compile ({' '.join(cmd)}): {done.stderr.strip()[:2000]}")
    return out


class CController:
    """The compiled C step through ctypes: ``step(...)`` takes one agent's arrays as the ONNX model's
    inputs without the batch dimension, and returns ``(action [2], message [K-1, 6] or None)``."""

    def __init__(self, library: str | Path, K: int, max_neighbours: int):
        self.K, self.M = K, max_neighbours
        self._lib = ctypes.CDLL(str(library))
        self._fn = self._lib.flockrl_step
        self._fn.restype = ctypes.c_int
        self._action = np.zeros(2, np.float32)
        self._message = np.zeros((max(K - 1, 1), 6), np.float32)

    @staticmethod
    def _ptr(array: np.ndarray | None, dtype):
        if array is None:
            return None
        array = np.ascontiguousarray(array, dtype)
        return array.ctypes.data_as(ctypes.c_void_p), array

    def step(self, velocity, neighbour_position, neighbour_velocity, neighbour_mask, messages=None, message_mask=None):
        args = [
            self._ptr(velocity, np.float32),
            self._ptr(neighbour_position, np.float32),
            self._ptr(neighbour_velocity, np.float32),
            self._ptr(neighbour_mask, np.uint8),
            self._ptr(messages, np.float32),
            self._ptr(message_mask, np.uint8),
            (self._action.ctypes.data_as(ctypes.c_void_p), self._action),
            (self._message.ctypes.data_as(ctypes.c_void_p), self._message),
        ]
        self._fn(*[a[0] if a is not None else None for a in args])
        return self._action.copy(), (self._message.copy() if self.K > 1 else None)
