"""The MCAP archive: every collected trajectory recorded as it is collected, replayable as a
dataset, viewable in Foxglove.

Writing: :class:`ArchiveWriter` opens a file; :meth:`ArchiveWriter.recorder` gives a TorchRL
collector ``postproc`` that records each batch and passes it on. Reading: :func:`iter_episodes`,
:func:`read_archive` (a TensorDict ``[E, T]``), :func:`load_into_buffer` (a TorchRL replay
buffer), with filters by episode, scenario, source and time. Checking: :func:`archive_info` and
:func:`validate_archive`, also as ``flockrl-archive info|validate PATH``.

Topics: ``/flockrl/training`` (``flockrl.TrainingStep``, protobuf: per step and flock, positions,
velocities, the executed action, the expert's label, the aggregation history, reward, done,
episode, step, beta and which policy acted), ``/flockrl/episodes`` (JSON, one record per complete
episode), and for Foxglove ``/flockrl/agents`` (``foxglove.PointCloud``: x, y, speed),
``/flockrl/scene`` (``foxglove.SceneUpdate``: velocity lines and communication links) and
``/flockrl/metrics`` (JSON, per step, for the Plot panel).
"""

from flockrl.archive.check import archive_info, validate_archive
from flockrl.archive.reader import ArchiveDamageWarning, CorruptArchive, iter_episodes, load_into_buffer, read_archive
from flockrl.archive.writer import ArchiveWriter, Recorder

__all__ = [
    "ArchiveDamageWarning",
    "ArchiveWriter",
    "CorruptArchive",
    "Recorder",
    "archive_info",
    "iter_episodes",
    "load_into_buffer",
    "read_archive",
    "validate_archive",
]
