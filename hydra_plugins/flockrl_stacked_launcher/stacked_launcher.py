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
command runs again. ``group_size`` splits a large group.

Groups run one after another in this process, or each as one job of a submitit executor
(``submitit``: a Slurm job per group, or submitit's local executor), as Hydra's submitit launcher
runs each job: a sweep too big for one machine runs on a cluster as stacked groups. Under Slurm a
group that is preempted or runs out of time is requeued (submitit's checkpoint protocol) and
continues from its members' checkpoints.

Hydra imports every module of ``hydra_plugins`` when it starts (``--help`` too): this one imports
neither torch nor flockrl's engine until it launches.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, configure_log, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict

log = logging.getLogger(__name__)

#: The keys whose values may differ within a group. The seed, step sizes and beta schedule change
#: neither the flocks' steps nor the updates' shapes: members collect and learn in one call. The
#: initial velocities are read at resets only (the built-in scenarios' ``reset_only``): their
#: members collect together. Members of other hidden layers collect together and update apart.
STACKABLE = (
    "seed",
    "trainer.lr",
    "trainer.lr_final",
    "collector.beta_start",
    "collector.beta_decay",
    "collector.beta_min",
    "scenario.v_init",
    "scenario.v_bias",
    "policy.hidden",
)


#: submitit's executors a group may run on.
CLUSTERS = ("slurm", "local")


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


def settings(stack, group_size, submitit) -> tuple[list[str], int | None, dict | None]:
    """The launcher's settings, checked: ``stack`` (one key or a list, among :data:`STACKABLE`),
    ``group_size`` (a count or None) and ``submitit`` (None, or executor settings with a ``cluster``)."""
    from flockrl import rules
    from flockrl.errors import BadInput

    given = stack
    stack = [stack] if isinstance(stack, str) else list(stack) if isinstance(stack, Sequence) else None
    if not stack or any(key not in STACKABLE for key in stack):
        raise BadInput(
            f"hydra.launcher.stack={given!r} is not allowed: expected a list of keys among {list(STACKABLE)} "
            "(members of a group must step the same flocks and make updates of the same shapes)"
        )
    rules.COUNT.or_none("no limit")("hydra.launcher.group_size", group_size)
    if OmegaConf.is_config(submitit):
        submitit = OmegaConf.to_container(submitit, resolve=True)
    if submitit is not None and (not isinstance(submitit, dict) or submitit.get("cluster") not in CLUSTERS):
        raise BadInput(
            f"hydra.launcher.submitit={submitit!r} is not allowed: expected null (the groups run here) or a "
            f"dict of submitit executor settings with cluster one of {list(CLUSTERS)}"
        )
    return stack, group_size, submitit


class StackedLauncher(Launcher):
    """A Hydra launcher that trains a flockrl-train sweep's jobs that differ only in ``stack`` as one job.

    Args:
        stack (list of str, optional): the keys members of a group may differ in, among :data:`STACKABLE`.
            Defaults to ``["seed"]``.
        group_size (int, optional): at most this many jobs per group. Defaults to ``None``: every job that
            stacks.
        submitit (dict, optional): run each group as one job of a submitit executor: ``cluster`` (``slurm`` or
            ``local``), ``folder`` (its logs; default ``<sweep dir>/.submitit/%j``) and the executor's
            parameters (``timeout_min``, ``cpus_per_task``, ``mem_gb``, ``slurm_partition``, ...). Defaults to
            ``None``: the groups run in this process, one after another.

    Examples:
        >>> from hydra_plugins.flockrl_stacked_launcher.stacked_launcher import groups
        >>> groups([["seed=0", "policy.K=3"], ["seed=1", "policy.K=3"], ["seed=0", "policy.K=4"]], ["seed"], None)
        [[0, 1], [2]]
    """

    def __init__(
        self, stack: Sequence[str] = ("seed",), group_size: int | None = None, submitit: dict | None = None
    ) -> None:
        from flockrl.app import cli

        with cli.said_as_errors():  # a bad setting ends the app in one line, as any bad option does
            self.stack, self.group_size, self.submitit = settings(stack, group_size, submitit)
        self.config: DictConfig | None = None
        self.hydra_context: HydraContext | None = None
        self.task_function: TaskFunction | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        from flockrl.app import cli
        from flockrl.errors import BadInput

        setup_globals()
        assert self.config is not None and self.hydra_context is not None
        job_name = str(self.config.hydra.job.name)
        if job_name != "flockrl-train":
            with cli.said_as_errors():
                raise BadInput(f"hydra/launcher=stacked runs flockrl-train sweeps, not {job_name}'s")
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        found = groups(job_overrides, self.stack, self.group_size)
        log.info(f"Launching {len(job_overrides)} jobs as {len(found)} stacked groups")
        work = [
            ([initial_job_idx + k for k in group], [list(job_overrides[k]) for k in group], Singleton.get_state())
            for group in found
        ]
        if self.submitit is None:
            done = [self(*args) for args in work]
        else:
            import submitit

            params = dict(self.submitit)
            executor = submitit.AutoExecutor(
                folder=params.pop("folder", str(sweep_dir / ".submitit" / "%j")), cluster=params.pop("cluster")
            )
            executor.update_parameters(**params)
            done = [job.results()[0] for job in executor.map_array(self, *zip(*work))]
        returns: list[JobReturn] = [None] * len(job_overrides)
        for group, group_returns in zip(found, done):
            for k, ret in zip(group, group_returns):
                returns[k] = ret
        return returns

    def __call__(self, numbers: list[int], overrides: list[list[str]], singletons: dict) -> list[JobReturn]:
        """Jobs ``numbers`` of the sweep, with their ``overrides``, trained together; their returns.
        ``singletons``: Hydra's state (its config store) where the group runs in another process."""
        from flockrl.app import cli, train_app

        Singleton.set_state(singletons)
        setup_globals()
        prepared = [self._prepare(number, job) for number, job in zip(numbers, overrides)]
        with cli.said_as_errors():
            summaries = train_app.train_together([ret.return_value for ret in prepared])
        for ret, summary in zip(prepared, summaries):
            ret.return_value = summary
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        return prepared

    def checkpoint(self, *args, **kwargs):
        """submitit's requeue of a preempted or timed-out group: the same call again, which continues
        each member from its checkpoint."""
        import submitit

        return submitit.helpers.DelayedSubmission(self, *args, **kwargs)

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
