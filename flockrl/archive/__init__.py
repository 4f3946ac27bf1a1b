"""The MCAP archive: every collected trajectory recorded as it is collected, replayable as a
dataset, viewable in Foxglove.

Writing: :class:`ArchiveWriter` (``writer.py``) opens a file; :meth:`ArchiveWriter.recorder`
gives a :class:`Recorder` (``recorder.py``), a TorchRL collector ``postproc`` that records each
batch and passes it on; ``foxglove.py`` encodes the view. Reading (``reader.py``, through
``scan.py``, which recovers every intact chunk of a damaged file): :func:`iter_episodes`,
:func:`read_archive` (a TensorDict ``[E, T]``), :func:`load_into_buffer` (a TorchRL replay
buffer), with filters by episode, scenario, source and time. Checking (``check.py``):
:func:`archive_info` and :func:`validate_archive`. Watching (``render.py``):
:func:`flockrl.archive.render.render_episode`. All of it also as
``flockrl-archive info|validate|render PATH``.

Topics: ``/flockrl/training`` (``flockrl.TrainingStep``, protobuf: per step and flock, positions,
velocities, the executed action, the expert's label, the aggregation history, reward, done,
episode, step, beta and which policy acted), ``/flockrl/episodes`` (JSON, one record per complete
episode), and for Foxglove ``/flockrl/agents`` (``foxglove.PointCloud``: x, y, speed),
``/flockrl/scene`` (``foxglove.SceneUpdate``: velocity lines and communication links) and
``/flockrl/metrics`` (JSON, per step, for the Plot panel).
"""

from flockrl.archive.check import archive_info, validate_archive
from flockrl.archive.reader import ArchiveDamageWarning, iter_episodes, load_into_buffer, read_archive
from flockrl.archive.recorder import Recorder
from flockrl.archive.records import CorruptArchive
from flockrl.archive.writer import ArchiveWriter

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
