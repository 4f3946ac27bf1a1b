"""The live view: the flock streamed to Foxglove through foxglove-sdk's WebSocket server.

:class:`LiveView` serves the archive's own view topics with the archive's own encoders
(:mod:`flockrl.archive.foxglove`): ``/flockrl/agents`` (``foxglove.PointCloud``: x, y, speed),
``/flockrl/scene`` (``foxglove.SceneUpdate``: velocity lines and communication links, drawn for
every k-th agent above 1000 agents, as the archive does) and ``/flockrl/metrics`` (JSON). Open
Foxglove, "Open connection", ``ws://<host>:<port>``.

Two ways in: :meth:`LiveView.show` per step (the flight's world calls it each period; an app's
loop can too), or the view itself as a TorchRL collector ``postproc`` (``LiveView(...)`` is
callable on a batch ``[B, T]`` or ``[B]``: it shows the newest step of one flock and passes the
batch on). Frames are sent at most ``max_hz`` times a second of wall clock: a screen shows no
more, and the encoders then cost nothing between frames.
"""

from __future__ import annotations

import time

import foxglove
import numpy as np
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap_protobuf.schema import build_file_descriptor_set
from tensordict import TensorDictBase

from flockrl.archive import foxglove as view
from flockrl.archive import schemas
from flockrl.errors import require
from flockrl.keys import POSITION, STEP_COUNT, VELOCITY

LIVE_METRICS_SCHEMA = {
    "title": "flockrl.LiveMetrics",
    "type": "object",
    "properties": {
        "step": {"type": ["integer", "null"]},
        "velocity_variance": {"type": "number", "description": "the flock's cost now"},
        "mean_speed": {"type": "number"},
        "links": {"type": "integer", "description": "communication links drawn"},
    },
}


def _protobuf_channel(topic: str, message, context) -> foxglove.Channel:
    schema = foxglove.Schema(
        name=message.DESCRIPTOR.full_name,
        encoding="protobuf",
        data=build_file_descriptor_set(message).SerializeToString(),
    )
    return foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=context)


class LiveView:
    """A WebSocket server showing one flock live; see the module docstring.

    Args:
        radius: the communication radius R (m) the links are drawn at.
        host, port: where the server listens (port 0: a free one, then see :attr:`port`).
        max_hz: frames per second of wall clock, at most (0: every call).
        flock: as a collector postproc, which flock of the batch is shown.
    """

    def __init__(
        self,
        radius: float = 1.0,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        max_hz: float = 30.0,
        flock: int = 0,
        name: str = "flockrl",
    ):
        require(isinstance(port, int) and 0 <= port < 65536, "port", port, "a TCP port in [0, 65535]")
        require(max_hz >= 0, "max_hz", max_hz, "a rate >= 0 (0: every call)")
        require(radius > 0, "radius", radius, "a radius > 0 m")
        self.radius, self.max_hz, self.flock = radius, max_hz, flock
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.port = self.server.port
        self.agents = _protobuf_channel(schemas.AGENTS_TOPIC, PointCloud, self.context)
        self.scene = _protobuf_channel(schemas.SCENE_TOPIC, SceneUpdate, self.context)
        self.metrics = foxglove.Channel(
            schemas.METRICS_TOPIC, schema=LIVE_METRICS_SCHEMA, message_encoding="json", context=self.context
        )
        self._last = -float("inf")
        self.frames = 0

    def show(
        self, position: np.ndarray, velocity: np.ndarray, *, period: int | None = None, timestamp_ns: int | None = None
    ) -> bool:
        """Send the flock ``[N, 2]`` as it is now, unless a frame went out less than 1 / max_hz ago.
        Returns whether it was sent."""
        now = time.monotonic()
        if self.max_hz and now - self._last < 1.0 / self.max_hz:
            return False
        self._last = now
        position = np.asarray(position, np.float32)
        velocity = np.asarray(velocity, np.float32)
        stamp = time.time_ns() if timestamp_ns is None else timestamp_ns
        stride = view.view_stride(len(position))
        links = view.shown_links(next(view.communication_links(position[None], self.radius)), stride)
        self.agents.log(view.point_cloud(stamp, position, velocity), log_time=stamp)
        self.scene.log(view.scene_update(stamp, position, velocity, links, stride), log_time=stamp)
        spread = velocity - velocity.mean(0)
        self.metrics.log(
            {
                "step": period,
                "velocity_variance": float((spread * spread).sum(-1).mean()),
                "mean_speed": float(view.mean_norm(velocity[None])[0]),
                "links": int(len(links)),
            },
            log_time=stamp,
        )
        self.frames += 1
        return True

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """A collector ``postproc``: show the newest step of flock :attr:`flock`, pass the batch on."""
        step = batch[self.flock]
        if step.batch_dims:  # [T]: the newest step
            step = step[-1]
        period = int(step[STEP_COUNT]) if STEP_COUNT in step.keys() else None
        self.show(step[POSITION].detach().cpu().numpy(), step[VELOCITY].detach().cpu().numpy(), period=period)
        return batch

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
