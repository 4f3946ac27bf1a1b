"""flockrl's C++ kernels, one library of torch ops built at first use from the sources beside this file.

* ``torch.ops.flockrl.pair_pass`` (``pair_pass.cpp``): a step's dense pair pass, :mod:`flockrl.sim.pair_kernel`;
* ``torch.ops.flockrl.tanh_`` (``tanh.cpp``): tanh in place as a rational approximation, the fused update's
  forward (:func:`tanh_`);
* ``torch.ops.flockrl.nearest_squared`` (``nearest.cpp``): each agent's squared distance to its nearest other
  agent, the dense path of :mod:`flockrl.sim.measures`, bit for bit its torch formula.

The library is built once per machine and source (``torch.utils.cpp_extension``, with the C++ compiler
torch.compile already needs) into torch's extension directory, in a folder named by the sources' hash,
where later processes load it in a fraction of a second; cpp_extension's lock keeps two processes from
building at once. Each op has its shapes registered, so a ``torch.compile``'d step calls it too. Where no
compiler is found or the build fails, :func:`load` warns once and each op's torch path does its work.
``FLOCKRL_KERNELS=off`` in the environment gives the torch paths too, without building (for runs that must
repeat, bit for bit, ones made before a kernel existed); ``on``, the default, the kernels where they build.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import warnings
from pathlib import Path

import torch
from torch import Tensor

from flockrl import rules

SOURCES = tuple(Path(__file__).with_name(name) for name in ("pair_pass.cpp", "tanh.cpp", "nearest.cpp"))
#: No contraction of a * b + c into an FMA: nearest_squared's sums must be the torch formula's.
FLAGS = ("-O3", "-fopenmp", "-ffp-contract=off")

_loaded: bool | None = None  # None: not tried yet in this process
_failure = ""  # why it could not be built, once tried
SWITCH = "FLOCKRL_KERNELS"


def _build() -> None:
    """Build (or find built) and load the library. The build directory is named by the sources' and flags' hash,
    so checkouts of the same sources share one build and a changed source gets its own."""
    from torch.utils import cpp_extension

    compiler = os.environ.get("CXX", "c++")  # what cpp_extension compiles with; asked here, for a one-line answer
    if shutil.which(compiler) is None:
        raise FileNotFoundError(f"no C++ compiler {compiler!r} on PATH")
    if not cpp_extension.is_ninja_available():
        raise FileNotFoundError("no ninja on PATH")
    codes = {source.name: source.read_bytes() for source in SOURCES}
    digest = hashlib.sha256(repr(FLAGS).encode() + b"".join(name.encode() + code for name, code in codes.items()))
    name = "flockrl_kernels_" + digest.hexdigest()[:12]
    directory = Path(cpp_extension._get_build_directory(name, verbose=False))
    for file, code in codes.items():
        if not (directory / file).exists():  # one path for every checkout: ninja then sees the same build
            partial = directory / f".{file}.{os.getpid()}"
            partial.write_bytes(code)
            os.replace(partial, directory / file)
    cpp_extension.load(
        name,
        [str(directory / file) for file in codes],
        extra_cflags=list(FLAGS),
        extra_ldflags=["-fopenmp"],
        build_directory=str(directory),
        is_python_module=False,
        verbose=False,
    )
    torch.library.register_fake("flockrl::pair_pass", _pair_pass_shapes)
    torch.library.register_fake("flockrl::tanh_", lambda x: None)
    torch.library.register_fake("flockrl::nearest_squared", lambda position: position.new_empty(position.shape[:2]))


def _pair_pass_shapes(position, velocity, messages, radius, rho, u_max):
    """What pair_pass returns, for torch.compile's tracing."""
    flocks, n = position.shape[:2]
    m = 0 if messages is None else messages.shape[2]
    each = [(flocks, n, 6), (flocks, n), (flocks, n, 2), (flocks, n, 2), (flocks, n, m)]
    return tuple(position.new_empty(shape) for shape in each)


def load() -> bool:
    """Whether the kernels are usable in this process, building them the first time (a warning, once, if not).

    Examples:
        >>> from flockrl import kernels
        >>> kernels.load() in (True, False)
        True
    """
    global _loaded, _failure
    if _switched_off():
        return False
    if _loaded is None:
        try:
            _build()
            _loaded = True
        except Exception as error:  # no compiler, no ninja, a failed build: the torch paths do the work
            last = [line for line in str(error).splitlines() if line.strip()][-1:]
            _loaded, _failure = False, f"{type(error).__name__}: {last[0].strip() if last else ''}"
            warnings.warn(
                f"flockrl: the C++ kernels could not be built ({_failure}); using the torch paths", stacklevel=2
            )
    return _loaded


def _switched_off() -> bool:
    """Whether the environment asks for the torch paths (read at each call: an in-process run may set it)."""
    value = os.environ.get(SWITCH, "on")
    rules.KERNELS(SWITCH, value)
    return value == "off"


def failure() -> str:
    """Why the kernels are not used (empty where they are, or were not tried yet)."""
    return f"{SWITCH}=off" if _switched_off() else _failure


def tanh_(x: Tensor) -> Tensor:
    """``x``'s tanh in place: by ``tanh.cpp`` where it takes ``x`` (a contiguous float32 CPU tensor, no gradient),
    else by :meth:`torch.Tensor.tanh_`.

    The kernel's rational approximation is within 1.5e-7 of torch's tanh over every float32 (it keeps +-0, NaN,
    gives +-1 at +-inf; ``tests/test_kernels.py``), at a fraction of its time.

    Args:
        x (Tensor): what to take the tanh of, in place.

    Examples:
        >>> import torch
        >>> from flockrl import kernels
        >>> x = torch.linspace(-3, 3, 101)
        >>> expected = torch.tanh(x)
        >>> bool((kernels.tanh_(x) - expected).abs().max() < 2e-7)
        True
    """
    if x.dtype == torch.float32 and x.device.type == "cpu" and x.is_contiguous() and not x.requires_grad and load():
        torch.ops.flockrl.tanh_(x)
        return x
    return x.tanh_()
