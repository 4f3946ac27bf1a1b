"""flockrl-export and flockrl-fly as a user runs them, and the live view of flockrl-eval."""

from __future__ import annotations

import asyncio
import hashlib
import json
import socket
import struct
import subprocess
import time

import websockets

from tests.cli import BIN, run
from tests.flight_support import TRAINED

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def test_export_writes_onnx_or_c_with_the_manifest_and_refuses_bad_options(tmp_path):
    run("flockrl-export", f"checkpoint={TRAINED}", "comms.message_dtype=float16", f"hydra.run.dir={tmp_path / 'onnx'}")
    manifest = json.loads((tmp_path / "onnx" / "model" / "manifest.json").read_text())
    assert manifest["format"] == "onnx" and manifest["message"]["bytes"] == 24  # K = 3, float16
    assert manifest["source"]["scenario"] == "random_flock" and len(manifest["source"]["sha256"]) == 64
    proc = run("flockrl-export", f"checkpoint={TRAINED}", "export.format=c", f"hydra.run.dir={tmp_path / 'c'}")
    assert (tmp_path / "c" / "model" / "controller.c").is_file() and "controller.c" in proc.stdout
    again = run("flockrl-export", f"checkpoint={TRAINED}", "export.format=c", f"hydra.run.dir={tmp_path / 'c'}")
    assert "holds this export: nothing to do" in again.stdout
    summary = tmp_path / "c" / "export.json"  # its SHA-256 is in run.json: a damaged one is named
    sealed = json.loads((tmp_path / "c" / "run.json").read_text())
    assert sealed["results"] == hashlib.sha256(summary.read_bytes()).hexdigest()
    summary.write_text(summary.read_text().replace('"model"', '"modell"'))
    damaged = run("flockrl-export", f"checkpoint={TRAINED}", "export.format=c", f"hydra.run.dir={tmp_path / 'c'}",
                  ok=False)  # fmt: skip
    assert damaged.returncode == 2 and f"{summary} is damaged (its SHA-256 is not the one run.json" in damaged.stderr
    out = tmp_path / "model_here"
    out.write_text("a file")  # export.out: checked before any work
    proc = run("flockrl-export", f"checkpoint={TRAINED}", f"export.out={out}", f"hydra.run.dir={tmp_path / 'o'}",
               ok=False)  # fmt: skip
    assert proc.returncode == 2 and f"export.out='{out}' is a file, not a directory" in proc.stderr
    for bad, named in (("export.format=tflite", "export.format='tflite'"), ("trainer.lr=0.1", "trainer.lr")):
        proc = run("flockrl-export", f"checkpoint={TRAINED}", bad, f"hydra.run.dir={tmp_path / 'bad'}", ok=False)
        assert proc.returncode == 2 and named in proc.stderr and "Traceback" not in proc.stderr


def test_fly_flies_robot_processes_and_writes_flight_json_and_an_archive(tmp_path):
    proc = run(
        "flockrl-fly",
        f"checkpoint={TRAINED}",
        "fly.robots=5",
        "fly.steps=30",
        "record.enabled=true",  # flockrl-fly reads record.enabled only
        f"hydra.run.dir={tmp_path}",
    )
    flight = json.loads((tmp_path / "flight.json").read_text())
    assert flight["mode"] == "lockstep" and flight["robots"] == 5 and flight["steps"] == 30
    assert flight["cost_rel_diff"] <= 1e-3 and flight["robot_imports_torch"] is False
    assert "lockstep flight of 5 robot processes, 30 periods" in proc.stdout
    info = run("flockrl-archive", "info", str(tmp_path / "flight.mcap"))
    assert "flight/lockstep" in info.stdout
    for bad, named in (
        ("fly.kill_at={12:5}", "fly.kill_at"),  # robot 12 of 10: refused in either form of the dict
        ("fly.mode=fast", "fly.mode"),
        ("fly.robots=1", "fly.robots"),
    ):
        proc = run("flockrl-fly", f"checkpoint={TRAINED}", bad, f"hydra.run.dir={tmp_path / 'bad'}", ok=False)
        assert proc.returncode == 2 and named in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _first_scene(port: int, deadline: float) -> bytes:
    while True:  # the app takes a few seconds to start its server
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        while True:
            message = json.loads(await asyncio.wait_for(ws.recv(), 30))
            if message["op"] == "advertise":
                scene = [c for c in message["channels"] if c["topic"] == "/flockrl/scene"]
                if scene:
                    break
        subscribe = {"op": "subscribe", "subscriptions": [{"id": 1, "channelId": scene[0]["id"]}]}
        await ws.send(json.dumps(subscribe))
        while True:
            data = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(data, bytes) and data[0] == 1 and struct.unpack_from("<I", data, 1)[0] == 1:
                return data[13:]


def test_an_evaluation_is_watched_live_by_a_websocket_client(tmp_path):
    port = _free_port()
    app = subprocess.Popen(
        [
            str(BIN / "flockrl-eval"),
            "policy=local_expert",
            "eval.baselines=[]",
            "viewer=foxglove",
            f"viewer.port={port}",
            "viewer.max_hz=200",
            "env.compile=false",
            "scenario.n_agents=20",
            "scenario.max_steps=3000",
            "eval.episodes=2",
            "record=off",
            f"hydra.run.dir={tmp_path}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        scene = asyncio.run(_first_scene(port, time.monotonic() + 60))
    finally:
        out, err = app.communicate(timeout=300)
    assert app.returncode == 0, err[-2000:]
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    update.ParseFromString(scene)
    assert len(update.entities[0].lines[0].points) == 2 * 20  # a velocity line per agent
    assert f"viewer: ws://127.0.0.1:{port}" in out
