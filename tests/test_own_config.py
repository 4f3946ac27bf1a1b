"""Each app reads only its own config: its --help lists only what it (and its algorithm) reads, it
composes only its own sections, an option it or its algorithm does not read is refused in one
line naming who reads it, a group's name is the option Hydra chose, and a preset's derived
values follow the user's overrides. The apps run in this process; every refusal comes before
any work."""

import json
import re
from pathlib import Path

import pytest
from hydra import initialize_config_module
from omegaconf import OmegaConf

from flockrl.app.config.command_line import NAMED_GROUPS, compose_app, is_read
from flockrl.app.config.config_store import register_configs
from tests.bad_inputs import GNN, TINY, run_app, tiny

CONF = Path(__file__).parents[1] / "conf"


def composed(config_name: str, overrides: list[str] = ()):
    register_configs()
    with initialize_config_module("flockrl_conf", version_base="1.3"):
        return compose_app(config_name, overrides)


def helped(app: str, args: list[str], out: Path) -> str:
    outcome = run_app(app, [*args, f"hydra.run.dir={out}", "--help"], out)
    assert outcome.code == 0, outcome.stderr
    return outcome.stdout


def options_listed(helped: str) -> set[str]:
    return {m.group(1) for m in re.finditer(r"^  ([\w.]+)=", helped, re.M)}


@pytest.mark.parametrize(
    "app, args, absent",
    [
        ("flockrl-train", [], ("export", "fly", "checkpoint")),
        ("flockrl-eval", [], ("trainer", "collector", "algorithm", "archive", "export", "fly")),
        ("flockrl-export", [], ("trainer", "fly", "record", "logger", "viewer", "env", "eval.episodes", "comms.loss")),
        ("flockrl-fly", [], ("trainer", "export", "env", "eval.episodes", "eval.baselines", "comms.loss")),
        # PPO reads no imitation learner, beta mixture, expert or archive
        ("flockrl-train", ["algorithm=ippo"], ("trainer.lr", "trainer.loss", "collector.beta_min", "archive")),
    ],
)
def test_help_lists_only_the_options_the_app_and_its_algorithm_read(app, args, absent, tmp_path):
    text = helped(app, args, tmp_path)
    listed = options_listed(text)
    assert listed and not [o for o in listed if o.startswith(absent) or o.endswith(".name")]
    groups = re.search(r"== Config groups \(group=option\) ==\n(.*?)\n\n", text, re.S).group(1)
    assert not [g for g in absent if re.search(rf"^{g}:", groups, re.M)]


def test_train_help_lists_no_export_or_fly_option(tmp_path):
    listed = options_listed(helped("flockrl-train", [], tmp_path))
    assert {"trainer.lr", "collector.beta_min", "eval.snapshot_steps", "archive"} <= listed
    assert not [o for o in listed if o.startswith(("export.", "fly."))]
    ppo = options_listed(helped("flockrl-train", ["algorithm=ippo"], tmp_path))
    assert {"algorithm.lr", "trainer.episodes", "collector.num_envs", "policy.input_norm"} <= ppo


@pytest.mark.parametrize(
    "config_name, sections",
    [
        ("train", {"algorithm", "collector", "trainer", "archive"}),
        ("eval", {"checkpoint"}),
        ("export", {"checkpoint", "export"}),
        ("fly", {"checkpoint", "fly"}),
    ],
)
def test_each_app_composes_only_its_own_sections(config_name, sections):
    common = {"scenario", "policy", "expert", "comms", "record", "logger", "viewer", "env", "eval"}
    assert set(composed(config_name)) == common | {"seed", "device", "threads"} | sections


@pytest.mark.parametrize(
    "app, overrides, said",
    [
        *[
            ("flockrl-train", ["algorithm=ippo", option], f"{option} is not allowed: algorithm=ippo does not read it")
            for option in (
                "trainer.loss=huber",
                "trainer.updates_per_episode=3",
                "trainer.lr_schedule=cosine",
                "collector.beta_start=0.5",
                "collector.beta_decay=0.9",
                "collector.beta_min=0.1",
                "expert=local_expert",
            )
        ],
        (
            "flockrl-train",
            ["algorithm=ippo", "trainer.lr=0.01"],
            "trainer.lr=0.01 is not allowed: algorithm=ippo does not read it; algorithm=dagger does (its own is "
            "algorithm.lr)",
        ),
        (
            "flockrl-train",
            ["algorithm=ippo", "policy.input_norm=running"],
            "policy.input_norm=running is not allowed: algorithm=ippo reads policy.input_norm=none or symlog only; "
            "algorithm=dagger does",
        ),
        (
            "flockrl-train",
            ["algorithm=ippo", "algorithm.critic=global"],
            "algorithm.critic=global is not allowed: algorithm=ippo reads algorithm.critic=local only; "
            "algorithm=mappo does",
        ),
        ("flockrl-train", ["export.format=c"], "flockrl-train does not read export.format; flockrl-export does"),
        ("flockrl-train", ["fly.robots=3"], "flockrl-train does not read fly.robots; flockrl-fly does"),
        ("flockrl-eval", ["policy=local_expert", "trainer.lr=0.1"], "flockrl-eval does not read trainer.lr"),
        (
            "flockrl-export",
            [GNN, "comms=lossy"],
            "comms=lossy is not allowed: it sets comms.loss=0.1, and flockrl-export does not read comms.loss",
        ),
        ("flockrl-export", [GNN, "eval.episodes=3"], "flockrl-export does not read eval.episodes"),
        ("flockrl-export", [GNN, "record=all"], "record=all is not allowed: flockrl-export does not read record"),
        ("flockrl-fly", [GNN, "comms=lossy", "comms.loss=0.5"], "comms=lossy is not allowed: it sets comms.loss=0.1"),
        ("flockrl-fly", [GNN, "comms.loss=0.5"], "comms.loss=0.5 is not allowed: flockrl-fly does not read"),
        ("flockrl-fly", [GNN, "comms=delayed"], "comms=delayed is not allowed: it sets comms.delay=1, and flockrl-fly"),
        ("flockrl-fly", [GNN, "record=sweep"], "record=sweep is not allowed: it sets record.every=20, and flockrl-fly"),
        ("flockrl-fly", [GNN, "eval.episodes=7"], "eval.episodes=7 is not allowed: flockrl-fly does not read"),
        ("flockrl-train", ["scenario.name=leaders"], "scenario.name is the name of the scenario option chosen"),
        ("flockrl-train", ["algorithm=ippo", "algorithm.name=mappo"], "choose one with algorithm=mappo"),
        ("flockrl-eval", ["policy=local_expert", "expert.name=local_expert"], "expert.name is the name of"),
    ],
)
def test_an_option_the_app_or_its_algorithm_does_not_read_is_refused_naming_who_reads_it(
    app, overrides, said, tmp_path
):
    algorithm = next((o.split("=")[1] for o in overrides if o.startswith("algorithm=")), "dagger")
    outcome = run_app(app, [*tiny(app, algorithm), *overrides], tmp_path)
    errors = [line for line in outcome.stderr.splitlines() if line.startswith("flockrl: error:")]
    assert outcome.code == 2 and "Traceback" not in outcome.stderr and len(errors) == 1, outcome.stderr
    assert said in errors[0], errors[0]
    assert not (tmp_path / "run.json").exists()  # refused before any work


@pytest.mark.parametrize("choice", ["record=off", "record=all", "comms=ideal"])
def test_a_group_option_setting_only_what_the_app_reads_is_chosen(choice):
    """flockrl-fly reads record.enabled and comms.message_dtype of those groups: record=off changes only the one,
    comms=ideal nothing, so choosing them is no option it ignores."""
    group, option = choice.split("=")
    assert is_read("fly", group, option)
    assert is_read("export", group, option) == (group == "comms")  # it reads comms.message_dtype, no record


@pytest.mark.parametrize(
    "app, overrides, said",
    [
        (
            "flockrl-train",
            ["experiment=best", "algorithm=ippo"],
            "experiment=best: trainer.lr=2e-4 is not allowed: algorithm=ippo does not read it",
        ),
        (
            "flockrl-eval",
            ["experiment=reference", "policy=local_expert"],
            "experiment=reference: trainer.episodes=400 is not allowed: flockrl-eval does not read trainer.episodes",
        ),
    ],
)
def test_what_a_preset_sets_is_held_to_the_same_rule(app, overrides, said, tmp_path):
    algorithm = next((o.split("=")[1] for o in overrides if o.startswith("algorithm=")), "dagger")
    outcome = run_app(app, [*tiny(app, algorithm), *overrides], tmp_path)
    errors = [line for line in outcome.stderr.splitlines() if line.startswith("flockrl: error:")]
    assert outcome.code == 2 and len(errors) == 1 and said in errors[0], outcome.stderr


def test_a_groups_name_is_the_option_hydra_chose(tmp_path):
    named = [p for p in CONF.glob("*/*.yaml") if p.parent.name in NAMED_GROUPS and "\nname:" in p.read_text()]
    assert not named  # no option file carries its name: Hydra's choice is the name
    cfg = composed("train", ["comms=lossy", "record=off", "collector=offline", "algorithm=mappo"])
    assert [cfg[g].name for g in ("comms", "record", "collector", "algorithm", "policy")] == [
        "lossy",
        "off",
        "offline",
        "mappo",
        "gnn",
    ]
    # A run records its groups' names as chosen, as checkpoints and results have always held them.
    outcome = run_app("flockrl-train", [*TINY, "comms=lossy", "expert=local_expert", "logger=csv"], tmp_path)
    assert outcome.code == 0, outcome.stderr
    config = json.loads((tmp_path / "run.json").read_text())["config"]
    assert (config["comms"]["name"], config["expert"]["name"], config["logger"]["name"]) == (
        "lossy",
        "local_expert",
        "csv",
    )
    assert config["record"]["name"] == "all" and "export" not in config and "fly" not in config


def test_a_presets_derived_snapshot_steps_follow_the_users_episode_length(tmp_path):
    """experiment=reference draws steps 0 and 300 of its 1000-step test episodes; eval.steps=100
    makes them the new episode's first and last step, unless the user sets them too."""
    train = [o for o in TINY if not o.startswith("scenario.max_steps")]
    outcome = run_app("flockrl-train", [*train, "experiment=reference", "eval.steps=100"], tmp_path / "run")
    assert outcome.code == 0, outcome.stderr
    config = json.loads((tmp_path / "run" / "run.json").read_text())["config"]
    assert (config["scenario"]["max_steps"], config["eval"]["steps"], config["eval"]["snapshot_steps"]) == (
        1000,
        100,
        None,
    )
    set_too = ["experiment=reference", "eval.steps=100", "eval.snapshot_steps=[0,300]"]
    refused = run_app("flockrl-train", [*train, *set_too], tmp_path / "refused")
    assert refused.code == 2 and "eval.snapshot_steps=[0, 300] is not allowed" in refused.stderr
    # Without an override of the episode length the preset's own steps stay.
    assert composed("train", ["experiment=reference"]).eval.snapshot_steps == [0, 300]


def test_a_presets_test_only_scenario_changes_follow_the_users_scenario(tmp_path):
    """experiment=quadrotor tests on vehicle=quadrotor (a parameter of its quadrotor_lite); with
    scenario=random_flock chosen by the user, the test has no such change to make."""
    outcome = run_app("flockrl-train", [*TINY, "experiment=quadrotor", "scenario=random_flock"], tmp_path)
    assert outcome.code == 0, outcome.stderr
    config = json.loads((tmp_path / "run.json").read_text())["config"]
    assert (config["scenario"]["name"], config["eval"]["scenario"], config["record"]["name"]) == (
        "random_flock",
        {},
        "sweep",
    )


def test_the_readmes_fault_injection_command_line_composes(tmp_path):
    """README: ``flockrl-fly checkpoint=RUN fly.kill_at={3:40} fly.restart_at={3:80}`` (Hydra once
    refused the key 3 of a closed dict); a fly run is slow: its config is what is checked."""
    (line,) = [ln for ln in (CONF.parent / "README.md").read_text().splitlines() if "fly.kill_at={3:40}" in ln]
    args = line.split("#")[0].split()
    assert args[:2] == ["flockrl-fly", "checkpoint=RUN"]
    overrides = [GNN if a == "checkpoint=RUN" else a for a in args[1:]]
    config = OmegaConf.to_object(composed("fly", overrides))  # the schemas' checks run here
    assert (config.fly.kill_at, config.fly.restart_at) == ({3: 40}, {3: 80})
    assert composed("train", ["eval.scenario.v_init=1"]).eval.scenario == {"v_init": 1}  # without a +
