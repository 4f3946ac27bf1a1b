"""The live view: a real WebSocket client (Foxglove's subprotocol) receives the scene."""

from __future__ import annotations

import asyncio
import json
import struct

import numpy as np
import pytest
import torch
import websockets
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from tensordict import TensorDict

from flockrl.errors import BadInput
from flockrl.flight.live import LiveView

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


async def _receive(view: LiveView, topics: list[str], show) -> dict[str, bytes]:
    """Subscribe to ``topics``, call ``show()`` until a message of each arrived; topic -> payload."""
    async with websockets.connect(f"ws://127.0.0.1:{view.port}", subprotocols=SUBPROTOCOLS) as ws:
        channels = {}
        while not set(topics) <= set(channels):
            message = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if message["op"] == "advertise":
                channels |= {c["topic"]: c for c in message["channels"]}
        ids = {k + 1: channels[t]["id"] for k, t in enumerate(topics)}
        await ws.send(
            json.dumps({"op": "subscribe", "subscriptions": [{"id": k, "channelId": c} for k, c in ids.items()]})
        )
        got = {}
        for _ in range(200):
            show()
            try:
                data = await asyncio.wait_for(ws.recv(), 0.05)
            except asyncio.TimeoutError:
                continue
            if isinstance(data, bytes) and data[0] == 1:  # opcode 1: message data
                subscription = struct.unpack_from("<I", data, 1)[0]
                got[topics[subscription - 1]] = data[13:]  # after opcode, subscription id, u64 timestamp
            if len(got) == len(topics):
                return got
    raise AssertionError(f"only {sorted(got)} arrived")


@pytest.mark.fast
def test_a_websocket_client_receives_points_velocities_and_links():
    position = np.array([[0, 0], [0.5, 0], [3, 3]], np.float32)  # one link: 0-1
    velocity = np.array([[1, 0], [0, 1], [0, 0]], np.float32)
    with LiveView(radius=1.0, port=0, max_hz=0) as view:
        got = asyncio.run(
            _receive(
                view,
                ["/flockrl/agents", "/flockrl/scene", "/flockrl/metrics"],
                lambda: view.show(position, velocity, period=3),
            )
        )
    cloud = PointCloud()
    cloud.ParseFromString(got["/flockrl/agents"])
    points = np.frombuffer(cloud.data, np.float32).reshape(-1, 3)
    np.testing.assert_array_equal(points[:, :2], position)
    scene = SceneUpdate()
    scene.ParseFromString(got["/flockrl/scene"])
    velocity_lines, links = scene.entities[0].lines
    assert len(velocity_lines.points) == 6 and list(links.indices) == [0, 1]
    assert json.loads(got["/flockrl/metrics"])["step"] == 3


@pytest.mark.fast
def test_large_flocks_draw_every_kth_agent_and_frames_are_rate_limited():
    rng = np.random.default_rng(0)
    position = rng.uniform(0, 60, (2500, 2)).astype(np.float32)
    with LiveView(radius=1.0, port=0, max_hz=0) as view:
        got = asyncio.run(_receive(view, ["/flockrl/scene"], lambda: view.show(position, np.zeros_like(position))))
    scene = SceneUpdate()
    scene.ParseFromString(got["/flockrl/scene"])
    assert len(scene.entities[0].lines[0].points) == 2 * 834  # agents 0, 3, 6, ... as the archive's view
    with LiveView(port=0, max_hz=5) as slow:
        sent = [slow.show(position[:10], position[:10]) for _ in range(20)]
        assert sent[0] and not any(sent[1:])


@pytest.mark.fast
def test_as_a_collector_postproc_it_shows_the_newest_step_and_passes_the_batch_on():
    batch = TensorDict(
        {
            "privileged": TensorDict(
                {"position": torch.rand(2, 4, 5, 2), "velocity": torch.rand(2, 4, 5, 2)}, [2, 4, 5]
            ),
            "step_count": torch.arange(4).expand(2, 4).unsqueeze(-1),
        },
        [2, 4],
    )
    with LiveView(port=0, max_hz=0) as view:
        assert view(batch) is batch and view.frames == 1
    with pytest.raises(BadInput, match="port=70000"):
        LiveView(port=70000)


def test_a_flight_shows_every_period(tmp_path):
    from flockrl.flight.plan import FlightConfig
    from flockrl.flight.world import Flight
    from tests.flight_support import flown

    with LiveView(radius=1.0, port=0, max_hz=0) as view:
        summary = Flight(*flown(n_agents=3), FlightConfig(steps=20), out_dir=tmp_path, live=view).run()
    assert view.frames == summary["steps"] == 20
