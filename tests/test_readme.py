"""The README's examples hold. Every command line it gives (a line of a ```bash block, or a table
cell, that starts with ``flockrl-``) composes its config, with ``RUN`` and ``outputs/runs/<time>``
a tiny trained run; the cheap ones (that run's evaluation and export, reports, the archive tool,
--help) run to the end. Its ```python blocks run, made small (:data:`SMALL`)."""

import contextlib
import importlib.util
import io
import re
import shlex
import shutil
from pathlib import Path

import pytest
import yaml
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser

from tests.cli import run

README = (Path(__file__).parents[1] / "README.md").read_text()
#: A command line: ``flockrl-...`` up to a comment (``eval "$(flockrl-train -sc install=bash)"``: the inner one).
COMMAND = re.compile(r'^(?:eval "\$\()?(flockrl-[a-z]+\b[^#`")]*)')
HYDRA_APPS = ("flockrl-train", "flockrl-eval", "flockrl-export", "flockrl-fly")
#: The command lines that compose no Hydra config: test_the_cheap_command_line_runs runs each to the end.
CONFIG_FREE = ("flockrl-report", "flockrl-archive", "flockrl-reproduce --report-only")
#: What a Hydra app may run to the end on the tiny run: its evaluation and export. Trainings, flights and
#: sweeps are the README's full-size jobs (minutes to hours), and a tracker server is not here.
CHEAP = re.compile(r"^flockrl-(eval|export) checkpoint=")
#: The Hydra launcher plugin each launcher preset needs (an extra: ``pip install 'flockrl[ray-launcher]'``, ...).
LAUNCHER_PLUGINS = {
    "parallel": "hydra_plugins.hydra_joblib_launcher",
    "slurm": "hydra_plugins.hydra_submitit_launcher",
    "slurm_local": "hydra_plugins.hydra_submitit_launcher",
    "ray_jobs": "hydra_plugins.hydra_ray_launcher",
}


def blocks(language: str) -> list[str]:
    """The README's fenced code blocks of ``language``."""
    return re.findall(rf"^```{language}\n(.*?)^```", README, flags=re.S | re.M)


def command_lines() -> list[str]:
    """Every command line of the README, once, in its order: the ```bash blocks', then the tables'
    (a cell that names an app with arguments)."""
    found = [m.group(1).strip() for b in blocks("bash") for line in b.splitlines() if (m := COMMAND.match(line))]
    for line in README.splitlines():
        if line.startswith("|"):
            found += [c.strip() for c in re.findall(r"`(flockrl-[a-z]+ [^`]*)`", line)]
    return list(dict.fromkeys(found))


COMMANDS = command_lines()


def placed(command: str, trained: Path, tmp: Path) -> list[str]:
    """The command line's words, its placeholders put: a run is ``trained``, a folder of runs the
    folder holding it, an archive its archive, an output file lies in ``tmp``."""
    archive = str(trained / "archive.mcap")
    for placeholder, value in {
        "outputs/runs/<time>": str(trained),
        "outputs/flights/<time>/flight.mcap": archive,
        "outputs/multirun/<time>": str(trained.parent),
        "outputs/experiments/reference_recipes": str(trained.parent),
        "checkpoint=...": f"checkpoint={trained}",
    }.items():
        command = command.replace(placeholder, value)
    command = re.sub(r"\bRUN\b", str(trained), re.sub(r"\bPATH\b", archive, command))
    return [str(tmp / w) if w.endswith((".gif", ".mp4")) else w for w in shlex.split(command)]


def sweep_jobs(app: str, overrides: list[str], tmp: Path) -> list[list[str]]:
    """A multirun's first and last job, as the override lists Hydra's basic sweeper makes from the
    command line's sweeps and the preset's ``hydra.sweeper.params``."""
    parsed = OverridesParser.create().parse_overrides(overrides)
    fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
    shown = run(app, *fixed, "--cfg", "hydra", "--package", "hydra.sweeper.params", ok=False)
    params = yaml.safe_load(shown.stdout) if shown.returncode == 0 else None
    preset = [f"{key}={value}" for key, value in (params or {}).items()]
    (jobs,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(preset) + parsed, None)
    return [jobs[0], jobs[-1]] if len(jobs) > 1 else jobs


def hydra_jobs(app: str, words: list[str], tmp: Path) -> list[tuple[str, list[str]]]:
    """The Hydra jobs a command line starts, each as (app, overrides): one, a multirun's first and
    last, or for flockrl-reproduce each experiment's preset with the overrides it passes on."""
    if app == "flockrl-reproduce":
        from flockrl.app.results import reproduce

        overrides = [w for w in words if "=" in w]
        names = [w for w in words if "=" not in w] or [e.name for e in reproduce.EXPERIMENTS] + list(reproduce.VARIANTS)
        commands = [reproduce.command(name, "parallel", overrides) for name in names]
        return [(c[0], [w for w in c[1:] if w != "-m"]) for c in commands]
    multirun = [w for w in words if w in ("-m", "--multirun")]
    overrides = [w for w in words if w not in multirun]
    return [(app, job) for job in (sweep_jobs(app, overrides, tmp) if multirun else [overrides])]


@pytest.mark.parametrize("command", [c for c in COMMANDS if not c.startswith(CONFIG_FREE)])
def test_the_command_line_composes(command, tiny_run, tmp_path):
    app, *words = placed(command, tiny_run, tmp_path)
    for launcher, plugin in LAUNCHER_PLUGINS.items():
        if f"hydra/launcher={launcher}" in words and importlib.util.find_spec(plugin) is None:
            pytest.skip(f"hydra/launcher={launcher} needs {plugin}, an extra that is not installed here")
    if "--help" in words or "-sc" in words:  # reads the config only, and says so
        jobs = [(app, words)]
    else:
        jobs = [
            (a, [*job, f"hydra.run.dir={tmp_path / 'job'}", "--cfg", "job"])
            for a, job in hydra_jobs(app, words, tmp_path)
        ]
    for job_app, job in jobs:
        run(job_app, *job)


def _cheap(command: str) -> bool:
    return (
        (bool(CHEAP.match(command)) and "logger=" not in command)
        or command.startswith(CONFIG_FREE)
        or command.endswith(("--help", "-sc install=bash"))
    )


@pytest.mark.parametrize("command", [c for c in COMMANDS if _cheap(c)])
def test_the_cheap_command_line_runs(command, tiny_run, tmp_path):
    shutil.copytree(tiny_run, tmp_path / "runs" / "run")  # a report writes beside the runs
    app, *words = placed(command, tmp_path / "runs" / "run", tmp_path)
    reads_config = "--help" in words or "-sc" in words
    given = [f"hydra.run.dir={tmp_path / 'job'}"] if app in HYDRA_APPS and not reads_config else []
    run(app, *words, *given, cwd=tmp_path)  # flockrl-reproduce's outputs/experiments lands there


#: How each ```python block of the README runs here, by a line it holds: the names it leaves to the
#: reader (defined first), and its sizes made small (each replacement must find its text, so that
#: the README and this table change together), or why it does not run.
SMALL = {
    "# flockrl_ring.py": "a plugin's sketch (its body is ...): tests/test_plugins.py installs and trains the whole one",
    'episode_length=200, label_key="label"': (
        "from torch import nn\n"
        "from tensordict.nn import TensorDictModule\n"
        "from tests.linear_env import LinearSystemEnv, expert_module\n"
        "env, expert = LinearSystemEnv(num_envs=2), expert_module()\n"
        'learner = TensorDictModule(nn.Linear(2, 1), in_keys=["observation"], out_keys=["action"])\n',
        {
            "episode_length=200": "episode_length=5",
            "total_episodes=400": "total_episodes=4",
            "fit.update(200 *": "fit.update(2 *",
        },
    ),
    "from torchrl.envs import PendulumEnv": (
        "from tensordict.nn import TensorDictModule\n"
        "from torchrl.modules import MLP\n"
        "from flockrl import BetaSchedule, DAggerCollector, ImitationLearner\n"
        "from tests.pendulum_example import AngleFeatures, swing_up\n",
        {
            "SerialEnv(8,": "SerialEnv(2,",
            "StepCounter(max_steps=200)": "StepCounter(max_steps=5)",
            "episode_length=200": "episode_length=5",
            "total_episodes=240": "total_episodes=2",
            "fit.update(200)": "fit.update(2)",
        },
    ),
    "from flockrl.learn.ppo import LOC, PPOLearner, make_critic": (
        "",
        {
            "n_agents=100, critic": "n_agents=10, critic",
            "num_envs=4, n_agents=100": "num_envs=2, n_agents=10",
            "steps=200, total_episodes=80": "steps=5, total_episodes=2",
        },
    ),
    "# my_package/bc.py": ("", {}),
    "from flockrl.flight.world import Flight": (
        "",
        {
            "n_agents=10)": "n_agents=3)",
            "steps=200, kill_at={3: 40}, restart_at={3: 80}": "steps=5, kill_at={1: 2}, restart_at={1: 3}",
            'out_dir="outputs/flight"': "out_dir=str(tmp / 'flight')",
            "seconds=5.0": "seconds=0.3",
            'out_dir="outputs/rt"': "out_dir=str(tmp / 'rt')",
        },
    ),
    "from flockrl.archive import iter_episodes, load_into_buffer, read_archive": (
        "from torchrl.data import LazyTensorStorage, ReplayBuffer\n"
        "replay_buffer = ReplayBuffer(storage=LazyTensorStorage(1000))\n",
        {'"outputs/runs/<time>': 'f"{run}', '"outputs/runs"': "str(run.parent)"},
    ),
    "from flockrl.sim.env import FlockingEnv\nfrom flockrl.learn.experts": (
        "",
        {
            "num_envs=16, n_agents=100": "num_envs=2, n_agents=10",
            "max_steps=1000": "max_steps=5",
            "rollout(1000": "rollout(5",
        },
    ),
}


def _how(block: str):
    found = [how for marker, how in SMALL.items() if marker in block]
    assert len(found) == 1, f"say in SMALL how this README block runs (or why not):\n{block[:300]}"
    return found[0]


@pytest.mark.parametrize("block", blocks("python"), ids=lambda b: b.splitlines()[0][:60])
def test_the_python_block_runs(block, tiny_run, tmp_path, monkeypatch):
    how = _how(block)
    if isinstance(how, str):
        pytest.skip(how)
    defined, sizes = how
    for text, small in sizes.items():
        assert text in block, f"{text!r} is no longer in the README's block: update SMALL"
        block = block.replace(text, small)
    monkeypatch.chdir(tmp_path)  # whatever a block writes lands here
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(defined + block, "README.md", "exec"), {"run": tiny_run, "tmp": tmp_path})
