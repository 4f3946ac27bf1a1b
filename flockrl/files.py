"""The files a run writes and reads back: written whole or not at all, checked before they are
written to, and read back only once their checksums check. Torch-free.

**Writing.** :func:`write_atomically` writes a temporary file, syncs it and renames it into
place: a failure at any point (a full disk, a failing fsync or rename, a kill) leaves the file
as it was, and ends in one line saying what is intact (:func:`cannot_write`). Every system call
of the write path goes through this module's :func:`write`, :func:`fsync` and :func:`replace`,
one seam: the tests replace them to fail a call (ENOSPC, EIO) without ``LD_PRELOAD``.
:class:`Output` is a file written through the same seam (the archive's).

**Paths.** :func:`writable` checks, before any work, that a file can be written where an option
says (its folder exists or can be made, and is a folder one can write in), naming the option.
:func:`find` searches a folder tree following symbolic links (a folder of linked runs is a folder
of runs), each real folder once.

**Reading back.** Two kinds of checksum, each verified before anything is used:

* ``torch.save`` files (``checkpoint.pt``, the replay files) are zip archives whose every record
  carries its CRC-32 (torch writes them); :func:`zip_damage` checks them all and the layout of the
  archive, where ``torch.load`` reads through damaged bytes without noticing;
* JSON files (``run.json``) carry the SHA-256 of their content (:func:`seal`, :func:`unseal`);
  a file may also be named with its SHA-256 by another (a checkpoint names its replay files so,
  ``run.json`` the run's ``results.json``): :func:`digest`.

A file written by a flockrl that checked no files has no checksum: it is read unverified
(:func:`unseal` says so), never refused for that alone.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

from flockrl.errors import BadInput

#: Where a sealed JSON file keeps the SHA-256 of the rest of its content.
SEAL = "sha256"
#: The kernel's pseudo file systems: their symbolic links are not followed.
SPECIAL = ("/proc/", "/sys/", "/dev/")
#: Errors of a disk that is full (or of a file that may not grow): freeing space helps.
FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


# ---------------------------------------------------------------------------- the seam
def write(file, data) -> None:
    """Write ``data`` to an open binary file (the write path's one write)."""
    file.write(data)


def fsync(file) -> None:
    """Flush an open file and sync it to the disk (the write path's one fsync)."""
    file.flush()
    os.fsync(file.fileno())


def replace(source: Path, target: Path) -> None:
    """Rename ``source`` over ``target`` (the write path's one rename)."""
    os.replace(source, target)


def write_atomically(path: Path, data: bytes, intact: str = "") -> None:
    """``data`` into ``path`` through a synced temporary file renamed into place.

    Args:
        path (Path): the file to write.
        data (bytes): its whole content.
        intact (str, optional): what a failure leaves intact, said after the error (the previous
            checkpoint, say). Defaults to ``""``: nothing is said.

    On an ``OSError`` the temporary file is removed, ``path`` is as it was, and the error is the
    one line of :func:`cannot_write`.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "run.json"
        >>> write_atomically(path, b"{}")
        >>> path.read_bytes()
        b'{}'
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as file:
            write(file, data)
            fsync(file)
        replace(tmp, path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise cannot_write(path, error, intact) from None


def cannot_write(path: Path, error: OSError, intact: str = "") -> BadInput:
    """The one line a failed write of ``path`` ends in: why, what helps (space, where the disk is
    full; else the disk itself) and, where given, what is ``intact``."""
    advice = "free some space" if error.errno in FULL else "check the disk"
    return BadInput(f"cannot write {path} ({why(error)}): {advice}" + (f"; {intact}" if intact else ""))


def sync_directory(path: Path) -> None:
    """The renames in ``path`` on disk (where the platform lets a directory be synced)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Output:
    """A binary file being written through the seam (what MCAP's writer writes into)."""

    def __init__(self, path: Path):
        self._file = open(path, "wb")

    def write(self, data) -> int:
        write(self._file, data)
        return len(data)

    def tell(self) -> int:
        return self._file.tell()

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def why(error: OSError) -> str:
    """An OSError as a user reads it: ``No space left on device``."""
    return error.strerror or str(error)


# ---------------------------------------------------------------------------- paths
def writable(path: str | Path, option: str, *, folder: bool = False) -> Path:
    """Check that ``path`` can be written (``folder``: made and written in), creating the
    folders it needs; a one-line :class:`BadInput` naming ``option`` where it cannot."""
    path = Path(path)
    target = path if folder else path.parent
    if not folder and path.is_dir():
        raise BadInput(f"{option}={str(path)!r} is a directory: give a file")
    if folder and path.exists() and not path.is_dir():
        raise BadInput(f"{option}={str(path)!r} is a file, not a directory: give a directory")
    blocking = next((a for a in (target, *target.parents) if a.exists()), None)
    if blocking is not None and not blocking.is_dir():
        raise BadInput(f"{option}={str(path)!r} cannot be created ({blocking} is a file): give another {option}")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise BadInput(f"{option}={str(path)!r} cannot be created ({why(error)}): give another {option}") from None
    if not os.access(target, os.W_OK | os.X_OK):
        raise BadInput(
            f"{option}={str(path)!r} cannot be written (permission denied in {target}): give another {option}"
        )
    return path


def find(folder: Path, name: str) -> list[Path]:
    """Every file called ``name`` (a glob pattern) under ``folder``, symbolic links followed:
    each real folder searched once, never a link back to a folder above ``folder`` (a loop), nor
    the links of the kernel's pseudo file systems (``/proc/self/cwd``), sorted."""
    start = os.path.realpath(folder)
    above = {start} | {str(p) for p in Path(start).parents}
    found, seen = [], set()
    for top, dirs, _ in os.walk(folder, followlinks=True):
        real = os.path.realpath(top)
        if real in seen or (real in above and real != start):
            dirs[:] = []
            continue
        seen.add(real)
        special = real.startswith(SPECIAL)  # /proc/self/cwd and the like are no folder of runs
        dirs[:] = sorted(
            d
            for d in dirs
            if os.path.realpath(os.path.join(top, d)) not in above
            and not (special and os.path.islink(os.path.join(top, d)))
        )
        found += [p for p in Path(top).glob(name) if p.is_file()]
    return sorted(found)


# ------------------------------------------------------------------------ checksums
def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def zip_damage(data: bytes) -> str | None:
    """What is damaged in the zip archive ``data`` (a ``torch.save`` file), or None when every
    record's CRC-32 and the archive's layout check. A record with no CRC (written with torch's
    ``compute_crc32`` off) is not checked."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            for info in archive.infolist():
                if info.CRC == 0 and info.file_size:
                    continue
                with archive.open(info) as record:
                    while record.read(1 << 20):
                        pass
    except zipfile.BadZipFile as err:
        if "Bad CRC-32" in str(err):
            return "the CRC-32 of its record " + str(err).rsplit(" ", 1)[-1] + " does not check"
        return f"its zip layout does not read: {err} (cut short or overwritten)"
    except (OSError, EOFError, ValueError, NotImplementedError, RuntimeError) as err:  # zipfile's other complaints
        return f"its layout does not read ({type(err).__name__}: {err})"
    return None


def _canonical(content: dict) -> bytes:
    return json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def seal(content: dict) -> str:
    """``content`` as JSON with the SHA-256 of its canonical form under :data:`SEAL`."""
    return json.dumps({**content, SEAL: digest(_canonical(content))}, indent=1, allow_nan=False)


def unseal(text: str) -> tuple[dict, bool | None]:
    """The content of a JSON file :func:`seal` wrote, and whether it verified: True (its
    checksum checks), None (it has none: an older flockrl wrote it); damage raises ``ValueError``."""
    content = json.loads(text)
    if not isinstance(content, dict):
        raise ValueError("not a JSON object")
    if SEAL not in content:
        return content, None
    sealed = content.pop(SEAL)
    if sealed != digest(_canonical(content)):
        raise ValueError("its SHA-256 does not check: the file was changed or damaged")
    return content, True
