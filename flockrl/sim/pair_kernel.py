"""The dense pair pass of one step as one C++ kernel (``flockrl/kernels/pair_pass.cpp``), built at first use.

What :func:`flockrl.sim.flocking.flock_terms` computes from :class:`~flockrl.sim.neighbours.DensePairs`
for the ideal channel (features, degrees, both experts, the received messages) takes about a dozen
``[B, N, N]`` torch operations, each paying its own dispatch and a pass over memory. The kernel does
the same in one sweep over each flock's pairs, its rows split over torch's threads; its sums run in
another order, so it agrees with the torch path to float rounding, not bit for bit.

The kernel is one of flockrl's C++ ops (:mod:`flockrl.kernels`, built once per machine and source),
``torch.ops.flockrl.pair_pass``, with its shapes registered, so a ``torch.compile``'d step calls it
too. Where no compiler is found or the build fails, :func:`load` warns once and the torch path,
the reference, does the work.
"""

from __future__ import annotations

import torch
from torch import Tensor

from flockrl import kernels
from flockrl.errors import BadInput
from flockrl.sim.flocking import FlockTerms

#: The dtypes the kernel computes in; others take the torch path.
DTYPES = (torch.float32, torch.float64)


def load(required: bool = False) -> bool:
    """Whether the kernel is usable in this process, building flockrl's kernels the first time (:mod:`flockrl.kernels`).

    Args:
        required (bool, optional): raise :class:`~flockrl.BadInput` where it cannot be built, instead of
            the warning (once per process) and leaving the work to the torch path. Defaults to ``False``.

    Examples:
        >>> from flockrl.sim import pair_kernel
        >>> pair_kernel.load() in (True, False)
        True
    """
    if required and not kernels.load():
        raise BadInput(
            f"pair_kernel='on' is not allowed here: the pair kernel could not be built ({kernels.failure()})"
        )
    return kernels.load()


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
