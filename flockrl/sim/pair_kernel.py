"""The dense pair pass of one step as one C++ kernel (``pair_kernel.cpp``), built at first use.

What :func:`flockrl.sim.flocking.flock_terms` computes from :class:`~flockrl.sim.neighbours.DensePairs`
for the ideal channel (features, degrees, both experts, the received messages) takes about a dozen
``[B, N, N]`` torch operations, each paying its own dispatch and a pass over memory. The kernel does
the same in one sweep over each flock's pairs, its rows split over torch's threads; its sums run in
another order, so it agrees with the torch path to float rounding, not bit for bit.

The kernel is built once per machine and source (``torch.utils.cpp_extension``, with the C++ compiler
torch.compile already needs) into torch's extension directory, where later processes load it in a
fraction of a second; its lock keeps two processes from building at once. It is an op,
``torch.ops.flockrl.pair_pass``, with its shapes registered, so a ``torch.compile``'d step calls it
too. Where no compiler is found or the build fails, :func:`load` warns once and the torch path,
the reference, does the work.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import warnings
from pathlib import Path

import torch
from torch import Tensor

from flockrl.errors import BadInput
from flockrl.sim.flocking import FlockTerms

SOURCE = Path(__file__).with_name("pair_kernel.cpp")
#: The dtypes the kernel computes in; others take the torch path.
DTYPES = (torch.float32, torch.float64)

_loaded: bool | None = None  # None: not tried yet in this process
_failure = ""  # why it could not be built, once tried


def _build() -> None:
    """Build (or find built) and load the op. The build directory is named by the source's hash,
    so checkouts of the same source share one build and a changed source gets its own."""
    from torch.utils import cpp_extension

    compiler = os.environ.get("CXX", "c++")  # what cpp_extension compiles with; asked here, for a one-line answer
    if shutil.which(compiler) is None:
        raise FileNotFoundError(f"no C++ compiler {compiler!r} on PATH")
    if not cpp_extension.is_ninja_available():
        raise FileNotFoundError("no ninja on PATH")
    code = SOURCE.read_bytes()
    name = "flockrl_pair_kernel_" + hashlib.sha256(code).hexdigest()[:12]
    directory = Path(cpp_extension._get_build_directory(name, verbose=False))
    source = directory / SOURCE.name
    if not source.exists():  # one path for every checkout: ninja then sees the same build
        partial = directory / f".{SOURCE.name}.{os.getpid()}"
        partial.write_bytes(code)
        os.replace(partial, source)
    cpp_extension.load(
        name,
        [str(source)],
        extra_cflags=["-O3", "-fopenmp"],
        extra_ldflags=["-fopenmp"],
        build_directory=str(directory),
        is_python_module=False,
        verbose=False,
    )
    torch.library.register_fake("flockrl::pair_pass", _shapes)


def _shapes(position, velocity, messages, radius, rho, u_max):
    """What the op returns, for torch.compile's tracing."""
    flocks, n = position.shape[:2]
    m = 0 if messages is None else messages.shape[2]
    each = [(flocks, n, 6), (flocks, n), (flocks, n, 2), (flocks, n, 2), (flocks, n, m)]
    return tuple(position.new_empty(shape) for shape in each)


def load(required: bool = False) -> bool:
    """Whether the kernel is usable in this process, building it the first time.

    Args:
        required (bool, optional): raise :class:`~flockrl.BadInput` where it cannot be built, instead of
            warning (once per process) and leaving the work to the torch path. Defaults to ``False``.

    Examples:
        >>> from flockrl.sim import pair_kernel
        >>> pair_kernel.load() in (True, False)
        True
    """
    global _loaded, _failure
    if _loaded is None:
        try:
            _build()
            _loaded = True
        except Exception as error:  # no compiler, no ninja, a failed build: the torch path does the work
            last = [line for line in str(error).splitlines() if line.strip()][-1:]
            _loaded, _failure = False, f"{type(error).__name__}: {last[0].strip() if last else ''}"
            if not required:
                warnings.warn(
                    f"flockrl: the pair kernel could not be built ({_failure}); using the torch path", stacklevel=2
                )
    if required and not _loaded:
        raise BadInput(f"pair_kernel='on' is not allowed here: the pair kernel could not be built ({_failure})")
    return _loaded


def takes(position: Tensor, velocity: Tensor, messages: Tensor | None) -> bool:
    """Whether the kernel can compute these inputs' terms: CPU tensors of one of :data:`DTYPES`, no gradient."""
    tensors = (position, velocity) if messages is None else (position, velocity, messages)
    return all(t.device.type == "cpu" and t.dtype == position.dtype and not t.requires_grad for t in tensors) and (
        position.dtype in DTYPES
    )


def flock_terms(
    position: Tensor, velocity: Tensor, radius: float, rho: float, u_max: float, messages: Tensor | None = None
) -> FlockTerms:
    """:func:`flockrl.sim.flocking.flock_terms` of the dense pairs and the ideal channel, by the kernel.

    Args:
        position (Tensor): the agents' positions, ``[..., N, 2]``.
        velocity (Tensor): their velocities, ``[..., N, 2]``.
        radius (float): R, the communication radius.
        rho (float): the potential's cut-off.
        u_max (float): the experts' saturation, per axis.
        messages (Tensor, optional): what each agent sends its neighbours, ``[..., N, F]``. Defaults to
            ``None``: ``received`` is None.

    Examples:
        >>> import torch
        >>> from flockrl.sim import pair_kernel
        >>> from flockrl.sim.flocking import flock_terms
        >>> from flockrl.sim.neighbours import DensePairs
        >>> position, velocity = torch.rand(3, 10, 2), torch.randn(3, 10, 2)
        >>> if pair_kernel.load():
        ...     fused = pair_kernel.flock_terms(position, velocity, 0.5, 0.5, 100.0)
        ...     reference = flock_terms(DensePairs(position, 0.5), velocity, 0.5, 0.5, 100.0)
        ...     assert torch.allclose(fused.local_action, reference.local_action, rtol=1e-4, atol=1e-4)
    """
    lead, n = position.shape[:-2], position.shape[-2]
    flat = None if messages is None else messages.reshape(-1, n, messages.shape[-1])
    features, degree, global_action, local_action, received = torch.ops.flockrl.pair_pass(
        position.reshape(-1, n, 2), velocity.reshape(-1, n, 2), flat, float(radius), float(rho), float(u_max)
    )
    return FlockTerms(
        features.reshape(*lead, n, 6),
        degree.reshape(*lead, n),
        global_action.reshape(*lead, n, 2),
        local_action.reshape(*lead, n, 2),
        None if messages is None else received.reshape(*lead, n, messages.shape[-1]),
    )
