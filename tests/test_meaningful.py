"""Settings whose experiment cannot show anything: refused where no one can mean them (a radio
delay as long as the episode, every agent crashed from the first step, a time step at which no
command moves the flock, snapshot steps beyond the episode, a checkpoint with an expert policy),
said in one warning line where a user may (a radio that delivers nothing: the flock without its
radio, a baseline). The command line's cases are in tests/bad_inputs.py (the census); these are the
library's, which follows the same rules, and the warning."""

import pytest

from flockrl.errors import BadInput
from flockrl.keys import Aggregation
from flockrl.sim.comms import CommsConfig
from flockrl.sim.env import FlockingEnv
from flockrl.sim.scenario import ScenarioConfig
from tests.bad_inputs import TINY, run_app


@pytest.mark.parametrize(
    "comms, named",
    [
        (CommsConfig(name="delayed", delay=6), "comms.delay"),
        (CommsConfig(name="delayed", delay=600), "comms.delay"),
        (CommsConfig(name="failing", failed_agents=4, failure="crash"), "comms.failed_agents"),
        (CommsConfig(name="failing", failed_agents=7), "comms.failed_agents"),
        (CommsConfig(name="failing", failed_agents=1, fail_step=6), "comms.fail_step"),
    ],
)
def test_the_library_refuses_a_radio_that_cannot_show_anything(comms, named):
    with pytest.raises(BadInput, match=rf"^{named}=\S+ is not allowed"):
        FlockingEnv(num_envs=1, n_agents=4, max_steps=6, aggregation=Aggregation(K=2), comms=comms)


@pytest.mark.parametrize(
    "comms",
    [
        CommsConfig(name="delayed", delay=5),
        CommsConfig(name="failing", failed_agents=4, failure="crash", fail_step=1),
        CommsConfig(name="failing", failed_agents=4, failure="silent"),
        CommsConfig(name="lossy", loss=1.0),
    ],
)
def test_the_library_takes_a_radio_that_shows_something_or_that_a_user_may_mean(comms):
    FlockingEnv(num_envs=1, n_agents=4, max_steps=6, aggregation=Aggregation(K=2), comms=comms)


def test_a_time_step_at_which_nothing_moves_is_refused_by_the_library_too():
    with pytest.raises(BadInput, match=r"^scenario.dt=1e-12 is not allowed: expected a time step >= "):
        ScenarioConfig(dt=1e-12, max_steps=10)
    ScenarioConfig(dt=1e-3, max_steps=10)


@pytest.mark.parametrize(
    "radio, said",
    [
        (["comms=lossy", "comms.loss=1"], "comms.loss=1: every packet is lost"),
        (["comms=failures", "comms.failed_agents=5"], "comms.failed_agents=5 at comms.fail_step=0"),
    ],
)
def test_a_radio_that_delivers_nothing_runs_with_one_warning_line(tmp_path, radio, said):
    outcome = run_app("flockrl-train", [*TINY, *radio, "eval.plots=false"], tmp_path)
    assert outcome.code == 0, outcome.stderr
    lines = [line.rsplit("\r", 1)[-1] for line in outcome.stderr.splitlines()]
    warned = [line for line in lines if line.startswith("flockrl: warning: ")]
    assert len(warned) == 1 and said in warned[0] and "flies alone" in warned[0], outcome.stderr
    assert (tmp_path / "results.json").is_file()
