"""Flights of robot processes: lockstep equals the batched env, faults, realtime, endpoint groups, a
flight stepped period by period."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict

import pytest
from mcap.reader import make_reader

from flockrl.archive import archive_info, validate_archive
from flockrl.errors import BadInput
from flockrl.flight.fleet import free_endpoint
from flockrl.flight.plan import FlightConfig
from flockrl.flight.world import Flight
from tests.flight_support import flown


def _robot_periods(path) -> dict[int, dict[int, dict]]:
    """The per-robot timing topics of a flight archive: robot -> period -> record."""
    out = defaultdict(dict)
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/flockrl/flight/robot/"):
                record = json.loads(message.data)
                out[record["robot"]][record["period"]] = record
    return out


def fly(policy, scenario, out_dir, *, message_dtype="float32", **config) -> dict:
    """The whole flight of ``policy`` in ``scenario``, ``config`` its FlightConfig's values."""
    return Flight(policy, scenario, FlightConfig(**config), out_dir=out_dir, message_dtype=message_dtype).run()


def _archive_sound(summary, steps):
    info = archive_info(summary["archive"])[0]
    assert info.episodes == 1 and info.steps == steps and info.sources == {f"flight/{summary['mode']}": 1}
    assert info.topics["/flockrl/flight/robot/0"] == steps
    assert not validate_archive(summary["archive"])[0].problems


def test_lockstep_flight_of_10_robot_processes_equals_the_batched_env(tmp_path):
    summary = fly(*flown(n_agents=10), tmp_path, mode="lockstep", steps=100)
    assert summary["cost_rel_diff"] <= 1e-3, (summary["cost"], summary["batched_cost"])
    assert summary["robot_imports_torch"] is False and summary["robot_imports"] == []
    assert summary["deadline_misses"] == 0 and summary["messages_dropped"] == 0 and summary["neighbour_overflow"] == 0
    assert summary["message_age_periods"]["max"] == 1  # every message used is the previous period's
    assert summary["telemetry_periods"] == 10 * 100 and summary["messages_used"] > 0
    assert summary["robot_peak_rss_mb"] < 100
    assert set(summary["exit_codes"].values()) == {0}
    assert json.loads((tmp_path / "flight.json").read_text())["batched_cost"] == summary["batched_cost"]
    _archive_sound(summary, 100)


def test_killed_robot_is_dropped_after_max_age_and_rejoins_after_restart(tmp_path):
    summary = fly(*flown(n_agents=6), tmp_path, steps=50, max_age=2, kill_at={2: 10}, restart_at={2: 30})
    assert summary["killed"] == {"2": {"period": 10, "exit_code": -9}} and summary["exit_codes"]["2"] == 0
    assert summary["deadline_misses"] == 0  # the killed robot is not waited for
    periods = _robot_periods(summary["archive"])
    heard_before = {j for j in periods if j != 2 and 2 in periods[j][9]["senders"]}
    assert heard_before  # robot 2 had neighbours that used its messages
    for j in heard_before:
        assert 2 in periods[j][11]["senders"]  # its last message (period 9) is 2 periods old: still used
    for j in periods:
        for n in range(12, 31):  # 3 periods old and more: dropped, until it rejoins at 30
            assert 2 not in (periods[j][n]["senders"] or []), (j, n)
    assert not periods[2][20]["active"] and periods[2][20]["inference_us"] is None  # silent while dead
    assert any(2 in periods[j][n]["senders"] for j in periods if j != 2 for n in range(31, 50))
    assert all(periods[2][n]["inference_us"] is not None for n in range(30, 50))
    _archive_sound(summary, 50)


def test_any_scenario_plugin_flies_through_its_hooks_period_by_period(tmp_path):
    # The quadrotor: its own vehicle model, dt drawn per step, l = 6, u_max = 3, observations one step late.
    flight = Flight(*flown("quadrotor_lite", n_agents=6), FlightConfig(steps=40), out_dir=tmp_path)
    with pytest.raises(BadInput, match=r"Flight.period\(\) needs a flight set up"):
        flight.period()
    with flight:
        while flight.flown < 39:
            flight.period()
        with pytest.raises(BadInput, match="after 39 of 40 periods"):
            flight.summary()
        flight.period()
        with pytest.raises(BadInput, match="all 40 periods have flown"):
            flight.period()
        summary = flight.summary()
    assert flight.summary() is summary and summary["cost"] == flight.cost and summary["steps"] == 40
    assert summary["scenario"] == "quadrotor_lite" and summary["cost_rel_diff"] <= 1e-3
    manifest = json.loads((tmp_path / "model" / "manifest.json").read_text())
    assert (manifest["command_scale"], manifest["u_max"], manifest["radius"]) == (6.0, 3.0, 9.0)


@pytest.mark.slow
def test_lockstep_200_steps_float16_messages(tmp_path):
    exact = fly(*flown(n_agents=10), tmp_path / "f32", steps=200)
    assert exact["cost_rel_diff"] <= 1e-3
    half = fly(*flown(n_agents=10), tmp_path / "f16", steps=200, message_dtype="float16")
    # The batched env rounds its messages to float16 too: the flight equals it, and differs from float32's.
    assert half["cost_rel_diff"] <= 1e-3 and half["batched_cost"] != exact["batched_cost"]


@pytest.mark.slow
def test_realtime_flight_keeps_its_rate(tmp_path):
    summary = fly(*flown(n_agents=6), tmp_path, mode="realtime", seconds=2.0, rate_hz=20.0)
    assert summary["steps"] == 40 and 1.9 <= summary["wall_s"] <= 2.6
    assert summary["deadline_misses"] <= 0.05
    assert summary["message_age_periods"]["p50"] == 1 and 0 < summary["message_age_ms"]["p50"] < 100
    _archive_sound(summary, 40)


@pytest.mark.slow
def test_two_endpoint_separated_groups_fly_together(tmp_path):
    """Robots 0-4 connect to the world's endpoint; 5-9, "on another host", to a router of their own
    that links to the world's: the groups share no endpoint, and the flight is still the batched one."""
    world_ep, site_ep = free_endpoint(), free_endpoint("127.0.0.2")
    router = subprocess.Popen(
        [sys.executable, "-m", "flockrl.flight.transport", "--listen", site_ep, "--connect", world_ep],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    swarm, model = "two-sites", tmp_path / "model"
    from flockrl.flight.export import export

    export(*flown(n_agents=10, max_steps=40), model)
    remote = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "flockrl.flight.robot",
                "--id",
                str(i),
                "--model",
                str(model),
                "--swarm",
                swarm,
                "--connect",
                site_ep,
                "--lockstep",
                "--max-age",
                "3",
            ]
        )
        for i in range(5, 10)
    ]
    try:
        summary = fly(*flown(n_agents=10), tmp_path, steps=40, start=list(range(5)), listen=[world_ep], swarm=swarm)
        assert [p.wait(20) for p in remote] == [0] * 5
    finally:
        router.terminate()
        router.wait(10)
        for p in remote:
            p.kill()
    assert summary["cost_rel_diff"] <= 1e-3 and summary["telemetry_periods"] == 400


@pytest.mark.parametrize(
    "kwargs,named",
    [
        ({"mode": "fast", "steps": 10}, "mode='fast'"),
        ({"steps": 0}, "steps=0"),
        ({"steps": 10, "ready_timeout": 0}, "ready_timeout=0"),
        ({"mode": "realtime", "seconds": 1.0, "rate_hz": 0}, "rate_hz=0"),
        ({"steps": 10, "kill_at": {12: 3}}, "kill_at={12: 3}"),
        ({"steps": 10, "kill_at": {1: 10}}, r"kill_at={1: 10} is not allowed: expected periods in \[1, 9\]"),
        ({"steps": 10, "restart_at": {1: 5}}, "restart_at={1: 5}"),
        ({"steps": 10, "kill_at": {1: 5}, "start": [0, 2]}, "kill_at={1: 5}"),
        ({"steps": 10, "max_age": 0}, "max_age=0"),
    ],
)
def test_bad_flight_arguments_are_one_clear_error(tmp_path, kwargs, named):
    with pytest.raises(BadInput, match=named.replace("{", r"\{").replace("}", r"\}")):
        Flight(*flown(n_agents=10), FlightConfig(**kwargs), out_dir=tmp_path)  # the config, or the flight
    assert not (tmp_path / "robots").exists()  # refused before anything started


def test_a_flight_takes_a_flight_config_and_a_message_dtype(tmp_path):
    with pytest.raises(BadInput, match=r"config=\{'steps': 10\} is not allowed: expected a flockrl"):
        Flight(*flown(n_agents=3), {"steps": 10}, out_dir=tmp_path)
    with pytest.raises(BadInput, match="message_dtype='float64'"):
        Flight(*flown(n_agents=3), message_dtype="float64", out_dir=tmp_path)
    assert not tmp_path.joinpath("model").exists()


def test_a_flight_with_too_few_slots_says_it_is_not_the_batched_one(tmp_path):
    summary = fly(*flown(n_agents=5), tmp_path, steps=10, max_neighbours=1)
    assert summary["neighbour_overflow"] > 0 and summary["max_degree"] > 1
    assert any("max_neighbours=1" in w for w in summary["warnings"])


def test_the_flights_docstring_examples_run():
    import doctest

    from flockrl.flight import plan, world

    for module in (plan, world):
        assert doctest.testmod(module, raise_on_error=True).attempted > 0
