"""Every option of flockrl-train and flockrl-eval with values it must refuse and values it must
run with, the apps run in this process (a tiny job takes well under a second), and what counts
as a clear refusal. Used by tests/test_bad_input.py and benchmarks/bad_input_census.py.

A clear refusal is exit status 2 with no traceback and either one line ``flockrl: error: ...``
that names the option, or Hydra's own message for a wrong type or key (it names the key).
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass, field
from pathlib import Path

from tests.cli import run
from tests.tiny import tiny_preset

COUNTS = ["0", "-1", "-7", "1.5", "abc", "null", "true", "''"]  # for an integer >= 1
NATURALS = ["-1", "-7", "1.5", "abc", "null", "true"]  # for an integer >= 0
NON_FINITE = ["nan", "inf", "-inf"]
HAS_RAY = importlib.util.find_spec("ray") is not None
#: A tiny job: the tiny preset with a buffer of 10 steps and only the policy tested, nothing drawn or recorded.
TINY = tiny_preset(
    "trainer.batch_size=2",
    "trainer.buffer_capacity=10",
    "trainer.eval_every=1",
    "eval.baselines=[]",
    "eval.plots=false",
    "record.enabled=false",
)


def tiny(app: str, algorithm: str | None = None) -> list[str]:
    """The tiny job of ``app`` (training by ``algorithm``): TINY less what they do not read
    (flockrl-eval: the training's options; flockrl-export: the test flocks too; PPO: DAgger's learner)."""
    from flockrl.app.config.command_line import APP_NAMES, is_read

    task = next(t for t, name in APP_NAMES.items() if name == app)
    return [o for o in TINY if is_read(task, *o.split("=", 1), algorithm=algorithm)]


#: flockrl-eval's tiny job.
TINY_EVAL = tiny("flockrl-eval")
#: A trained GNN, for the apps that need one (flockrl-export, flockrl-fly).
GNN = f"checkpoint={Path(__file__).parent / 'data' / 'flight_gnn_k3.pt'}"


@dataclass
class Option:
    """An option, the values it must refuse and run with, and what else the run needs (``extra``)."""

    key: str
    invalid: list[str]
    valid: list[str]
    app: str = "flockrl-train"
    extra: list[str] = field(default_factory=list)
    names: tuple[str, ...] = ()  # what a refusal may name instead of ``key`` (a related option)

    def override(self, value: str) -> str:
        return f"{self.key}={value}"


def _scenario(name: str, key: str, invalid, valid) -> Option:
    return Option(f"scenario.{key}", invalid, valid, extra=[f"scenario={name}"] if name != "random_flock" else [])


POSITIVE = ["0", "-1", "-1e-3", *NON_FINITE, "abc", "1e30"]
SPEEDS = ["-1", *NON_FINITE, "1e30", "abc"]
OPTIONS = [
    # top level
    Option("seed", ["-1", "1.5", "abc", "null", str(2**63), str(2**70)], ["0", "7", str(2**40)]),
    Option("device", ["cuda", "cuda:3", "gpu", "''", "meta", "mps", "cpu:x"], ["cpu"]),
    Option("threads", ["0", "-1", "100000", "1.5", "abc"], ["1", "null"]),
    Option("archive", ["/tmp/flockrl-no-such.mcap", "''"], ["null"]),
    Option("checkpoint", ["x.pt", "''", "null"], [], names=("checkpoint",)),  # flockrl-train takes none
    # env
    Option("env.neighbours", ["gpu", "''", "1", "Dense"], ["auto", "dense", "cell_list"]),
    Option("env.compile", ["abc", "2", "null"], ["false"]),
    Option("env.pair_kernel", ["yes", "''", "1", "On", "null"], ["auto", "off"]),
    # trainer
    Option("trainer.episodes", COUNTS, ["1", "2"]),
    Option("trainer.lr", ["0", "-1", "1.5", "100", *NON_FINITE, "abc", "null"], ["1e-4", "0.01", "1"]),
    Option("trainer.updates_per_episode", COUNTS, ["1", "3"]),
    Option("trainer.batch_size", [*COUNTS, "11", "1000"], ["1", "10"], names=("trainer.buffer_capacity",)),
    Option("trainer.buffer_capacity", [*COUNTS, "1"], ["2", "100"], names=("trainer.batch_size",)),
    Option("trainer.eval_every", COUNTS, ["1", "100"]),
    Option("trainer.eval_episodes", COUNTS, ["1", "2"]),
    Option("trainer.checkpoint_every", COUNTS, ["1", "50"]),
    Option("trainer.resume", ["/tmp/flockrl-no-such-run", "''"], ["null"]),
    Option("trainer.loss", ["l1", "''", "MSE", "1", "null"], ["mse", "huber"]),
    Option("trainer.huber_delta", POSITIVE, ["0.5", "10"]),
    Option("trainer.clip_prediction", ["abc", "2", "null"], ["true", "false"]),
    Option("trainer.lr_schedule", ["linear", "''", "Cosine", "1", "null"], ["constant", "cosine"]),
    Option(
        "trainer.lr_final",
        ["-1", "0.1", *NON_FINITE, "abc", "null"],
        ["0", "1e-6"],
        extra=["trainer.lr_schedule=cosine"],
        names=("trainer.lr",),
    ),
    Option("trainer.lr_final", ["1e-6"], ["0"], names=("trainer.lr_schedule",)),  # the constant schedule's
    # eval
    Option("eval.episodes", COUNTS, ["1", "2"]),
    Option("eval.steps", ["0", "-1", "1.5", "abc", "''"], ["null", "1", "3"]),
    Option("eval.seed", ["-1", "1.5", "abc", "null", str(2**70)], ["0", "99"]),
    Option("eval.baselines", ["[foo]", "[local_expert,local_expert]", "local_expert", "[1]"], ["[]", "[local_expert]"]),
    # snapshot steps beyond the test episodes (4 steps here) show nothing: refused, not clamped
    Option(
        "eval.snapshot_steps",
        ["[-1]", "[abc]", "[1.5]", "3", "[100000]", "[0,300]", "[5]"],
        ["[]", "[0,2]", "[0,4]", "null"],
    ),
    Option("eval.snapshot_steps", ["[3]"], ["[2]"], extra=["eval.steps=2"]),
    Option("eval.plots", ["abc", "2", "null"], ["true", "false"]),
    Option("eval.validation_episodes", NATURALS, ["0", "1"]),
    Option(
        "eval.validation_seed",
        ["-1", "1.5", "abc", "null", str(2**70), "1234"],  # 1234: the test flocks' own seed
        ["0", "99"],
        extra=["eval.validation_episodes=1"],
    ),
    Option("+eval.scenario.v_init", ["-1", "abc", *NON_FINITE, "1e30"], ["0", "1.5"]),
    Option("+eval.scenario.n_agents", ["1", "0", "abc", "1.5"], ["6"]),
    Option("+eval.scenario.foo", ["1"], []),
    # record
    Option("record.enabled", ["abc", "2", "null"], ["true", "false"]),
    Option("record.every", COUNTS, ["1", "3"], extra=["record.enabled=true"]),
    Option("record.topics", ["view", "''", "1"], ["all", "training"], extra=["record.enabled=true"]),
    Option("record.view_hz", ["-1", *NON_FINITE, "abc"], ["0", "50"], extra=["record.enabled=true"]),
    Option("record.path", ["''", "x.txt", "/tmp"], ["null"], extra=["record.enabled=true"]),
    # collector=dagger
    Option("collector.num_envs", COUNTS, ["1"], names=("trainer.episodes",)),
    Option("collector.beta_start", ["-0.1", "1.5", *NON_FINITE, "abc"], ["1", "0.5"], names=("collector.beta_min",)),
    Option("collector.beta_decay", ["0", "-1", "1.5", *NON_FINITE, "abc"], ["1", "0.9"]),
    Option("collector.beta_min", ["-0.1", "1.5", *NON_FINITE, "abc"], ["0.5", "1"], names=("collector.beta_start",)),
    # ray: refused where Ray is not installed (pip install 'flockrl[ray]'), the only case a tiny job shows
    Option("collector.backend", [*([] if HAS_RAY else ["ray"]), "threads", "''", "1"], ["direct"]),
    Option("collector.num_workers", COUNTS, ["1", "4"]),
    # a group's name is the option chosen (collector=offline chooses another): never an option of its own
    Option("collector.name", ["offline", "foo", "dagger"], []),
    # algorithm=ippo|mappo (PPO)
    # mappo's critic is global, ippo's local (algorithm=ippo algorithm.critic=global would train MAPPO as ippo)
    Option("algorithm.critic", ["oracle", "''", "1", "local"], ["global"], extra=["algorithm=mappo"]),
    Option("algorithm.critic", ["global"], ["local"], extra=["algorithm=ippo"]),
    Option("algorithm.reward", ["team", "''"], ["agent", "flock"], extra=["algorithm=ippo"]),
    Option(
        "algorithm.centralised",
        ["abc", "2", "true"],
        ["false"],
        extra=["algorithm=ippo"],
    ),
    Option("algorithm.gamma", ["-0.1", "1.5", *NON_FINITE, "abc"], ["0", "0.99"], extra=["algorithm=ippo"]),
    Option("algorithm.lmbda", ["-0.1", "1.5", *NON_FINITE, "abc"], ["0.95"], extra=["algorithm=ippo"]),
    Option("algorithm.clip_epsilon", ["0", "-1", "1.5", *NON_FINITE, "abc"], ["0.1"], extra=["algorithm=ippo"]),
    Option("algorithm.epochs", COUNTS, ["1", "3"], extra=["algorithm=ippo"]),
    Option("algorithm.minibatch_frames", COUNTS, ["1", "400"], extra=["algorithm=mappo"]),
    Option("algorithm.lr", ["0", "-1", "2", *NON_FINITE, "abc"], ["1e-3"], extra=["algorithm=ippo"]),
    Option("algorithm.action_unit", POSITIVE, ["1", "10"], extra=["algorithm=ippo"]),
    Option("algorithm.init_sigma", POSITIVE, ["0.5"], extra=["algorithm=ippo"]),
    Option("algorithm.critic_hidden", ["[]", "[0]", "abc"], ["[8]"], extra=["algorithm=ippo"]),
    Option("algorithm.critic_activation", ["sigmoid", "''"], ["relu"], extra=["algorithm=ippo"]),
    Option("algorithm.name", ["dagger", "foo", "ippo"], [], extra=["algorithm=ippo"]),
    # what PPO does not read: DAgger's learner, its beta mixture and expert, the running input norm
    Option("trainer.lr", ["0.01"], [], extra=["algorithm=ippo"], names=("algorithm.lr",)),
    Option("trainer.loss", ["huber", "mse"], [], extra=["algorithm=ippo"]),
    Option("trainer.updates_per_episode", ["3"], [], extra=["algorithm=ippo"]),
    Option("trainer.lr_schedule", ["cosine"], [], extra=["algorithm=mappo"]),
    Option("collector.beta_start", ["0.5"], [], extra=["algorithm=ippo"]),
    Option("collector.beta_decay", ["0.9"], [], extra=["algorithm=ippo"]),
    Option("collector.beta_min", ["0.1"], [], extra=["algorithm=ippo"]),
    Option("expert", ["local_expert"], [], extra=["algorithm=ippo"], names=("expert=",)),
    Option("policy.input_norm", ["running"], ["none", "symlog"], extra=["algorithm=ippo"]),
    Option("collector.backend", ["process"], [], extra=["algorithm=ippo"]),
    # collector=offline: from the archive of a tiny recorded run ({archive})
    Option("collector.epochs", COUNTS, ["1", "2"], extra=["collector=offline", "archive={archive}"]),
    Option(
        "collector.sources",
        ["[foo]", "[]", "['']", "dagger"],
        ["[dagger]", "null"],
        extra=["collector=offline", "archive={archive}"],
    ),
    Option("archive", ["/tmp/flockrl-no-such.mcap", "''", "/proc/self"], ["{archive}"], extra=["collector=offline"]),
    Option(
        "expert",
        ["local_expert"],
        ["global_expert"],
        extra=["collector=offline", "archive={archive}"],
        names=("expert=",),
    ),
    Option("policy.K", ["2", "4"], ["3"], extra=["collector=offline", "archive={archive}"]),
    # policy=gnn
    Option("policy.K", [*COUNTS, "65", "1000"], ["1", "4"]),
    Option("policy.hidden", ["[0]", "[-1]", "[1.5]", "[abc]", "5", "[100000]"], ["[]", "[4]", "[4,4]"]),
    Option("policy.activation", ["sigmoid", "''", "1"], ["tanh", "relu", "elu", "gelu", "silu"]),
    Option("policy.shift", ["max", "''", "1"], ["mean", "sum"]),
    Option("policy.input_norm", ["batch", "''", "1"], ["none", "running", "symlog"]),
    Option("policy.name", ["global_expert", "foo", "gnn"], []),
    Option("expert.name", ["foo", "gnn", "local_expert", "global_expert"], []),
    # comms
    Option("comms.loss", ["-0.1", "1.5", *NON_FINITE, "abc"], ["0", "0.5", "1"]),
    Option("comms.burst_length", COUNTS, ["1", "5"]),
    # a delay as long as the episode (4 steps here): no packet ever arrives
    Option("comms.delay", [*NATURALS, "4", "1000"], ["0", "3"]),
    Option("comms.delay", ["2"], ["1"], extra=["eval.steps=2"]),
    Option("comms.failed_agents", [*NATURALS, "6", "1000"], ["0", "5"]),
    # every agent crashed from the first step: no command is obeyed, every controller costs the same
    Option("comms.failed_agents", ["5"], ["4"], extra=["comms.failure=crash"]),
    Option("comms.failed_agents", [], ["5"], extra=["comms.failure=crash", "comms.fail_step=1"]),
    Option("comms.failure", ["explode", "''", "1"], ["silent", "crash"]),
    Option("comms.fail_step", [*NATURALS, "4", "1000"], ["0", "3"], extra=["comms.failed_agents=1"]),
    Option("comms.name", ["foo", "''", "ideal"], []),
    Option("comms.message_dtype", ["float64", "half", "''", "1"], ["float32", "float16"]),
    # the live viewer
    Option("viewer", ["foo"], []),
    Option("viewer.port", ["-1", "70000", "1.5", "abc"], [], extra=["viewer=foxglove"]),
    Option("viewer.max_hz", ["0", "-1", "2000", *NON_FINITE, "abc"], [], extra=["viewer=foxglove"]),
    Option("viewer.host", ["''"], [], extra=["viewer=foxglove"]),
    Option("viewer.name", ["foxglove", "none"], []),
    # flockrl-export
    Option("export.format", ["tflite", "''", "1", "ONNX"], ["onnx", "c"], app="flockrl-export", extra=[GNN]),
    Option("export.max_neighbours", [*COUNTS, "5000"], ["1", "8"], app="flockrl-export", extra=[GNN]),
    # the folder flockrl-export writes, checked before any work
    Option(
        "export.out",
        ["''", "/proc/version/model", "/proc/flockrl-no-such/model"],
        [],
        app="flockrl-export",
        extra=[GNN],
    ),  # fmt: skip
    Option("policy", ["local_expert"], [], app="flockrl-export"),
    Option("trainer.lr", ["0.01"], [], app="flockrl-export", extra=[GNN]),
    # what a standalone controller does not read: the radio, the test flocks, the archive
    Option("comms", ["lossy", "delayed"], [], app="flockrl-export", extra=[GNN], names=("comms=",)),
    Option("comms.message_dtype", [], ["float16"], app="flockrl-export", extra=[GNN]),
    Option("eval.episodes", ["3"], [], app="flockrl-export", extra=[GNN]),
    Option("record", ["all", "off"], [], app="flockrl-export", extra=[GNN], names=("record=",)),
    Option("fly.robots", ["3"], [], app="flockrl-export", extra=[GNN]),
    # flockrl-fly: refused before any robot starts
    Option("fly.mode", ["fast", "''", "1"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.robots", ["1", "0", "-1", "1.5", "abc"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.steps", COUNTS, [], app="flockrl-fly", extra=[GNN]),
    Option("fly.seconds", ["0", "-1", *NON_FINITE, "abc"], [], app="flockrl-fly", extra=[GNN, "fly.mode=realtime"]),
    Option(
        "fly.rate_hz", ["0", "-1", "5000", *NON_FINITE, "abc"], [], app="flockrl-fly", extra=[GNN, "fly.mode=realtime"]
    ),
    Option("fly.max_age", COUNTS, [], app="flockrl-fly", extra=[GNN]),
    Option("fly.max_neighbours", [*COUNTS, "5000"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.kill_at", ["{99:5}", "{1:0}", "{1:1000}", "{-1:3}"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.restart_at", ["{1:5}"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.start", ["[99]", "[-1]"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.listen", ["[foo]", "['']"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.swarm", ["''"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.ready_timeout", ["0", "-1", *NON_FINITE], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.lockstep_timeout", ["0", "-1", *NON_FINITE], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.live", ["abc", "2"], [], app="flockrl-fly", extra=[GNN]),
    Option("policy", ["local_expert"], [], app="flockrl-fly"),
    Option("collector.num_envs", ["2"], [], app="flockrl-fly", extra=[GNN]),
    # a flight has no simulated radio (its messages go over zenoh) and flies one flock
    Option("comms", ["lossy", "delayed"], [], app="flockrl-fly", extra=[GNN], names=("comms=",)),
    Option("comms.loss", ["0.5"], [], app="flockrl-fly", extra=[GNN, "comms=lossy"], names=("comms=",)),
    Option("eval.episodes", ["7"], [], app="flockrl-fly", extra=[GNN]),
    Option("export.format", ["c"], [], app="flockrl-fly", extra=[GNN]),
    Option("fly.robots", ["3"], [], app="flockrl-eval", extra=["policy=local_expert"]),
    Option("fly.robots", ["3"], []),
    Option("export.format", ["c"], []),
    # the random flock (the default scenario)
    _scenario("random_flock", "n_agents", ["2", "1", "0", "-1", "1.5", "abc", str(10**7)], ["3", "8"]),
    _scenario("random_flock", "radius", [*POSITIVE, "1e7"], ["1", "2.5"]),
    _scenario("random_flock", "rho", [*POSITIVE, "1e7"], ["null", "0.5"]),
    # a time step at which no command moves the flock measurably: every controller costs the same
    _scenario("random_flock", "dt", [*POSITIVE, "100", "1e-12", "1e-9", "1e-6"], ["0.01", "0.1"]),
    Option("scenario.u_max", ["1e-9", "1e-12"], ["1"], names=("scenario.dt",)),
    _scenario("random_flock", "u_max", [*POSITIVE, "1e7"], ["1", "100"]),
    _scenario("random_flock", "max_steps", [*COUNTS, str(10**8)], ["1", "6"]),
    _scenario("random_flock", "v_init", SPEEDS, ["0", "2"]),
    _scenario("random_flock", "v_bias", SPEEDS, ["null", "0", "1"]),
    _scenario("random_flock", "disc_radius", POSITIVE, ["null", "2"]),
    _scenario("random_flock", "min_distance", ["0", "-1", "1e-9", "5", *NON_FINITE, "abc"], ["0.01", "0.1"]),
    _scenario("random_flock", "init_method", ["foo", "''", "1"], ["auto", "flock", "agent"]),
    _scenario("random_flock", "init_max_tries", ["0", "-1", "1.5", "abc"], ["null", "100000"]),
    _scenario("random_flock", "name", ["leaders", "foo", "random_flock"], []),
    # the other scenarios' own parameters
    _scenario("leaders", "n_leaders", ["-1", "5", "6", "1.5", "abc"], ["0", "2"]),
    _scenario("grid_radial", "spacing", [*POSITIVE, "1e-9", "1e7"], ["0.8", "2"]),
    _scenario("grid_radial", "rows", ["0", "-1", "1.5", "abc"], ["1", "3", "20"]),
    _scenario("grid_radial", "radial_gain", [*NON_FINITE, "1e30", "abc"], ["0", "-0.5", "0.5"]),
    _scenario("grid_radial", "v_bias", SPEEDS, ["0", "1"]),
    _scenario("quadrotor_lite", "vehicle", ["car", "''", "1"], ["quadrotor", "point_mass"]),
    _scenario("quadrotor_lite", "dt_std", ["-1", "1", *NON_FINITE, "abc"], ["0", "0.01"]),
    _scenario("quadrotor_lite", "attitude_tau", POSITIVE, ["0.2", "1"]),
    _scenario("quadrotor_lite", "observation_delay", ["-1", "4", "100", "1.5", "abc"], ["0", "2"]),
    _scenario("quadrotor_lite", "scale", POSITIVE, ["6", "1"]),
    _scenario("quadrotor_lite", "spacing", [*POSITIVE, "1e-9"], ["4.8", "1"]),
    _scenario("quadrotor_lite", "v_init", SPEEDS, ["0", "3"]),
    # groups, unknown keys and options of the other app
    Option("policy", ["foo"], ["gnn"]),
    Option("algorithm", ["foo", "sac"], ["dagger", "ippo", "mappo"]),
    Option("scenario", ["foo"], ["random_flock", "leaders", "grid_radial", "quadrotor_lite"], names=("scenario/foo",)),
    Option("comms", ["foo"], ["ideal", "lossy", "bursty", "delayed"]),
    Option("record", ["foo"], ["all", "sweep", "off"]),
    Option("logger", ["foo"], ["none", "csv"]),
    Option("+foo", ["1"], []),
    Option("+trainer.foo", ["1"], []),
    Option("+scenario.foo", ["1"], []),
    Option("+policy.foo", ["1"], []),
    Option("+collector.foo", ["1"], []),
    Option("trainer.foo", ["1"], []),
    Option("trainer.lr", ["0.01"], [], app="flockrl-eval", extra=["policy=local_expert"]),
    Option("collector", ["offline"], [], app="flockrl-eval", extra=["policy=local_expert"]),
    Option("algorithm", ["ippo"], [], app="flockrl-eval", extra=["policy=local_expert"]),
    Option("policy", ["gnn"], [], app="flockrl-eval", names=("checkpoint",)),
    Option("checkpoint", ["/tmp/flockrl-no-such.pt", "''"], [], app="flockrl-eval"),
    Option("policy", [], ["local_expert", "global_expert"], app="flockrl-eval"),
    # an option the chosen policy ignores: a checkpoint with an expert policy
    Option("checkpoint", ["{checkpoint}"], [], app="flockrl-eval", extra=["policy=local_expert"]),
    Option("checkpoint", ["{checkpoint}"], [], app="flockrl-eval", extra=["policy=global_expert"]),
    Option("policy", ["local_expert"], [], names=("policy",)),  # flockrl-train: nothing to train
    # paths the apps write, checked before any work
    Option("hydra.run.dir", ["{archive}", "/proc/flockrl-no-such/run", "/proc/version/run"], []),
    Option("hydra.run.dir", ["/proc/version/run"], [], app="flockrl-export", extra=[GNN]),
    Option("hydra.run.dir", ["/proc/version/run"], [], app="flockrl-fly", extra=[GNN]),
    # a checkpoint with an expert policy: flockrl-export and flockrl-fly take a trained GNN
    Option("policy", ["local_expert"], [], app="flockrl-export", extra=[GNN], names=("checkpoint",)),
    Option("policy", ["global_expert"], [], app="flockrl-fly", extra=[GNN], names=("checkpoint",)),
    Option("record.path", ["/proc/flockrl-no-such/a.mcap", "/proc/version/a.mcap"], [], extra=["record.enabled=true"]),
]


def option(key: str, app: str = "flockrl-train") -> Option:
    return next(o for o in OPTIONS if o.key == key and o.app == app)


@dataclass
class Outcome:
    code: int
    stderr: str
    stdout: str = ""

    def named(self, names: tuple[str, ...]) -> bool:
        """A clear refusal naming one of ``names``: one ``flockrl: error:`` line, or Hydra's message."""
        if self.code != 2 or "Traceback" in self.stderr:
            return False
        lines = [line for line in self.stderr.splitlines() if line.strip() and not line.startswith("\r")]
        errors = [line for line in lines if line.startswith("flockrl: error:")]
        if errors:
            return len(errors) == 1 and any(name.lstrip("+") in errors[0] for name in names)
        return any(re.search(rf"\b{re.escape(name.lstrip('+'))}\b", self.stderr) for name in names)

    def kind(self, names: tuple[str, ...]) -> str:
        if "Traceback" in self.stderr:
            return "traceback"
        if self.code == 0:
            return "accepted"
        if self.named(names):
            return "named"
        return "unnamed" if self.code == 2 else f"exit {self.code}"


def run_app(app: str, overrides: list[str], out: Path) -> Outcome:
    """Run ``app`` with ``overrides`` in this process (into ``out``, unless they give hydra.run.dir)."""
    given = any(o.startswith("hydra.run.dir=") for o in overrides)
    proc = run(app, *overrides, *([] if given else [f"hydra.run.dir={out}"]), ok=False)
    return Outcome(proc.returncode, proc.stderr, proc.stdout)


def try_value(opt: Option, value: str, out: Path, archive: Path | None = None) -> Outcome:
    """``opt`` at ``value`` in a tiny job; ``archive`` (:func:`tiny_archive`) where it needs one."""
    chosen = [o.split("=", 1)[1] for o in [*opt.extra, opt.override(value)] if o.startswith("algorithm=")]
    base = tiny(opt.app, chosen[-1] if chosen else "dagger")
    found = {"{archive}": str(archive), "{checkpoint}": str(Path(str(archive)).parent / "checkpoint.pt")}
    overrides = [*base, *opt.extra, opt.override(value)]
    for placeholder, path in found.items():
        overrides = [o.replace(placeholder, path) for o in overrides]
    return run_app(opt.app, overrides, out)


def tiny_archive(directory: Path) -> Path:
    """The archive of a tiny recorded training run (two episodes of five agents), made in ``directory``."""
    outcome = run_app("flockrl-train", [*TINY, "trainer.episodes=2", "record.enabled=true"], directory)
    assert outcome.code == 0, outcome.stderr
    return directory / "archive.mcap"
