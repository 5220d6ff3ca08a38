"""The results file of a sweep: JSON lines, one writer at a time, a lock per record.

A *record* is a line holding a JSON object with a string ``"key"``.  The rules:

- **One writer at a time.**  A :class:`ResultsWriter` holds an exclusive ``flock`` on the
  sidecar ``<file>.lock`` for as long as it is open; a second writer is refused at once with
  :class:`ResultsFileBusy` naming the process that holds it.  Refused, not queued: a sweep can
  run for hours, and a second one that waited would look hung and, once its turn came, find
  its episodes done.  Run it again when the first has finished: it resumes.  The lock is on a
  sidecar and not on the results file because compaction replaces the results file, and a
  lock on a replaced file no longer excludes anyone.  The kernel drops the lock when its
  process dies, so a killed sweep leaves no stale lock; the sidecar itself stays (removing it
  would let two writers lock two different files).
- **Locked and flushed per record.**  Each record is one ``write`` to the file opened for
  appending, under an exclusive ``flock`` of the results file, and is in the operating system's
  hands before :meth:`ResultsWriter.append` returns (flushed, not ``fsync``-ed: a killed
  process loses nothing it reported; a power cut is not covered).  :func:`load_results` reads
  under a shared lock, so a reader never sees half a record of a live sweep.
- **Bad lines are skipped, then compacted.**  A line that is not a record (a torn write,
  stray text, ``{"foo": 1}``, ``[1, 2]``) is skipped with a ``RuntimeWarning`` naming its line
  number.  A writer reading the file (:meth:`ResultsWriter.records`) moves such lines to
  ``<file>.malformed`` (appended, so nothing is destroyed) and replaces the file atomically
  (a temporary file, ``fsync``, then ``os.replace``) with one holding only its records, each
  ending with a newline, so a bad line warns once and not on every later load.

Without ``fcntl`` (Windows) nothing is locked.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = ["ResultsFileBusy", "ResultsWriter", "load_results"]


class ResultsFileBusy(RuntimeError):
    """A results file is being written by another sweep."""


_SHARED, _EXCLUSIVE, _NOW, _UNLOCK = (
    (fcntl.LOCK_SH, fcntl.LOCK_EX, fcntl.LOCK_NB, fcntl.LOCK_UN) if fcntl else (0, 0, 0, 0)
)


def _flock(fd: int, operation: int) -> None:
    """``flock(fd, operation)``; nothing without ``fcntl``."""
    if fcntl is not None:
        fcntl.flock(fd, operation)


@dataclass(frozen=True)
class _Scan:
    """A results file, line by line.

    Attributes:
        records: the records, in file order.
        lines: the record lines as they are in the file (bytes, without their newline).
        bad: ``(line number, line)`` of each line that is not a record (1-based).
        terminated: the file is empty or ends with a newline.
    """

    records: list[dict[str, Any]]
    lines: list[bytes]
    bad: list[tuple[int, bytes]]
    terminated: bool


def _not_a_record(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """(record, "") for a record line, else (None, why it is not one)."""
    try:
        value = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"not JSON: {exc}"
    if not isinstance(value, dict):
        return None, f"a JSON {type(value).__name__}, expected an object"
    if not isinstance(value.get("key"), str):
        return None, "a JSON object without a string 'key', not a sweep record"
    return value, ""


def _scan(path: Path, stacklevel: int) -> _Scan:
    """Read ``path`` under a shared lock; warn once per line that is not a record."""
    try:
        fh = path.open("rb")
    except FileNotFoundError:
        return _Scan([], [], [], True)
    with fh:
        _flock(fh.fileno(), _SHARED)
        data = fh.read()
    records, lines, bad = [], [], []
    for n, raw in enumerate(data.split(b"\n"), 1):
        if not raw.strip():
            continue
        rec, why = _not_a_record(raw)
        if rec is None:
            bad.append((n, raw))
            warnings.warn(
                f"{path}:{n}: skipping a malformed line ({why})", RuntimeWarning, stacklevel
            )
        else:
            records.append(rec)
            lines.append(raw)
    return _Scan(records, lines, bad, not data or data.endswith(b"\n"))


def load_results(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Records of a results file (none if it does not exist), in file order; a line that is
    not a record (e.g. a torn last line of an interrupted write) is skipped with a
    ``RuntimeWarning`` naming its line number."""
    return _scan(Path(path), stacklevel=3).records


class ResultsWriter:
    """The one writer of a results file (a context manager; see the module's rules).

    Args:
        path: the results file (created, with its folder, if missing).

    Raises:
        ResultsFileBusy: another writer has the file open (the message names its process).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock_fd = os.open(f"{self.path}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        self._fd: int | None = None
        try:
            _flock(self._lock_fd, _EXCLUSIVE | _NOW)
        except BlockingIOError:
            holder = os.read(self._lock_fd, 32).decode(errors="replace").strip()
            os.close(self._lock_fd)
            raise ResultsFileBusy(
                f"{self.path} is in use by another sweep (process {holder or 'unknown'}); "
                "run this sweep again when that one has finished (it resumes), or write to "
                "another results file (out=)"
            ) from None
        os.ftruncate(self._lock_fd, 0)  # the holder's pid, for the message of a refusal
        os.write(self._lock_fd, f"{os.getpid()}\n".encode())

    def records(self) -> list[dict[str, Any]]:
        """The file's records, after compacting it if it holds lines that are not records or
        lacks its final newline."""
        scan = _scan(self.path, stacklevel=4)
        if scan.bad or not scan.terminated:
            self._compact(scan)
        return scan.records

    def _compact(self, scan: _Scan) -> None:
        """Move the bad lines to ``<file>.malformed``, then atomically replace the file by its
        record lines (first the copy, then the replacement: a crash in between loses
        nothing)."""
        if scan.bad:
            rejected = Path(f"{self.path}.malformed")
            with rejected.open("ab") as fh:
                fh.write(b"".join(raw + b"\n" for _, raw in scan.bad))
                fh.flush()
                os.fsync(fh.fileno())
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(b"".join(raw + b"\n" for raw in scan.lines))
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, self.path.stat().st_mode & 0o7777)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        if scan.bad:
            numbers = ", ".join(str(n) for n, _ in scan.bad)
            warnings.warn(
                f"{self.path}: moved {len(scan.bad)} malformed line(s) (line {numbers}) to "
                f"{rejected} and rewrote the file without them",
                RuntimeWarning,
                stacklevel=4,
            )

    def append(self, record: dict[str, Any]) -> None:
        """Write ``record`` as one line, under the file's lock, and flush it."""
        if self._fd is None:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        data = memoryview((json.dumps(record) + "\n").encode())
        _flock(self._fd, _EXCLUSIVE)
        try:
            while data:
                data = data[os.write(self._fd, data) :]
        finally:
            _flock(self._fd, _UNLOCK)

    def close(self) -> None:
        """Close the file and release the writer's lock (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock_fd >= 0:
            _flock(self._lock_fd, _UNLOCK)  # explicitly: forked pool workers share the descriptor
            os.close(self._lock_fd)
            self._lock_fd = -1

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
