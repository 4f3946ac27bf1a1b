"""flight's figures: inference per call (ONNX, C), robot start and memory, lockstep and realtime flights.

    python benchmarks/bench_flight.py [CHECKPOINT] [--out DIR] [--skip-flights]

Inference: one agent with 6 neighbours in the M = 32 slots, K = 3, timed per call over 20,000 calls
back to back (wall and this thread's CPU time: on a shared machine the CPU time is the call's own
cost, the wall time adds what other processes took), and over 100 calls 50 ms apart, as a robot at
20 Hz makes them (caches cool in between). ONNX through onnxruntime's IOBinding (what the robot runs)
and through ``session.run``; C through a compiled driver that times the function in a loop, and
through ctypes. Robot start: five robot processes started one at a time, from spawn to their
hello. Flights: lockstep, 10 robots, 200 periods; realtime, ``--robots`` robots (10) at each of
``--rate-hz`` (20) for ``--seconds`` (5). Prints JSON, with lscpu's CPU name and the load average
before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from flockrl.app.rundir.trained import policy_and_scenario
from flockrl.flight import csource
from flockrl.flight.controller import OnnxController
from flockrl.flight.export import export
from flockrl.flight.fleet import WorldLink, free_endpoint
from flockrl.flight.flightlog import cpu_name
from flockrl.flight.plan import FlightConfig
from flockrl.flight.world import Flight

DEFAULT = Path(__file__).parents[1] / "tests" / "data" / "flight_gnn_k3.pt"
CALLS = 20_000
DRIVER = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
int flockrl_step(const float *, const float *, const float *, const unsigned char *, const float *,
                 const unsigned char *, float *, float *);
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * 1e9 + t.tv_nsec; }
int main(void) {
    static float v[2] = {0.5f, -0.2f}, p[32 * 2], w[32 * 2], m[32 * 12], a[2], out[12];
    static unsigned char mask[32], fresh[32];
    static double per[2000];
    int k, r;
    for (k = 0; k < 6; ++k) { p[2 * k] = 0.3f + 0.1f * k; p[2 * k + 1] = -0.2f + 0.05f * k; mask[k] = fresh[k] = 1; }
    for (k = 0; k < 32 * 12; ++k) m[k] = 0.01f * (k % 7);
    for (r = 0; r < 2000; ++r) {
        double t = now();
        for (k = 0; k < 100; ++k) flockrl_step(v, p, w, mask, m, fresh, a, out);
        per[r] = (now() - t) / 100.0;
    }
    for (r = 0; r < 2000; ++r) printf("%.1f\n", per[r]);
    return a[0] == 12345.0f;
}
"""


def _timed(call, n=CALLS) -> dict:
    for _ in range(500):
        call()
    wall, cpu = np.empty(n), np.empty(n)
    for k in range(n):
        t, c = time.perf_counter_ns(), time.thread_time_ns()
        call()
        cpu[k], wall[k] = time.thread_time_ns() - c, time.perf_counter_ns() - t
    return {
        "median_us": float(np.median(wall) / 1e3),
        "p99_us": float(np.percentile(wall, 99) / 1e3),
        "median_cpu_us": float(np.median(cpu) / 1e3),
    }


def _cold(call, gap_s: float = 0.05, n: int = 100) -> dict:
    """Calls one period apart (20 Hz), as a robot makes them: caches cool down in between."""
    wall, cpu = np.empty(n), np.empty(n)
    for k in range(n):
        time.sleep(gap_s)
        t, c = time.perf_counter_ns(), time.thread_time_ns()
        call()
        cpu[k], wall[k] = time.thread_time_ns() - c, time.perf_counter_ns() - t
    return {"median_us": float(np.median(wall) / 1e3), "median_cpu_us": float(np.median(cpu) / 1e3)}


def inference(checkpoint: Path, out: Path) -> dict:
    export(*policy_and_scenario(checkpoint), out / "onnx")
    export(*policy_and_scenario(checkpoint), out / "c", format="c")
    controller = OnnxController(out / "onnx")
    inputs = controller.inputs()
    rng = np.random.default_rng(0)
    positions = np.concatenate([[[0, 0]], rng.uniform(-0.6, 0.6, (6, 2))]).astype(np.float32)
    near = inputs.fill(0, positions, rng.normal(size=(7, 2)).astype(np.float32))
    for slot in range(len(near)):
        inputs.set_message(slot, rng.normal(size=(2, 6)).astype(np.float32))
    bound = controller.bind(inputs)
    arrays = inputs.arrays()
    library = csource.compile_shared(out / "c" / "controller.c")
    c = csource.CController(library, controller.K, controller.M)
    c_arrays = [a[0] for a in arrays]
    driver = out / "c" / "driver.c"
    driver.write_text(DRIVER)
    exe = out / "c" / "driver"
    subprocess.run(
        ["cc", "-O2", "-std=c99", "-o", str(exe), str(driver), str(out / "c" / "controller.c"), "-lm"], check=True
    )
    per = np.array([float(x) for x in subprocess.run([str(exe)], capture_output=True, text=True).stdout.split()])
    return {
        "neighbours": len(near),
        "onnx_iobinding": _timed(bound.run),
        "onnx_iobinding_at_20hz": _cold(bound.run),
        "onnx_session_run": _timed(lambda: controller.step(*arrays)),
        "c_ctypes": _timed(lambda: c.step(*c_arrays)),
        "c_native": {"median_us": float(np.median(per) / 1e3), "p99_us": float(np.percentile(per, 99) / 1e3)},
    }


def robot_start(model: Path, starts: int = 5) -> dict:
    endpoint = free_endpoint()
    link = WorldLink(f"bench-{uuid.uuid4().hex[:8]}", [endpoint])
    times, rss = [], []
    try:
        for _ in range(starts):
            cmd = [
                sys.executable,
                "-m",
                "flockrl.flight.robot",
                "--id",
                "0",
                "--model",
                str(model),
                "--swarm",
                link.keys.swarm,
                "--connect",
                endpoint,
            ]
            started = time.monotonic()
            proc = subprocess.Popen(cmd)
            if link.wait_hellos([0], {0: started}, 30.0):
                raise RuntimeError("the robot did not say hello")
            arrival, info = link.hellos[0]
            times.append(arrival - started)
            rss.append(info["rss_kb"] / 1024)
            link.publish_state(0, 0.0, np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2, np.uint8), end=True)
            proc.wait(10)
    finally:
        link.close()
    return {"start_to_ready_s": times, "median_s": float(np.median(times)), "rss_at_ready_mb": max(rss)}


KEYS = (
    "cost",
    "batched_cost",
    "cost_rel_diff",
    "compute_us",
    "compute_cpu_us",
    "step_us",
    "message_age_ms",
    "message_age_periods",
    "deadline_misses",
    "late_periods",
    "robot_peak_rss_mb",
    "robot_imports_torch",
    "robot_start_s",
    "wall_s",
    "load_avg",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", nargs="?", default=str(DEFAULT))
    parser.add_argument("--out", default="outputs/bench_flight")
    parser.add_argument("--skip-flights", action="store_true")
    parser.add_argument("--robots", type=int, nargs="+", default=[10], help="realtime flights of these many robots")
    parser.add_argument("--rate-hz", type=float, nargs="+", default=[20.0], help="... at these rates")
    parser.add_argument("--seconds", type=float, default=5.0, help="... for this long each")
    args = parser.parse_args()
    out = Path(args.out)
    report = {"cpu": cpu_name(), "cores": os.cpu_count(), "load_before": os.getloadavg()}
    report["inference"] = inference(Path(args.checkpoint), out)
    report["robot"] = robot_start(out / "onnx")
    if not args.skip_flights:
        ten = policy_and_scenario(args.checkpoint, n_agents=10)
        lockstep = Flight(*ten, FlightConfig(steps=200), out_dir=out / "lockstep").run()
        report["lockstep"] = {k: lockstep[k] for k in KEYS}
        report["realtime"] = []
        for robots in args.robots:
            for rate in args.rate_hz:
                flown = policy_and_scenario(args.checkpoint, n_agents=robots)
                name = f"realtime_{robots}_{rate:g}hz"
                config = FlightConfig(mode="realtime", seconds=args.seconds, rate_hz=rate)
                flight = Flight(*flown, config, out_dir=out / name).run()
                report["realtime"].append({"rate_hz": rate, **{k: flight[k] for k in KEYS}})
    report["load_after"] = os.getloadavg()
    print(json.dumps(report, indent=1))
    (out / "bench_flight.json").write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
