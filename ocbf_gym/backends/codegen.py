"""Generated C code: from a CasADi ``Function`` to a compiled, verified, loaded ``external``.

:func:`load_generated` is the whole path: generate the C source of the solver and of the
functions that go with it (in memory), compile it into the cache unless an intact copy is there
(:mod:`ocbf_gym.backends.cache`), load it with ``casadi.external`` and check each companion
function against its interpreted original on seeded random inputs.  It runs *before* an MPC's
first solve, so a problem always runs the same implementation: results never depend on when a
compile finished or on what the cache held.  Anything that goes wrong (no compiler, a failed
compile, a library that will not load or disagrees) gives one warning and ``None``: the caller
runs interpreted.  Compiling is logged at INFO level on the ``"ocbf_gym"`` logger.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from . import cache

__all__ = [
    "CFLAGS",
    "OPT_LEVEL",
    "OPT_LEVELS",
    "GeneratedSource",
    "compile_source",
    "generate_source",
    "load_generated",
    "opt_level",
]

log = logging.getLogger("ocbf_gym")

#: Memory slots of a generated function: every ``external`` object and every buffer of one
#: loaded library checks one out of a static pool (CasADi's default pool has one slot, and a
#: second MPC of the same problem would crash).
MAX_NUM_THREADS = 512
#: Compiler flags besides the optimisation level (part of the library's name, as the level is:
#: other flags, another library).
CFLAGS = ("-fPIC", "-shared", f"-DCASADI_MAX_NUM_THREADS={MAX_NUM_THREADS}")
#: Default optimisation level of the generated code (``$OCBF_GYM_OPT`` overrides).
OPT_LEVEL = "-O2"
#: The levels ``$OCBF_GYM_OPT`` may name.
OPT_LEVELS = ("-O0", "-O1", "-O2", "-O3", "-Os", "-Og")
#: Most MPCs of one process that share one loaded library (each takes <= 3 slots); the next
#: one loads a private copy of the library, with a pool of its own.
MAX_SHARERS = MAX_NUM_THREADS // 4
#: Random points on which each loaded companion function must equal its original.
VERIFY_POINTS = 3

_LOCK = threading.Lock()  # one compile at a time per process (the machines are small)


@dataclass(frozen=True)
class GeneratedSource:
    """C source of a solver and its companions, the cache path of its library, and the flags
    (beyond :data:`CFLAGS`) it is compiled and linked with."""

    name: str
    text: bytes
    lib: Path
    cc: str
    flags: tuple[str, ...] = ()
    opt: str = OPT_LEVEL


def find_compiler() -> str | None:
    """``$CC``, else the first of cc, gcc, clang on the ``PATH``; None if there is none."""
    cc = os.environ.get("CC")
    for cand in ([cc] if cc else []) + ["cc", "gcc", "clang"]:
        if cand and shutil.which(cand):
            return cand
    return None


def opt_level() -> str:
    """The optimisation level generated code is compiled at: ``$OCBF_GYM_OPT`` if set, else
    :data:`OPT_LEVEL`.

    ``-Og`` compiles a generated SQP about twice as fast as ``-O2`` (the test suite's choice:
    it checks answers, which do not depend on the level, not speed); ``-O2`` runs it faster.

    Raises:
        ValueError: for a value not in :data:`OPT_LEVELS`.
    """
    raw = os.environ.get("OCBF_GYM_OPT", "").strip()
    if not raw:
        return OPT_LEVEL
    if raw not in OPT_LEVELS:
        raise ValueError(f"OCBF_GYM_OPT must be one of {', '.join(OPT_LEVELS)}, got {raw!r}")
    return raw


def generate_source(
    fn: ca.Function,
    *extra: ca.Function,
    transform: Callable[[str], str] | None = None,
    flags: Sequence[str] = (),
) -> GeneratedSource | None:
    """``fn``'s C code and that of ``extra`` (one library), named in the cache by its hash.

    ``transform`` rewrites the generated text before it is hashed (e.g. the SQP changes of
    :mod:`ocbf_gym.backends.sqp_source`); ``flags`` are extra compiler and linker flags (the
    headers and libraries of a solver the code calls, e.g. FATROP's), part of the hash.
    Returns None when no C compiler is available.
    """
    cc = find_compiler()
    if cc is None:
        return None
    name = fn.name()
    with tempfile.TemporaryDirectory(prefix="ocbf_gen_") as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in (fn, *extra):
            gen.add(f)
        gen.generate(tmp + os.sep)
        text = (Path(tmp) / f"{name}.c").read_bytes()
    if transform is not None:
        text = transform(text.decode()).encode()
    flags, opt = tuple(flags), opt_level()
    digest = hashlib.sha256(text + " ".join((cc, opt, *CFLAGS, *flags)).encode()).hexdigest()[:24]
    return GeneratedSource(name, text, cache.cache_dir() / f"{name}_{digest}.so", cc, flags, opt)


def compile_source(src: GeneratedSource) -> str | None:
    """Make sure an intact library of ``src`` is in the cache; None on success, else the error.

    A library that is missing, has no manifest or whose bytes differ from it is (re)compiled
    under the library's lock; a process that waited for the lock finds it compiled.
    """
    if cache.is_intact(src.lib):
        return None
    try:
        with _LOCK, cache.exclusive(src.lib):
            if cache.is_intact(src.lib):
                return None
            cache.remove(src.lib)
            cache.remove_stale(src.lib.parent)
            log.info("compiling %s (once per machine, cached in %s)", src.lib.name, src.lib.parent)
            tag = f"{os.getpid()}.{threading.get_ident()}"
            c_file = src.lib.with_name(f".{src.lib.stem}.{tag}.c")
            part = src.lib.with_name(f".{src.lib.name}.{tag}.part")
            c_file.write_bytes(src.text)
            try:
                subprocess.run(
                    [src.cc, src.opt, *CFLAGS, str(c_file), "-o", str(part), *src.flags, "-lm"],
                    check=True,
                    capture_output=True,
                    timeout=1200,
                )
                cache.install(part, src.lib)
            finally:
                c_file.unlink(missing_ok=True)
                part.unlink(missing_ok=True)
        cache.prune_cache(src.lib.parent)
    except (OSError, subprocess.SubprocessError) as exc:
        msg = getattr(exc, "stderr", b"") or b""
        return f"{exc}; {msg[:300]!r}"
    return None


def _private_copy(lib: Path) -> Path:
    """A copy of ``lib`` in a folder of its own: the loader gives it a memory pool of its own
    (the caller deletes the folder once it is loaded; the mapping stays valid)."""
    folder = Path(tempfile.mkdtemp(prefix="ocbf_gym_lib_"))
    copy = folder / lib.name
    shutil.copyfile(lib, copy)
    return copy


def _release(key: str) -> None:
    cache.LOADED[key] = cache.LOADED.get(key, 1) - 1


def _load(src: GeneratedSource, names: Sequence[str], owner: object) -> list[ca.Function]:
    """The ``external`` functions ``names`` of ``src``'s library (verified right before)."""
    key = str(src.lib)
    path = src.lib
    if cache.LOADED.get(key, 0) >= MAX_SHARERS:
        path = _private_copy(src.lib)
        if cache.digest(path) != cache.manifest(src.lib).read_text().strip():
            raise RuntimeError(f"the copy of {src.lib} differs from its manifest")
    elif not cache.is_intact(src.lib):
        raise RuntimeError(f"{src.lib} changed on disk since it was compiled")
    try:
        fns = [ca.external(name, str(path)) for name in names]
    finally:
        if path != src.lib:
            shutil.rmtree(path.parent, ignore_errors=True)
    if path == src.lib:
        cache.LOADED[key] = cache.LOADED.get(key, 0) + 1
        weakref.finalize(owner, _release, key)
        cache.touch(src.lib)
    return fns


def _agrees(ext: ca.Function, ref: ca.Function, seed: int) -> bool:
    """Whether ``ext`` and ``ref`` give the same outputs (relative 1e-9) on random inputs."""
    rng = np.random.default_rng(seed)
    for _ in range(VERIFY_POINTS):
        args = [rng.standard_normal(ref.sparsity_in(i).shape) for i in range(ref.n_in())]
        for a, b in zip(ext.call(args), ref.call(args), strict=True):
            a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
            scale = 1.0 + float(np.max(np.abs(b), initial=0.0))
            diff = float(np.max(np.abs(a - b), initial=0.0))
            if not np.isfinite(diff) and np.array_equal(np.isnan(a), np.isnan(b)):
                continue
            if not diff <= 1e-9 * scale:
                return False
    return True


def load_generated(
    fn: ca.Function,
    companions: Sequence[ca.Function] = (),
    *,
    owner: object,
    transform: Callable[[str], str] | None = None,
    flags: Sequence[str] = (),
) -> list[ca.Function] | None:
    """``fn`` and ``companions`` as compiled C code, or None (warned) to run interpreted.

    The companions (e.g. the MPC's check function) are verified against their interpreted
    originals on :data:`VERIFY_POINTS` seeded random inputs; a library whose companions
    disagree is not used.

    Args:
        fn: the function to compile (a solver).
        companions: functions compiled into the same library; their names must differ.
        owner: the object whose lifetime holds the library's memory slots (the MPC).
        transform: rewrite of the generated source before compiling.
        flags: extra compiler and linker flags (:attr:`GeneratedSource.flags`).

    Returns:
        ``[fn, *companions]`` as ``external`` functions, or None.
    """
    src = generate_source(fn, *companions, transform=transform, flags=flags)
    if src is None:
        warnings.warn(
            "no C compiler found (set $CC); the generated backend runs interpreted",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    names = [fn.name(), *(c.name() for c in companions)]
    error = None
    for _ in range(2):  # once more if the library changed between its check and its load
        error = compile_source(src)
        if error is not None:
            break
        try:
            loaded = _load(src, names, owner)
        except (RuntimeError, OSError) as exc:
            error = str(exc)[-300:]
            continue
        pairs = zip(loaded[1:], companions, strict=True)
        if all(_agrees(e, c, seed) for seed, (e, c) in enumerate(pairs)):
            return loaded
        error = "a compiled companion function disagrees with its interpreted original"
        break
    warnings.warn(
        f"the generated solver {src.lib.name} cannot be used ({error}); running interpreted",
        RuntimeWarning,
        stacklevel=3,
    )
    return None
