"""A run's config, read once, as the objects a run is made of (in the manner of BenchMARL's
``hydra_config.py``): the scenario and radio, and factories for the env, the policies, the
learner, the collector, the archive and the evaluation.

:class:`Run` takes the typed config (``flockrl.config.AppConfig``, every value validated when
it was read); :func:`flockrl.training.train` and :func:`evaluate_checkpoint` use it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import multiprocessing
import os
from pathlib import Path

import torch

from flockrl import checkpoint, loggers, results
from flockrl.comms import bytes_per_packet
from flockrl.config import AppConfig
from flockrl.dagger import BetaSchedule, DAggerCollector
from flockrl.env import FlockingEnv
from flockrl.errors import BadInput, require
from flockrl.evaluate import evaluate
from flockrl.experts import EXPERTS, Expert
from flockrl.imitation import ImitationLearner
from flockrl.keys import ACTION, HISTORY, Aggregation
from flockrl.memory import check_run
from flockrl.offline import OfflineCollector
from flockrl.policy import AggregationGNN
from flockrl.scenario import Scenario, load_scenario_class

#: Flock-steps of DAgger collection (episodes x steps) from which compiling the env's transition
#: (``env.compile``) pays: at N = 100 the transition runs about 4x faster compiled,
#: and its one-off compilation costs 3-7 s per shape with a warm inductor cache, 15-50 s without
#: (measured on a shared 2-core machine); below, the collection stays eager (``make demo``: 20,000).
COMPILE_PAYS_AFTER = 100_000


class Run:
    """One flockrl-train or flockrl-eval run: ``cfg`` read into objects, writing into ``out``.

    ``asked`` are the policy keys the user set (``policy.K=3``), which a checkpoint must match.
    """

    def __init__(self, cfg: AppConfig, out: Path, asked: frozenset[str] = frozenset(), jobs: int | None = None):
        self.cfg, self.out, self.asked = cfg, out, asked
        configure_torch(cfg, jobs)
        self.scenario = self._scenario(cfg.scenario)
        self.test_scenario = self._scenario(dataclasses.replace(cfg.scenario, **self._test_changes()))
        self.comms = cfg.comms if cfg.comms.faulty else None  # None is exactly the ideal channel, and cheaper
        self.expert_cls = EXPERTS[cfg.expert.name] if cfg.expert.name in EXPERTS else None
        require(self.expert_cls is not None, "expert", cfg.expert.name, f"one of {sorted(EXPERTS)}")

    @staticmethod
    def _scenario(config) -> Scenario:
        if isinstance(config, dict):  # a plugin that failed to import: loading it again gives its error
            load_scenario_class(config["name"])
        return load_scenario_class(config.name)(config)

    def _test_changes(self) -> dict:
        """The scenario as tested: ``eval.scenario`` changes, and ``eval.steps`` as its episode length."""
        changes = dict(self.cfg.eval.scenario)
        fields = {f.name for f in dataclasses.fields(self.cfg.scenario)} - {"name"}
        unknown = sorted(set(changes) - fields)
        if unknown:
            raise BadInput(f"eval.scenario has no parameter(s) {unknown}; the scenario's are {sorted(fields)}")
        steps = self.cfg.eval.steps
        require(steps is None or steps >= 1, "eval.steps", steps, "steps >= 1, or null for the episode length")
        return changes | ({"max_steps": steps} if steps is not None else {})

    # -------------------------------------------------------------------------- envs
    def env(self, num_envs: int, aggregation: Aggregation, *, seed: int | None = None, test: bool = False):
        """A FlockingEnv of the (test) scenario for a controller observing ``aggregation``."""
        return FlockingEnv(
            self.test_scenario if test else self.scenario,
            num_envs=num_envs,
            aggregation=aggregation,
            neighbours=self.cfg.env.neighbours,
            compile=self.cfg.env.compile,
            comms=self.comms,
            device=self.cfg.device,
            seed=self.cfg.seed if seed is None else seed,
        )

    def worker_env(self, num_envs: int, aggregation: Aggregation, worker: int) -> FlockingEnv:
        """The env of one remote collector worker (picklable through functools.partial)."""
        return self.env(num_envs, aggregation, seed=self.cfg.seed + 1000 * (worker + 1))

    # ---------------------------------------------------------------------- policies
    def gnn(self) -> AggregationGNN:
        p = self.cfg.policy
        if p.name != "gnn":
            raise BadInput(
                f"policy={p.name} has nothing to train: use policy=gnn, or flockrl-eval policy={p.name} to evaluate it"
            )
        gnn = AggregationGNN(K=p.K, hidden=p.hidden, activation=p.activation, shift=p.shift, input_norm=p.input_norm)
        return gnn.to(self.cfg.device)

    def learner(self, policy: AggregationGNN) -> ImitationLearner:
        t = self.cfg.trainer
        return ImitationLearner(
            policy,
            obs_key=HISTORY,
            label_key=self.expert_cls.label_key,
            action_key=ACTION,
            lr=t.lr,
            batch_size=t.batch_size,
            capacity=t.buffer_capacity,
            device=self.cfg.device,
            seed=self.cfg.seed,
        )

    def collector(self, policy: AggregationGNN, archive) -> DAggerCollector | OfflineCollector:
        """Where the training data comes from: DAgger rounds (recorded into ``archive``) or an archive."""
        c = self.cfg.collector
        if c.name == "offline":
            if self.cfg.archive is None:
                raise BadInput(
                    "collector=offline needs archive=PATH: an archive.mcap (or a folder of them) a run recorded"
                )
            return OfflineCollector(
                self.cfg.archive,
                aggregation=policy.aggregation,
                label_key=self.expert_cls.label_key,
                epochs=c.epochs,
                sources=None if c.sources is None else list(c.sources),
            )
        remote = c.backend != "direct"
        per_round = c.num_envs * (c.num_workers if remote else 1)
        episodes = self.cfg.trainer.episodes
        if c.num_envs < 1 or episodes < 1 or episodes % per_round:
            raise BadInput(
                f"trainer.episodes={episodes} must be a positive multiple of the episodes per round, "
                f"{per_round} (collector.num_envs={c.num_envs}"
                + (f" x collector.num_workers={c.num_workers})" if remote else ")")
            )
        if remote and self.cfg.trainer.resume:
            raise BadInput(f"trainer.resume continues a run of collector.backend=direct, not {c.backend}")
        if c.backend == "process":  # TorchRL's process collectors need spawned workers (joblib, CUDA)
            multiprocessing.set_start_method("spawn", force=True)
        aggregation = policy.aggregation
        recorder = None
        if archive is not None:
            recorder = archive.recorder(
                self.scenario,
                source="dagger",
                policy=f"mixture:{self.cfg.expert.name}+gnn",
                label_key=self.expert_cls.label_key,
                aggregation=aggregation,
                episode_steps=self.scenario.config.max_steps,
            )
        steps = self.scenario.config.max_steps
        if remote:
            env = functools.partial(self.worker_env, c.num_envs, aggregation)
        else:
            env = self.env(c.num_envs, aggregation)
            if episodes * steps < COMPILE_PAYS_AFTER:  # compile only where it pays
                env.eager()
        return DAggerCollector(
            env,
            self.expert_cls(),
            policy,
            episode_length=steps,
            schedule=BetaSchedule(c.beta_start, c.beta_decay, c.beta_min),
            total_episodes=episodes,
            action_key=ACTION,
            seed=self.cfg.seed,
            postproc=recorder,
            backend=c.backend,
            num_workers=c.num_workers,
            backend_options=ray_options(c.num_workers) if c.backend == "ray" else None,
        )

    # ----------------------------------------------------------------------- archive
    @contextlib.contextmanager
    def archive(self, aggregation: Aggregation):
        """The run's archive (None with ``record.enabled=false``), completed however the run ends."""
        from flockrl.archive import ArchiveWriter  # the MCAP stack loads only when recording

        rec = self.cfg.record
        if not rec.enabled:
            yield None
            return
        path = Path(rec.path) if rec.path else self.out / "archive.mcap"
        s = self.scenario.config
        metadata = {
            "scenario": s.name,
            "seed": self.cfg.seed,
            "n_agents": s.n_agents,
            "K": aggregation.K,
            "shift": aggregation.shift,
            "dt": s.dt,
            "radius": s.radius,
            "expert": self.cfg.expert.name,
            "policy": self.cfg.policy.name,
        }
        try:
            writer = ArchiveWriter(
                path,
                metadata=metadata,
                config_yaml=self.config_yaml(),
                topics=rec.topics,
                every=rec.every,
                view_hz=rec.view_hz,
            )
        except OSError as error:
            raise BadInput(
                f"cannot create the archive {path}: {error.strerror or error}; free some space, or set "
                "record.path=..., record=sweep (every 20th episode) or record=off"
            ) from error
        with writer:
            yield writer
        print(f"archive: {path}" + (f" (incomplete: {writer.failure})" if writer.failure else ""))

    # ---------------------------------------------------------------------- tracking
    def tracking(self):
        """The experiment tracker of ``logger=`` (a TorchRL logger; None with logger=none), as a
        context: it is closed however the run ends."""
        return loggers.tracker(self.cfg.logger, self.out, self.config_dict())

    def config_yaml(self) -> str:
        from omegaconf import OmegaConf

        return OmegaConf.to_yaml(OmegaConf.structured(self.cfg))

    def config_dict(self) -> dict:
        from omegaconf import OmegaConf

        return OmegaConf.to_container(OmegaConf.structured(self.cfg), resolve=True)

    # -------------------------------------------------------------------- evaluation
    def evaluate(self, name: str, policy, archive=None) -> dict:
        """Evaluate ``policy`` and the baselines on the same test flocks; write results.json and
        plots, print the table. With an ``archive``, every test episode of every controller is
        recorded (source ``eval/<name>``)."""
        e = self.cfg.eval
        controllers = {name: policy}
        for baseline in e.baselines:
            require(baseline in EXPERTS, "eval.baselines", baseline, f"experts from {sorted(EXPERTS)}")
            if baseline != name:
                controllers[baseline] = EXPERTS[baseline]()
        steps = self.test_scenario.config.max_steps

        def recorder(controller: str):
            aggregation = controllers[controller].aggregation
            return archive.recorder(
                self.test_scenario,
                source=f"eval/{controller}",
                policy=controller,
                label_key=self.expert_cls.label_key,
                aggregation=aggregation,
                episode_steps=steps,
                expert_acts=isinstance(controllers[controller], Expert),
            )

        outcome = evaluate(
            controllers,
            lambda aggregation: self.env(e.episodes, aggregation, seed=e.seed, test=True),
            steps,
            e.seed,
            tuple(e.snapshot_steps),
            recorder if archive is not None else None,
        )
        summary = results.summary(
            outcome,
            scenario=dataclasses.asdict(self.test_scenario.config),
            policy={"name": name, **policy.aggregation.as_dict()},
            evaluation={"episodes": e.episodes, "steps": steps, "seed": e.seed},
            comms=dataclasses.asdict(self.cfg.comms),
            packet=bytes_per_packet(policy.aggregation.K),
        )
        results.write(self.out, summary)
        if e.plots:
            results.draw(self.out, outcome, summary, name)
        results.print_table(summary)
        return summary

    def controller(self) -> tuple[str, object]:
        """flockrl-eval's controller under test: an expert, or the GNN of ``checkpoint``."""
        p = self.cfg.policy
        if p.name != "gnn":
            return p.name, EXPERTS[p.name]()
        if self.cfg.checkpoint is None:
            raise BadInput(
                "policy=gnn needs checkpoint=PATH (a checkpoint.pt written by flockrl-train), "
                "or evaluate an expert with policy=global_expert or policy=local_expert"
            )
        path = checkpoint.resolve(self.cfg.checkpoint, p, self.asked)
        data = checkpoint.load(path)
        checkpoint.check_architecture(data["policy"]["arch"], p, path, self.asked)
        return "gnn", checkpoint.policy_from(data, path).to(self.cfg.device)


def evaluate_checkpoint(run: Run) -> dict:
    """flockrl-eval: the controller under test and the baselines on the same test flocks."""
    name, policy = run.controller()
    check_run(run, "eval", policy.aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
    with run.archive(policy.aggregation) as archive, run.tracking() as tracker:
        summary = run.evaluate(name, policy, archive)
        loggers.log_evaluation(tracker, summary, step=0)
        return summary


def configure_torch(cfg: AppConfig, jobs: int | None) -> None:
    """Threads (``threads``; by default cores / jobs under a parallel launcher), the seed, logging."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    threads = cfg.threads
    require(threads is None or threads >= 1, "threads", threads, "an integer >= 1, or null for the default")
    if threads is None and jobs:  # jobs run side by side under a parallel launcher: share the cores
        threads = max(1, (os.cpu_count() or 1) // jobs)
    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)


def ray_options(workers: int) -> dict:
    """Ray for the collector: a local instance sized to the workers unless one is running."""
    return {
        "ray_init_config": {"num_cpus": max(workers, 1), "include_dashboard": False},
        "remote_configs": {"num_cpus": 1, "num_gpus": 0, "memory": 2 * 1024**3},
    }
