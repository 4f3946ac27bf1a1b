"""flockrl-fly, top to bottom: a checkpoint's GNN (its protocol in the config, as flockrl-eval takes
it) flown as ``fly.robots`` robot processes over zenoh, a world process standing in for the
physics and the motion capture (:class:`flockrl.flight.world.Flight`); flight.json, the flight's
archive and the robots' logs in the run directory.

    flockrl-fly checkpoint=RUN                                          # lockstep: 10 robots, 200 periods
    flockrl-fly checkpoint=RUN fly.mode=realtime fly.robots=32 fly.seconds=30 fly.rate_hz=20
    flockrl-fly checkpoint=RUN fly.kill_at={3:40} fly.restart_at={3:80}  # faults of a real swarm
    flockrl-fly checkpoint=RUN fly.live=true                            # watched live in Foxglove
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys

from flockrl.app import rundir
from flockrl.app.eval_app import controller, start
from flockrl.app.factory import Run
from flockrl.app.machine.signals import Stop, StopSignals
from flockrl.errors import BadInput


def main(run: Run) -> dict:
    from flockrl.flight.world import Flight  # onnx, onnxruntime, zenoh: the [fly] extra

    f, out = run.cfg.fly, run.out
    with rundir.lock(out), StopSignals():
        held = rundir.outputs(out)  # before this run's manifest: an interrupted flight's files
        if start(out, run.config_dict(), app="fly", result=rundir.FLIGHT):
            print(f"flockrl: {out} holds this flight ({rundir.FLIGHT}): nothing to do")
            return rundir.read_results(out, rundir.FLIGHT)
        name, policy = controller(run)
        if name != "gnn":
            raise BadInput(f"policy={name} is an expert: flockrl-fly flies a trained GNN (policy=gnn checkpoint=PATH)")
        test = run.test_scenario
        try:
            scenario = type(test)(dataclasses.replace(test.config, n_agents=f.robots))
        except BadInput as err:
            raise BadInput(f"fly.robots={f.robots} is not allowed in scenario {test.name}: {err}") from None
        path, _ = run.checkpoint
        source = {"checkpoint": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
        record_path = None
        if run.cfg.record.enabled:
            record_path, _ = rundir.archive_segment(out / rundir.FLIGHT_ARCHIVE, continuing=bool(held))
        try:
            with run.viewer(live=f.live) as view:
                flight = Flight(
                    policy,
                    scenario,
                    f,
                    out_dir=out,
                    message_dtype=run.cfg.comms.message_dtype,
                    seed=run.cfg.eval.seed,
                    record=run.cfg.record.enabled,
                    record_path=record_path,
                    live=view,
                    source=source,
                )
                summary = flight.run()
        except Stop as stopped:
            print(f"flockrl: stopped by {stopped.args[0]}; run the same command again to fly again", file=sys.stderr)
            raise SystemExit(128 + stopped.signum) from None
        rundir.seal_results(out, rundir.FLIGHT, "run the same command again to fly again")
    _print(summary)
    return summary


def _print(s: dict) -> None:
    rate = f" at {s['rate_hz']:g} Hz" if s["rate_hz"] else ""
    print(
        f"{s['mode']} flight of {s['robots']} robot processes, {s['steps']} periods{rate}: cost {s['cost']:.6g}, "
        f"the batched env's {s['batched_cost']:.6g} (relative difference {s['cost_rel_diff']:.2g})"
    )
    age, compute, rss = s["message_age_ms"], s["compute_us"], s["robot_peak_rss_mb"]

    def shown(value, unit: str) -> str:
        return "-" if value is None else f"{value:.3g} {unit}"

    print(
        f"deadline misses {s['deadline_misses']:.2%}; message age p50 {shown(age['p50'], 'ms')}, p99 "
        f"{shown(age['p99'], 'ms')}; inference p50 {shown(compute['p50'], 'us')}, p99 {shown(compute['p99'], 'us')}; "
        f"robot peak RSS {shown(rss, 'MB')}; robots import torch: {s['robot_imports_torch']}"
    )
