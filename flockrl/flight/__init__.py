"""flight: a trained flockrl controller flown as one process per robot over a real transport.

* :mod:`~flockrl.flight.export`: a checkpoint's per-agent step of Algorithm 1 as a standalone
  model (ONNX, or a dependency-free C file) with a JSON manifest (:mod:`~flockrl.flight.manifest`).
* :mod:`~flockrl.flight.controller`: that ONNX model run by onnxruntime, on numpy arrays.
* :mod:`~flockrl.flight.wire`: the byte layout of every message on the transport.
* :mod:`~flockrl.flight.transport`: eclipse-zenoh sessions, key expressions, endpoints.
* :mod:`~flockrl.flight.robot`: the robot process (numpy, onnxruntime and zenoh only).
* :mod:`~flockrl.flight.world`: the stand-in for physics and motion capture, :class:`~flockrl.flight.world.Flight`,
  flown as :mod:`~flockrl.flight.plan`'s ``FlightConfig`` says (:mod:`~flockrl.flight.fleet`: its
  transport and robot processes; :mod:`~flockrl.flight.flightlog`: its archive and flight.json).
* :mod:`~flockrl.flight.live`: the scene streamed to Foxglove over its WebSocket protocol.

This package's ``__init__`` imports nothing: the robot process must not pull in torch.
"""
