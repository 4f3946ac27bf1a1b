"""A run's config, read once, as the objects a run is made of (in the manner of BenchMARL's
``hydra_config.py``): the scenario and radio, and factories for the env, the policies, the
learner, the collector, the archive and the evaluation.

:class:`Run` takes the typed config (``flockrl.app.config.AppConfig``, every value validated when
it was read); :func:`flockrl.app.train_app.train` and :func:`evaluate_checkpoint` use it.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import importlib.util
import json
import logging
import multiprocessing
import sys
from pathlib import Path

import torch

from flockrl.app import checkpoint, loggers, protocol, results, rundir
from flockrl.app import threads as thread_policy
from flockrl.app.config import AppConfig
from flockrl.app.memory import check_run
from flockrl.errors import BadInput, require
from flockrl.keys import ACTION, HISTORY, Aggregation
from flockrl.learn.dagger import BetaSchedule, DAggerCollector
from flockrl.learn.evaluate import evaluate, evaluate_controller
from flockrl.learn.experts import EXPERTS, Expert
from flockrl.learn.imitation import ImitationLearner, ImitationLoss, cosine_schedule
from flockrl.learn.offline import OfflineCollector
from flockrl.learn.policy import ACTIVATIONS, INPUT_NORMS, AggregationGNN
from flockrl.sim.comms import bytes_per_packet
from flockrl.sim.env import FlockingEnv
from flockrl.sim.scenario import Scenario, available_scenarios, load_scenario_class

#: Flock-steps (flocks x steps) an env must run for compiling its transition (``env.compile``)
#: to pay: at N = 100 the transition runs about 4x faster compiled, and its one-off compilation
#: costs 3-7 s per shape with a warm inductor cache, 15-50 s without (measured on a shared 2-core
#: machine). Below, the env stays eager (``make demo``: 20,000 collected, 12,000 evaluated).
COMPILE_PAYS_AFTER = 100_000


class Run:
    """One flockrl-train or flockrl-eval run: ``cfg`` read into objects, writing into ``out``.

    ``asked`` are the policy keys the user set (``policy.K=3``), which a checkpoint must match.
    """

    def __init__(
        self,
        cfg: AppConfig,
        out: Path,
        asked: frozenset[str] = frozenset(),
        jobs: int | None = None,
        checkpoint: tuple[Path, dict] | None = None,
    ):
        self.cfg, self.out, self.asked = cfg, out, asked
        self.checkpoint = checkpoint  # flockrl-eval's: the file and its content, already read
        check_device(cfg.device)
        configure_torch(cfg, jobs)
        self.scenario = self._scenario(cfg.scenario)
        self.test_scenario = self._scenario(self._test_config())
        self.comms = cfg.comms if cfg.comms.faulty else None  # None is exactly the ideal channel, and cheaper
        self.expert_cls = EXPERTS[cfg.expert.name] if cfg.expert.name in EXPERTS else None
        require(self.expert_cls is not None, "expert.name", cfg.expert.name, f"one of {sorted(EXPERTS)}")
        self._check()

    def _check(self) -> None:
        """What a value means next to the others' (each was checked alone when the config was read)."""
        cfg, s = self.cfg, self.scenario.config
        p = cfg.policy
        if p.name == "gnn":
            require(p.activation in ACTIVATIONS, "policy.activation", p.activation, f"one of {sorted(ACTIVATIONS)}")
            require(p.input_norm in INPUT_NORMS, "policy.input_norm", p.input_norm, f"one of {INPUT_NORMS}")
        else:
            require(p.name in EXPERTS, "policy.name", p.name, f"gnn or an expert of {sorted(EXPERTS)}")
        for baseline in cfg.eval.baselines:
            require(baseline in EXPERTS, "eval.baselines", list(cfg.eval.baselines), f"experts from {sorted(EXPERTS)}")
        for config in (s, self.test_scenario.config):
            require(
                cfg.comms.failed_agents <= config.n_agents,
                "comms.failed_agents",
                cfg.comms.failed_agents,
                f"at most the flock's scenario.n_agents={config.n_agents}",
            )
        if cfg.comms.failed_agents:
            require(
                cfg.comms.fail_step < s.max_steps,
                "comms.fail_step",
                cfg.comms.fail_step,
                f"a step within the episodes of scenario.max_steps={s.max_steps}",
            )
        c = cfg.collector
        if c.name == "dagger":
            if c.backend == "ray" and importlib.util.find_spec("ray") is None:
                raise BadInput("collector.backend='ray' needs Ray, which is not installed: pip install 'flockrl[ray]'")
            if cfg.archive is not None:
                raise BadInput(f"archive={cfg.archive!r} is read by collector=offline only, not collector=dagger")

    @staticmethod
    def _scenario(config) -> Scenario:
        if isinstance(config, dict):  # a plugin that failed to import: loading it again gives its error
            load_scenario_class(config["name"])
        if config.name not in available_scenarios() or type(config) is not load_scenario_class(config.name).Config:
            raise BadInput(
                f"scenario.name={config.name!r} is not allowed: expected the chosen scenario's own name (choose "
                f"another scenario with scenario={config.name})"
            )
        return load_scenario_class(config.name)(config)

    def _test_config(self):
        """The scenario as tested: ``eval.scenario`` changes, and ``eval.steps`` as its episode length."""
        from omegaconf import OmegaConf
        from omegaconf.errors import OmegaConfBaseException

        changes = dict(self.cfg.eval.scenario)
        fields = {f.name for f in dataclasses.fields(self.cfg.scenario)} - {"name"}
        unknown = sorted(set(changes) - fields)
        if unknown:
            key = unknown[0]
            raise BadInput(
                f"eval.scenario.{key}={changes[key]!r} is not allowed: the scenario has no parameter {key}; its "
                f"parameters are {sorted(fields)}"
            )
        steps = self.cfg.eval.steps
        if steps is not None:
            if "max_steps" in changes:
                raise BadInput("eval.steps and eval.scenario.max_steps both set the test episodes' length: give one")
            changes["max_steps"] = steps
        config = OmegaConf.structured(self.cfg.scenario)
        for key, value in changes.items():
            try:
                config = OmegaConf.merge(config, {key: value})
            except OmegaConfBaseException as err:
                reason = str(err).splitlines()[0]
                raise BadInput(f"eval.scenario.{key}={value!r} is not allowed: {reason}") from None
        try:
            return OmegaConf.to_object(config)
        except BadInput as err:  # the scenario's own checks name scenario.<key>: here it is eval's
            message = str(err)
            raise BadInput("eval." + message if message.startswith("scenario.") else message) from None

    # -------------------------------------------------------------------------- envs
    def env(
        self,
        num_envs: int,
        aggregation: Aggregation,
        *,
        seed: int | None = None,
        test: bool = False,
        flock_steps: int | None = None,
    ) -> FlockingEnv:
        """A FlockingEnv of the (test) scenario for a controller observing ``aggregation``;
        ``flock_steps``: what it will run, compiled (``env.compile``) only where that pays."""
        env = FlockingEnv(
            self.test_scenario if test else self.scenario,
            num_envs=num_envs,
            aggregation=aggregation,
            neighbours=self.cfg.env.neighbours,
            compile=self.cfg.env.compile,
            comms=self.comms,
            device=self.cfg.device,
            seed=self.cfg.seed if seed is None else seed,
        )
        return env.eager() if flock_steps is not None and flock_steps < COMPILE_PAYS_AFTER else env

    def worker_env(self, num_envs: int, aggregation: Aggregation, worker: int) -> FlockingEnv:
        """The env of one remote collector worker (picklable through functools.partial)."""
        flock_steps = self.cfg.trainer.episodes * self.scenario.config.max_steps // self.cfg.collector.num_workers
        return self.env(num_envs, aggregation, seed=self.cfg.seed + 1000 * (worker + 1), flock_steps=flock_steps)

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
            loss=ImitationLoss(
                t.loss,
                t.huber_delta,
                bounds=(-self.scenario.action_limit, self.scenario.action_limit) if t.clip_prediction else None,
            ),
            lr_schedule=(
                cosine_schedule(t.episodes * t.updates_per_episode, t.lr_final / t.lr)
                if t.lr_schedule == "cosine"
                else None
            ),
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
        if episodes % per_round:
            raise BadInput(
                f"trainer.episodes={episodes} is not allowed: expected a multiple of the episodes per round, "
                f"{per_round} (collector.num_envs={c.num_envs}"
                + (f" x collector.num_workers={c.num_workers})" if remote else ")")
            )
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
            env = self.env(c.num_envs, aggregation, flock_steps=episodes * steps)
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
    def archive(self, aggregation: Aggregation, first_episode: int = 0, continuing: bool = False):
        """The run's archive (None with ``record.enabled=false``), completed however the run ends.

        ``continuing``: the run was stopped before and goes on; it records into a new segment
        beside the earlier ones, numbering episodes from ``first_episode`` on, and leaves out
        those an earlier segment holds already.
        """
        from flockrl.archive import ArchiveWriter  # the MCAP stack loads only when recording

        rec = self.cfg.record
        if not rec.enabled:
            yield None
            return
        base = Path(rec.path) if rec.path else self.out / "archive.mcap"
        if base.is_dir():
            raise BadInput(
                f"record.path={str(base)!r} is a directory: give the archive's file, e.g. {base}/archive.mcap"
            )
        path, held = rundir.archive_segment(base, continuing)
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
                first_episode=first_episode,
                held=held,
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

    @functools.cached_property
    def _config_dict(self) -> dict:
        from omegaconf import OmegaConf

        return OmegaConf.to_container(OmegaConf.structured(self.cfg), resolve=True)

    def config_dict(self) -> dict:
        """The resolved config as plain values (made once: every checkpoint stores it)."""
        return copy.deepcopy(self._config_dict)

    # -------------------------------------------------------------------- evaluation
    def evaluate(self, name: str, policy, archive=None) -> dict:
        """Evaluate ``policy`` and the baselines on the same test flocks; write results.json and
        plots, print the table. With an ``archive``, every test episode of every controller is
        recorded (source ``eval/<name>``)."""
        e = self.cfg.eval
        controllers = {name: policy}
        for baseline in e.baselines:
            if baseline != name:
                controllers[baseline] = EXPERTS[baseline]()
        steps = self.test_scenario.config.max_steps
        snapshot_steps = tuple(sorted({min(n, steps) for n in e.snapshot_steps}))  # beyond the end: the last step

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
            lambda aggregation: self.env(
                e.episodes, aggregation, seed=e.seed, test=True, flock_steps=e.episodes * steps * len(controllers)
            ),
            steps,
            e.seed,
            snapshot_steps,
            recorder if archive is not None else None,
        )
        for controller, outcome_of in outcome.items():
            self._check_costs(controller, outcome_of.costs)
        summary = results.summary(
            outcome,
            policy={"name": name, **policy.aggregation.as_dict()},
            packet=bytes_per_packet(policy.aggregation.K),
            validation=self.validate(name, policy) if e.validation_episodes else None,
            **self.protocol(),
        )
        results.write(self.out, summary)
        if e.plots:
            results.draw(self.out, outcome, summary, name)
        results.print_table(summary)
        return summary

    def validate(self, name: str, policy) -> dict:
        """The controller under test on the validation flocks (``eval.validation_episodes`` of
        ``eval.validation_seed``, the test's scenario): results.json's ``validation``."""
        e, steps = self.cfg.eval, self.test_scenario.config.max_steps
        flock_steps = e.validation_episodes * steps
        env = self.env(
            e.validation_episodes, policy.aggregation, seed=e.validation_seed, test=True, flock_steps=flock_steps
        )
        outcome = evaluate_controller(env, policy, steps, e.validation_seed, snapshot_steps=())
        self._check_costs(name, outcome.costs)
        result = outcome.summary()
        return {
            "episodes": e.validation_episodes,
            "seed": e.validation_seed,
            "steps": steps,
            "controllers": {name: {k: result[k] for k in ("cost_mean", "cost_std", "costs", "seconds")}},
        }

    def _check_costs(self, controller: str, costs: torch.Tensor) -> None:
        if not torch.isfinite(costs).all():
            s = self.test_scenario.config
            raise BadInput(
                f"the evaluation's cost of {controller} is not finite ({costs.tolist()[:4]}): the velocity variance "
                f"overflowed float32; lower scenario.v_init, scenario.u_max or scenario.dt (now dt={s.dt:g}, "
                f"u_max={s.u_max:g})"
            )

    def protocol(self) -> dict:
        """What the evaluation measures on, and what its controller was trained under: the
        ``scenario``, ``eval``, ``comms`` and ``training`` entries of results.json."""
        e, test = self.cfg.eval, self.test_scenario.config
        return {
            "scenario": dataclasses.asdict(test),
            "eval": {"episodes": e.episodes, "steps": test.max_steps, "seed": e.seed},
            "comms": dataclasses.asdict(self.cfg.comms),
            "training": self.training_protocol(),
        }

    def training_protocol(self) -> dict | None:
        """What the controller under test was trained under (results.json's ``training``): this
        run's own config, or the evaluated checkpoint's; None for an expert alone."""
        if self.checkpoint is not None:
            path, data = self.checkpoint
            return protocol.training(data["config"], str(path))
        if self.cfg.policy.name != "gnn":
            return None
        return protocol.training(self.config_dict(), str(self.out / checkpoint.NAME))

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
        path, data = self.checkpoint or (None, None)
        if data is None:
            path = checkpoint.resolve(self.cfg.checkpoint, p, self.asked)
            data = checkpoint.load(path)
        checkpoint.check_architecture(data["policy"]["arch"], p, path, self.asked)
        return "gnn", checkpoint.policy_from(data, path).to(self.cfg.device)


def evaluate_checkpoint(run: Run) -> dict:
    """flockrl-eval: the controller under test and the baselines on the same test flocks."""
    with rundir.lock(run.out), rundir.StopSignals():
        held = rundir.outputs(run.out)  # before this run's manifest: an interrupted evaluation's files
        if rundir.start_evaluation(run.out, run.config_dict()):
            print(f"flockrl: {run.out} holds this evaluation ({rundir.RESULTS}): nothing to do")
            return json.loads((run.out / rundir.RESULTS).read_text())
        name, policy = run.controller()
        if run.checkpoint is not None:
            print(f"flockrl: evaluating {run.checkpoint[0]} on {protocol.describe(run.protocol())}")
        check_run(run, "eval", policy.aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
        try:
            with run.archive(policy.aggregation, continuing=bool(held)) as archive, run.tracking() as tracker:
                summary = run.evaluate(name, policy, archive)
                loggers.log_evaluation(tracker, summary, step=0)
                return summary
        except rundir.Stop as stopped:
            print(f"flockrl: stopped by {stopped.args[0]}; run the same command again to evaluate", file=sys.stderr)
            raise SystemExit(128 + stopped.signum) from None


def check_device(name: str) -> None:
    """``device`` names a device this machine has."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        device = None
    require(
        device is not None and device.type in ("cpu", "cuda", "mps"), "device", name, "cpu, cuda or cuda:N (or mps)"
    )
    if device.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        allowed = f"cuda or cuda:0..cuda:{n - 1} (this machine has {n} CUDA devices)" if n else "cpu: no CUDA here"
        require(n > 0 and (device.index is None or device.index < n), "device", name, allowed)
    if device.type == "mps":
        require(torch.backends.mps.is_available(), "device", name, "cpu: no MPS here")


def configure_torch(cfg: AppConfig, jobs: int | None) -> None:
    """Threads (``threads``; by default :mod:`flockrl.app.threads`' policy, or cores / jobs under a
    parallel launcher), the seed, logging."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    threads = cfg.threads
    if threads is None and jobs:  # jobs run side by side under a parallel launcher: share the cores
        threads = max(1, thread_policy.cores() // jobs)
    thread_policy.configure(threads)
    torch.manual_seed(cfg.seed)


def ray_options(workers: int) -> dict:
    """Ray for the collector: a local instance sized to the workers unless one is running."""
    return {
        "ray_init_config": {"num_cpus": max(workers, 1), "include_dashboard": False},
        "remote_configs": {"num_cpus": 1, "num_gpus": 0, "memory": 2 * 1024**3},
    }
