"""The on-disk cache of compiled solvers, and the rule that makes it safe to load from.

Libraries live in ``$OCBF_GYM_CACHE/codegen`` (default ``~/.cache/ocbf_gym/codegen``), named by
the hash of their C source, compiler and flags, so one problem compiles once per machine.

**Integrity rule.**  A library is loaded only if it is the one this package wrote: every
library ``X.so`` has a manifest ``X.so.sha256`` holding the SHA-256 of its bytes, written when
it was compiled, and the bytes are hashed again before every load.  A library without a
manifest or whose bytes differ (truncated, overwritten, half-copied) is never handed to the
dynamic loader, which would crash the process (SIGBUS, SIGILL, SIGSEGV) instead of raising;
it is compiled again.  Writes are atomic (a temporary file, then ``os.replace``), and a
compile holds an exclusive lock on ``.X.so.lock`` (POSIX ``flock``), so two processes that
need the same library at once compile it once and neither reads half a file.

**Size.**  At most ``$OCBF_GYM_CACHE_MB`` megabytes (default :data:`CACHE_MB`); the least
recently used libraries go first (:func:`prune_cache`).  ``ocbf-gym cache [--clear]`` shows or
empties it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

try:  # POSIX file locks; elsewhere compiles are not serialised across processes
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "CACHE_MB",
    "PRUNE_GRACE",
    "cache_dir",
    "cache_info",
    "cache_limit_bytes",
    "clear_cache",
    "exclusive",
    "install",
    "is_intact",
    "prune_cache",
]

#: Default size limit of the compiled-solver cache [MB] (``$OCBF_GYM_CACHE_MB`` overrides).
CACHE_MB = 256.0
#: Libraries compiled or loaded less than this long ago [s] are never pruned (another process
#: may be about to load one it has just verified).
PRUNE_GRACE = 600.0
#: Temporary files older than this [s] belong to compiles that never finished.
STALE_AGE = 3600.0

#: Libraries this process has loaded, with the number of MPCs using each (never pruned).
LOADED: dict[str, int] = {}


def cache_dir() -> Path:
    """Directory of compiled generated solvers (``$OCBF_GYM_CACHE`` or ~/.cache/ocbf_gym)."""
    root = os.environ.get("OCBF_GYM_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "ocbf_gym"
    return base / "codegen"


def cache_limit_bytes() -> float:
    """The cache's size limit [bytes]: ``$OCBF_GYM_CACHE_MB`` (warned about if not > 0)."""
    raw = os.environ.get("OCBF_GYM_CACHE_MB")
    if raw is None:
        return CACHE_MB * 1e6
    try:
        mb = float(raw)
    except ValueError:
        mb = float("nan")
    if not mb > 0:  # also NaN
        warnings.warn(
            f"OCBF_GYM_CACHE_MB must be a number > 0, got {raw!r}; using {CACHE_MB:g}",
            RuntimeWarning,
            stacklevel=3,
        )
        return CACHE_MB * 1e6
    return mb * 1e6


def _libraries(folder: Path) -> list[Path]:
    return [p for p in folder.glob("*.so") if not p.name.startswith(".")]


def manifest(lib: Path) -> Path:
    """The file holding the SHA-256 of ``lib``'s bytes."""
    return lib.with_name(lib.name + ".sha256")


def digest(path: Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_intact(lib: Path) -> bool:
    """Whether ``lib`` exists and its bytes are those its manifest records."""
    try:
        recorded = manifest(lib).read_text().strip()
        return len(recorded) == 64 and digest(lib) == recorded
    except OSError:
        return False


@contextlib.contextmanager
def exclusive(lib: Path) -> Iterator[None]:
    """Hold the exclusive lock of ``lib`` (a ``flock`` on ``.<name>.lock`` beside it).

    Lock files are never deleted while the cache is in use: deleting one that another process
    holds would let a third process lock a new file of the same name.
    """
    lib.parent.mkdir(parents=True, exist_ok=True)
    if fcntl is None:  # pragma: no cover
        yield
        return
    with open(lib.with_name(f".{lib.name}.lock"), "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def install(part: Path, lib: Path) -> None:
    """Move the freshly compiled ``part`` to ``lib`` with its manifest (call under the lock).

    The manifest is written first: a reader that sees the new manifest beside the old library
    finds a mismatch, waits for the lock and checks again.
    """
    _write_atomic(manifest(lib), (digest(part) + "\n").encode())
    os.replace(part, lib)


def remove(lib: Path) -> None:
    """Delete a library and its manifest (missing files are fine)."""
    for path in (lib, manifest(lib)):
        with contextlib.suppress(OSError):
            path.unlink()


def cache_info(folder: Path | None = None) -> tuple[Path, int, int]:
    """(directory, number of compiled libraries, their total size [bytes])."""
    folder = cache_dir() if folder is None else Path(folder)
    libs = _libraries(folder) if folder.is_dir() else []
    size = 0
    for lib in libs:
        with contextlib.suppress(OSError):
            size += lib.stat().st_size
    return folder, len(libs), size


def prune_cache(
    folder: Path | None = None, max_bytes: float | None = None, grace: float = PRUNE_GRACE
) -> int:
    """Delete the least recently used libraries until the cache fits ``max_bytes``.

    A library counts as used when it is compiled or loaded (its modification time is set
    then); libraries this process has loaded, and any used less than ``grace`` seconds ago,
    are kept.  Deleting a library another process has loaded is harmless on POSIX systems (the
    mapping stays valid); the next MPC of that problem compiles it again.

    Returns:
        How many libraries were deleted.
    """
    folder = cache_dir() if folder is None else Path(folder)
    limit = cache_limit_bytes() if max_bytes is None else float(max_bytes)
    entries = []
    for lib in _libraries(folder) if folder.is_dir() else []:
        with contextlib.suppress(OSError):
            st = lib.stat()
            entries.append((st.st_mtime, st.st_size, lib))
    total = sum(e[1] for e in entries)
    removed = 0
    recent = time.time() - grace
    for mtime, size, lib in sorted(entries, key=lambda e: e[0]):
        if total <= limit:
            break
        if LOADED.get(str(lib), 0) > 0 or mtime > recent:
            continue
        try:
            lib.unlink()
        except OSError:
            continue
        with contextlib.suppress(OSError):
            manifest(lib).unlink()
        total -= size
        removed += 1
    return removed


def clear_cache(folder: Path | None = None) -> int:
    """Delete every compiled library of the cache not loaded by this process; their count.

    Temporary files of compiles that never finished (older than :data:`STALE_AGE`) go too.
    """
    folder = cache_dir() if folder is None else Path(folder)
    removed = prune_cache(folder, max_bytes=0, grace=0.0)
    if folder.is_dir():
        remove_stale(folder)
        for sha in folder.glob("*.so.sha256"):  # manifests whose library is gone
            if not sha.with_name(sha.name[: -len(".sha256")]).exists():
                with contextlib.suppress(OSError):
                    sha.unlink()
    return removed


def remove_stale(folder: Path, age: float = STALE_AGE) -> None:
    """Delete temporary files of compiles that never finished (a process that exited)."""
    now = time.time()
    for path in folder.glob(".*"):
        if path.name.endswith(".lock"):
            continue
        try:
            if now - path.stat().st_mtime > age:
                path.unlink()
        except OSError:
            pass


def touch(lib: Path) -> None:
    """Mark ``lib`` as recently used (pruning keeps it longest)."""
    with contextlib.suppress(OSError):
        os.utime(lib)
