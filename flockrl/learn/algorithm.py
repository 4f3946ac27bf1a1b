"""A learning method as flockrl-train's one round loop drives it, in the shape of BenchMARL's
``Algorithm``: the loop asks the algorithm for its data source (:attr:`Algorithm.collector`),
hands it each batch (:meth:`Algorithm.learn`) and writes the figures it returns as the round's
line of ``metrics.jsonl``; it evaluates and checkpoints :meth:`Algorithm.controller`, and saves
and restores :meth:`Algorithm.state_dict` for an exact resume. The loop knows nothing else of
the algorithm: DAgger (:class:`~flockrl.learn.dagger.DAgger`, from flocks or an archive) and PPO
(:class:`~flockrl.learn.ppo_algorithm.PPO`, ``ippo`` and ``mappo``) are implementations, and so is an
installed plugin (:mod:`flockrl.learn.algorithms`).
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn


class Algorithm(ABC):
    """What flockrl-train's round loop needs of a learning method: its data, one step per batch, its controller.

    A subclass sets :attr:`collector` (an iterable of batches, a TorchRL collector: it counts
    ``episodes``, knows ``total_episodes`` or None, has ``state_dict``, ``load_state_dict`` and
    ``shutdown``), and implements :meth:`learn`, :meth:`controller`, :meth:`state_dict` and
    :meth:`load_state_dict`. flockrl-train builds it with :meth:`from_run`; the library's users
    may build it directly and drive it with their own loop.

    Args:
        collector (iterable): where the batches come from.
        lr (float, optional): the step size, named with :attr:`lr_option` where a loss diverges. Defaults to
            ``nan``: none said.

    Examples:
        >>> import torch
        >>> from flockrl.learn.algorithm import Algorithm
        >>> class Idle(Algorithm):  # learns nothing: the smallest algorithm the loop can drive
        ...     def learn(self, batch):
        ...         return {"loss": 0.0, "train_cost": float(batch.sum())}
        ...     def controller(self):
        ...         return torch.nn.Identity()
        ...     def state_dict(self):
        ...         return {}
        ...     def load_state_dict(self, state, policy):
        ...         pass
        >>> idle = Idle(collector=[torch.ones(3)])
        >>> [idle.learn(batch) for batch in idle.collector]
        [{'loss': 0.0, 'train_cost': 3.0}]
    """

    #: The option of this algorithm's step size: a loss that diverges names it (with its value, :attr:`lr`).
    lr_option: ClassVar[str] = "algorithm.lr"
    #: Whether the archive records the training's batches (DAgger's carry the expert's label): if not,
    #: the archive holds the final test only, numbered after the training's episodes.
    records_training: ClassVar[bool] = False
    #: The figures of :meth:`learn` the progress bar shows beside the quick evaluation's cost.
    progress: ClassVar[tuple[str, ...]] = ("loss", "train_cost")
    #: What a diverged loss's message adds to "try a smaller step size".
    diverged_hint: ClassVar[str] = ""

    def __init__(self, collector, lr: float = float("nan")):
        self.collector, self.lr = collector, lr
        #: The steps the last :meth:`learn` added to the algorithm's replay buffer (None: it keeps none);
        #: flockrl-train writes them beside the checkpoint, and :meth:`replay` takes them back on resume.
        self.stored: TensorDictBase | None = None
        #: Torch's global random stream as this algorithm's own job has it, where it trains beside others
        #: in one process (a stacked group's member); None: the process's. See :meth:`own_stream`.
        self.stream: torch.Tensor | None = None

    @contextlib.contextmanager
    def own_stream(self) -> Iterator[None]:
        """Torch's global random stream is :attr:`stream` within (where there is one): what this
        algorithm draws from it (an actor's samples, say) is what it draws in its own job."""
        if self.stream is None:
            yield
            return
        outer = torch.get_rng_state()
        torch.set_rng_state(self.stream)
        try:
            yield
        finally:
            self.stream = torch.get_rng_state()
            torch.set_rng_state(outer)

    @classmethod
    def from_run(cls, run, archive, view) -> Algorithm:
        """The algorithm of a flockrl-train ``run`` (a :class:`flockrl.app.factory.Run`: its config
        and the parts it builds), recording into ``archive`` and showing on ``view`` (each may be None)."""
        raise NotImplementedError(f"{cls.__name__} cannot be built by flockrl-train: it has no from_run")

    @abstractmethod
    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        """Learn from one batch of :attr:`collector`; returns the round's figures, ``"loss"`` among them."""

    @classmethod
    def learn_together(cls, algorithms: list[Algorithm], batches: list[TensorDictBase]) -> list[dict[str, float]]:
        """Each of ``algorithms`` (runs of one group: alike but for their seeds) learns from its batch,
        within its own stream (:meth:`own_stream`); their figures. An algorithm that can do the work of
        several in one call (DAgger's updates) overrides this; each one's result must be what
        :meth:`learn` gives it alone."""
        figures = []
        for algorithm, batch in zip(algorithms, batches):
            with algorithm.own_stream():
                figures.append(algorithm.learn(batch))
        return figures

    @abstractmethod
    def controller(self) -> nn.Module:
        """The deterministic policy that is evaluated, checkpointed and flown."""

    @abstractmethod
    def state_dict(self) -> dict:
        """Everything but the controller's weights and the collector that an exact resume needs."""

    @abstractmethod
    def load_state_dict(self, state: dict, policy: dict) -> None:
        """Continue from ``state`` (a :meth:`state_dict`) and ``policy`` (the controller's checkpointed
        ``state_dict``; an algorithm whose controller is derived from its own state ignores it)."""

    def replay(self, steps: TensorDictBase) -> None:
        """Put ``steps`` (what earlier rounds :attr:`stored`) back into the replay buffer, on resume."""
        raise NotImplementedError(f"{type(self).__name__} keeps no replay buffer")
