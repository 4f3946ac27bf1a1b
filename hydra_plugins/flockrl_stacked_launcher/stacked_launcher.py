"""flockrl's stacked launcher, ``hydra/launcher=stacked``: the jobs of a flockrl-train sweep that
differ only in their seeds (or another key of ``stack``) train as one job.

    flockrl-train -m seed=0,1,2 hydra/launcher=stacked experiment=reference

The sweep's jobs are grouped by everything but the ``stack`` keys of their overrides; the jobs of a
group train side by side in this process (:func:`flockrl.app.train_app.train_together`): one batch
of flocks for all of them at each step, one call for all their updates. Every job still has its own
directory with the files a job of its own writes (Hydra's ``.hydra/``, run.json, metrics.jsonl,
checkpoint, results.json, archive), so flockrl-report, flockrl-eval, resume and the archive tools
see no difference; and each one's results are the ones it gets alone (its flocks, draws and
updates are its own). A group stopped by SIGTERM or a kill continues where it stood when the same
command runs again. Groups run one after another; ``group_size`` splits a large group.

Hydra imports every module of ``hydra_plugins`` when it starts (``--help`` too): this one imports
neither torch nor flockrl's engine until it launches.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from hydra.core.utils import JobReturn, configure_log, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, open_dict

log = logging.getLogger(__name__)

#: The keys whose values may differ within a group: they change neither the flocks' steps nor the
#: shapes of the updates, so members that differ in them still collect and learn in one call.
STACKABLE = (
    "seed",
    "trainer.lr",
    "trainer.lr_final",
    "collector.beta_start",
    "collector.beta_decay",
    "collector.beta_min",
)


def key_of(override: str) -> str:
    """The config key an override sets (``+seed=1`` and ``~seed`` both set ``seed``)."""
    return override.split("=", 1)[0].lstrip("+~")


def groups(job_overrides: Sequence[Sequence[str]], stack: Sequence[str], size: int | None) -> list[list[int]]:
    """The jobs (indices into ``job_overrides``) of each group: jobs whose overrides agree but for
    the ``stack`` keys, in sweep order, at most ``size`` to a group (None: no limit)."""
    found: dict[tuple[str, ...], list[int]] = {}
    for k, overrides in enumerate(job_overrides):
        found.setdefault(tuple(o for o in overrides if key_of(o) not in stack), []).append(k)
    limit = size or len(job_overrides) or 1
    return [jobs[i : i + limit] for jobs in found.values() for i in range(0, len(jobs), limit)]


class StackedLauncher(Launcher):
    """A Hydra launcher that trains a flockrl-train sweep's jobs that differ only in ``stack`` as one job.

    Args:
        stack (list of str, optional): the keys members of a group may differ in, among :data:`STACKABLE`.
            Defaults to ``["seed"]``.
        group_size (int, optional): at most this many jobs per group. Defaults to ``None``: every job that
            stacks.

    Examples:
        >>> from hydra_plugins.flockrl_stacked_launcher.stacked_launcher import groups
        >>> groups([["seed=0", "policy.K=3"], ["seed=1", "policy.K=3"], ["seed=0", "policy.K=4"]], ["seed"], None)
        [[0, 1], [2]]
    """

    def __init__(self, stack: Sequence[str] = ("seed",), group_size: int | None = None) -> None:
        from flockrl import rules
        from flockrl.errors import BadInput

        stack = list(stack)
        unknown = [key for key in stack if key not in STACKABLE]
        if unknown or not stack:
            raise BadInput(
                f"hydra.launcher.stack={stack!r} is not allowed: expected keys among {list(STACKABLE)} (members "
                "of a group must step the same flocks and make updates of the same shapes)"
            )
        rules.COUNT.or_none("no limit")("hydra.launcher.group_size", group_size)
        self.stack, self.group_size = stack, group_size
        self.config: DictConfig | None = None
        self.hydra_context: HydraContext | None = None
        self.task_function: TaskFunction | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        from flockrl.app import cli, train_app
        from flockrl.errors import BadInput

        setup_globals()
        assert self.config is not None and self.hydra_context is not None
        job_name = str(self.config.hydra.job.name)
        if job_name != "flockrl-train":
            with cli.said_as_errors():
                raise BadInput(f"hydra/launcher=stacked runs flockrl-train sweeps, not {job_name}'s")
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        Path(str(self.config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
        found = groups(job_overrides, self.stack, self.group_size)
        log.info(f"Launching {len(job_overrides)} jobs as {len(found)} stacked groups")
        returns: list[JobReturn] = [None] * len(job_overrides)
        for group in found:
            prepared = [self._prepare(initial_job_idx + k, job_overrides[k]) for k in group]
            runs = [ret.return_value for ret in prepared]
            with cli.said_as_errors():
                summaries = train_app.train_together(runs)
            for k, ret, summary in zip(group, prepared, summaries):
                ret.return_value = summary
                returns[k] = ret
            configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        return returns

    def _prepare(self, idx: int, overrides: Sequence[str]) -> JobReturn:
        """Job ``idx`` as Hydra starts it (its directory, ``.hydra/`` files, logging), up to its
        :class:`~flockrl.app.factory.Run`: what the group trains."""
        from flockrl.app import cli

        log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
        sweep_config = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
        with open_dict(sweep_config):
            sweep_config.hydra.job.id = idx
            sweep_config.hydra.job.num = idx

        def prepare(cfg: DictConfig):
            with cli.said_as_errors():
                return cli.make_run(cfg, "train")

        return run_job(
            hydra_context=self.hydra_context,
            task_function=prepare,
            config=sweep_config,
            job_dir_key="hydra.sweep.dir",
            job_subdir_key="hydra.sweep.subdir",
        )
