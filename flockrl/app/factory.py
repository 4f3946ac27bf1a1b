"""A run's parts, built from its config: the factory both apps start from (in the manner of
BenchMARL's ``Experiment._setup``).

:class:`Run` takes the typed config (:class:`~flockrl.app.config.AppConfig`, each value checked
when it was read), checks the machine (its device, the packages the options need), validates the
settings together (``AppConfig.validate``, which derives the sizes the run needs), sets up
torch's threads and seed and the scenarios, and then
builds, on request and without side effects beyond the objects themselves: the envs, the
policy, the learner, the collector, the archive and the experiment tracker. The apps
(:mod:`~flockrl.app.train_app`, :mod:`~flockrl.app.eval_app`) use these parts.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import sys
from pathlib import Path

from flockrl.app import machine, rundir
from flockrl.app.config import AppConfig
from flockrl.app.machine import threads
from flockrl.app.machine.compile_plan import CompilePlan
from flockrl.app.results import loggers
from flockrl.app.results.final_test import chained
from flockrl.archive.reader import archive_files
from flockrl.errors import BadInput
from flockrl.files import writable
from flockrl.keys import ACTION, HISTORY, Aggregation
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.experts import EXPERTS
from flockrl.learn.imitation import ImitationLearner, cosine_schedule
from flockrl.learn.imitation_loss import ImitationLoss
from flockrl.learn.mixture import BetaSchedule
from flockrl.learn.offline import OfflineCollector
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from flockrl.sim.scenario import Scenario, available_scenarios, load_scenario_class


class Run:
    """One flockrl-train or flockrl-eval run: ``cfg`` read into objects, writing into ``out``.

    ``asked`` are the policy keys the user set (``policy.K=3``), which a checkpoint must match;
    ``jobs``, the jobs a parallel launcher runs side by side; ``checkpoint``, flockrl-eval's
    checkpoint (its file and content, read already); ``app``: "train", "evaluate", "export" or "fly";
    ``hydras``: what Hydra wrote into ``out`` for the job (its config folder and log).
    """

    def __init__(
        self,
        cfg: AppConfig,
        out: Path,
        asked: frozenset[str] = frozenset(),
        jobs: int | None = None,
        checkpoint: tuple[Path, dict] | None = None,
        app: str | None = None,
        hydras: set[str] | None = None,
    ):
        machine.check(cfg)
        self.derived = cfg.validate(app)
        for said in self.derived.warnings:  # one line each, before any work
            print(f"flockrl: warning: {said}", file=sys.stderr)
        self.cfg, self.out, self.asked, self.checkpoint, self.hydras = cfg, out, asked, checkpoint, hydras
        machine.setup(cfg, jobs)
        self.scenario = scenario_of(cfg.scenario)
        self.test_scenario = scenario_of(self.derived.test_scenario)
        self.expert_cls = EXPERTS[cfg.expert.name]
        if cfg.record.enabled and cfg.record.path:  # where the archive goes, before any work
            writable(cfg.record.path, "record.path")
        self.compile_plan = CompilePlan(cfg.env.compile, out)

    # -------------------------------------------------------------------------- envs
    def env(
        self,
        num_envs: int,
        aggregation: Aggregation,
        *,
        flock_steps: int,
        role: str = "training",
        seed: int | None = None,
        test: bool = False,
        reward: str = "flock",
        compile_here: bool = True,
    ) -> FlockingEnv:
        """A FlockingEnv of the (test) scenario for a controller observing ``aggregation``, the run's
        ``role`` env ("training", the default; "quick evaluation", ...), compiled where the compile plan says that
        pays for the ``flock_steps`` (flocks x steps) it runs in the whole run (``env.compile``;
        ``compile_here=False``: decided for remote workers, left eager); ``reward``: the flock's for
        every agent, or each agent's own share (PPO's ``algorithm.reward``)."""
        env = FlockingEnv(
            self.test_scenario if test else self.scenario,
            num_envs=num_envs,
            aggregation=aggregation,
            neighbours=self.cfg.env.neighbours,
            pair_kernel=self.cfg.env.pair_kernel,
            comms=self.cfg.comms,
            device=self.cfg.device,
            seed=self.cfg.seed if seed is None else seed,
            reward=reward,
        )
        return self.compile_plan.apply(env, role, flock_steps, compile_here=compile_here)

    def worker_env(
        self, num_envs: int, aggregation: Aggregation, worker: int, compile_here: bool = True
    ) -> FlockingEnv:
        """The env of one remote collector worker (picklable through functools.partial)."""
        flock_steps = self.cfg.trainer.episodes * self.scenario.config.max_steps // self.cfg.collector.num_workers
        seed = self.cfg.seed + 1000 * (worker + 1)
        return self.env(
            num_envs, aggregation, role="training", flock_steps=flock_steps, seed=seed, compile_here=compile_here
        )

    # ---------------------------------------------------------------------- policies
    def gnn(self) -> AggregationGNN:
        p = self.cfg.policy  # a GNN: AppConfig.validate refuses anything else to train
        gnn = AggregationGNN(K=p.K, hidden=p.hidden, activation=p.activation, shift=p.shift, input_norm=p.input_norm)
        return gnn.to(self.cfg.device)

    def learner(self, policy: AggregationGNN) -> ImitationLearner:
        t = self.cfg.trainer
        limit = self.scenario.action_limit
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
            loss=ImitationLoss(t.loss, t.huber_delta, bounds=(-limit, limit) if t.clip_prediction else None),
            lr_schedule=(
                cosine_schedule(self.derived.total_updates, t.lr_final / t.lr) if t.lr_schedule == "cosine" else None
            ),
            hook=threads.apply,  # the machine's load may change while it updates
        )

    def ppo(self):
        """algorithm=mappo|ippo: the PPO learner (flockrl.learn.ppo) around a new GNN of ``policy=gnn``'s
        architecture writing the actor's mean, with the critic ``algorithm.critic`` names."""
        from flockrl.learn.ppo import LOC, PPOLearner, make_critic

        p, a = self.cfg.policy, self.cfg.algorithm
        if p.name != "gnn":
            raise BadInput(f"policy={p.name} has nothing to train: use policy=gnn")
        gnn = AggregationGNN(
            K=p.K, hidden=p.hidden, activation=p.activation, shift=p.shift, input_norm=p.input_norm, out_key=LOC
        ).to(self.cfg.device)
        critic = make_critic(
            p.K,
            self.scenario.config.n_agents,
            critic=a.critic,
            centralised=a.centralised,
            hidden=list(a.critic_hidden),
            activation=a.critic_activation,
        ).to(self.cfg.device)
        return PPOLearner(
            gnn,
            critic,
            action_unit=a.action_unit,
            init_sigma=a.init_sigma,
            gamma=a.gamma,
            lmbda=a.lmbda,
            clip_epsilon=a.clip_epsilon,
            entropy_coeff=a.entropy_coeff,
            epochs=a.epochs,
            minibatch_frames=a.minibatch_frames,
            lr=a.lr,
            max_grad_norm=a.max_grad_norm,
            seed=self.cfg.seed,
        )

    def policy_collector(self, learner):
        """algorithm=mappo|ippo: ``collector.num_envs`` flocks of whole episodes per round, sampled
        from the learner's actor, each agent rewarded as ``algorithm.reward`` says."""
        from flockrl.learn.onpolicy import PolicyCollector

        c, steps, episodes = self.cfg.collector, self.scenario.config.max_steps, self.cfg.trainer.episodes
        env = self.env(
            c.num_envs,
            learner.gnn.aggregation,
            role="training",
            flock_steps=episodes * steps,
            reward=self.cfg.algorithm.reward,
        )
        return PolicyCollector(env, learner.actor, steps=steps, total_episodes=episodes)

    def collector(self, policy: AggregationGNN, archive, view=None) -> DAggerCollector | OfflineCollector:
        """Where the training data comes from: DAgger rounds (recorded into ``archive``, shown on
        the live ``view``) or an archive."""
        c = self.cfg.collector
        if c.name == "offline":
            archive_files(self.cfg.archive, "archive")  # named as the command line names it
            return OfflineCollector(
                self.cfg.archive,
                aggregation=policy.aggregation,
                label_key=self.expert_cls.label_key,
                epochs=c.epochs,
                sources=None if c.sources is None else list(c.sources),
            )
        aggregation, steps, episodes = policy.aggregation, self.scenario.config.max_steps, self.cfg.trainer.episodes
        recorder = None
        if archive is not None:
            from flockrl.archive import Recorder

            recorder = Recorder(
                archive,
                self.scenario,
                source="dagger",
                policy=f"mixture:{self.cfg.expert.name}+gnn",
                label_key=self.expert_cls.label_key,
                aggregation=aggregation,
                episode_steps=steps,
            )
        if c.backend == "direct":
            env = self.env(c.num_envs, aggregation, role="training", flock_steps=episodes * steps)
        else:  # decided here, where the run's manifest is written; the workers (given this Run) take it
            self.worker_env(c.num_envs, aggregation, 0, compile_here=False).close()
            env = functools.partial(self.worker_env, c.num_envs, aggregation)
        return DAggerCollector(
            env,
            self.expert_cls(),
            policy,
            episode_length=steps,
            schedule=BetaSchedule(c.beta_start, c.beta_decay, c.beta_min),
            total_episodes=episodes,
            action_key=ACTION,
            seed=self.cfg.seed,
            postproc=chained(recorder, view),
            backend=c.backend,
            num_workers=c.num_workers,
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
        base = Path(rec.path) if rec.path else self.out / rundir.ARCHIVE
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

    # ---------------------------------------------------------------------- watching
    @contextlib.contextmanager
    def viewer(self, live: bool = False):
        """The live view (``viewer=foxglove``, or ``live``: foxglove-sdk's WebSocket server at
        ``viewer.host``/``viewer.port``), closed however the run ends; None with viewer=none."""
        v = self.cfg.viewer
        if v.name != "foxglove" and not live:
            yield None
            return
        from flockrl.flight.live import LiveView  # foxglove-sdk: the [fly] extra (machine.setup checked it)

        with LiveView(self.test_scenario.config.radius, host=v.host, port=v.port, max_hz=v.max_hz) as view:
            print(f"viewer: ws://{v.host}:{view.port} (in Foxglove: Open connection)")
            yield view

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


def scenario_of(config) -> Scenario:
    """The scenario plugin of a scenario config."""
    if config.name not in available_scenarios() or type(config) is not load_scenario_class(config.name).Config:
        raise BadInput(
            f"scenario.name={config.name!r} is not allowed: expected the chosen scenario's own name (choose "
            f"another scenario with scenario={config.name})"
        )
    return load_scenario_class(config.name)(config)
