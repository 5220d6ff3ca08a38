"""Solver backends of :class:`ocbf_gym.mpc.MPC`: construction and low-overhead calls.

Every backend solves the same NLP, the stage-wise MPC of :mod:`ocbf_gym.mpc`,

    w = [u_0, v_0, e_0, x_1,  u_1, v_1, e_1, x_2,  ...,  x_N],   x_0 a parameter,

whose constraint rows are ordered stage by stage: ``x_{k+1} - f(x_k, u_k)`` (the gap) then the
CBF and stage-term rows of stage k, which depend on (x_k, u_k, v_k, e_k) only.  That is the
optimal-control structure [x_0 u_0 x_1 u_1 ... x_N] of HPIPM and FATROP with an empty x_0 and
"controls" (u_k, v_k, e_k) (:class:`OCPStructure`).

=================  ============================================================================
backend            what it is
=================  ============================================================================
``"ipopt"``        reference: IPOPT (``nlpsol``), tol 1e-8; the fallback of every fast backend
``"sqp-qrqp"``     CasADi ``sqpmethod`` (exact Hessian, line search) with the active-set QP
                   solver ``qrqp``, interpreted, called through ``Function.buffer()``
``"sqp-qrqp-c"``   the same solver as C code (``CodeGenerator``) with the changes of
                   :mod:`ocbf_gym.sqp_source` (the first QP of a solve leaves out the
                   inequality multipliers), compiled with ``cc -O2`` in a background thread
                   after the MPC's first ``COMPILE_AFTER`` solves (interpreted until then),
                   cached on disk by the hash of the source, loaded with
                   ``casadi.external``; each generated solver is checked against the
                   interpreted one on its first solves and replaced by it if they disagree
``"sqp-hpipm"``    ``sqpmethod`` with the structure-exploiting interior-point QP solver HPIPM
``"sqp-qpoases"``  ``sqpmethod`` with the dense active-set QP solver qpOASES
``"fatrop"``       FATROP (structure-exploiting interior-point NLP solver), iterations capped
=================  ============================================================================

All fast backends handle nonlinear dynamics (the SQP linearises them at every iteration).  A
fast backend's answer is accepted only if the solver reports success *and* the point passes the
MPC's own checks (constraint violation and first-order optimality, see
:meth:`ocbf_gym.mpc.MPC.solve`); otherwise the MPC solves that step again with ``"ipopt"`` and
counts the fallback.

Generated code is cached in ``$OCBF_GYM_CACHE`` (default ``~/.cache/ocbf_gym/codegen``), at
most ``$OCBF_GYM_CACHE_MB`` megabytes (default :data:`CACHE_MB`; the least recently used
libraries go first, see :func:`prune_cache`); ``ocbf-gym cache [--clear]`` shows or empties it.
With no C compiler on the ``PATH`` (or ``$CC``), ``"sqp-qrqp-c"`` warns and runs interpreted.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import io
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "BACKEND_INFO",
    "COMPILER",
    "GeneratedSource",
    "NLPBuffer",
    "OCPStructure",
    "cache_dir",
    "cache_info",
    "clear_cache",
    "compile_external",
    "compile_source",
    "generate_source",
    "load_external",
    "make_solver",
    "prune_cache",
]

#: Backend names and one-line descriptions (the keys are ``ocbf_gym.mpc.BACKENDS``).
BACKEND_INFO: dict[str, str] = {
    "ipopt": "IPOPT interior point (reference; fallback of every fast backend)",
    "sqp-qrqp-c": "sqpmethod + qrqp, generated C code with the changes of sqp_source, cc -O2",
    "sqp-qrqp": "sqpmethod + qrqp active-set QP, interpreted",
    "sqp-hpipm": "sqpmethod + HPIPM structure-exploiting interior-point QP",
    "sqp-qpoases": "sqpmethod + qpOASES active-set QP",
    "fatrop": "FATROP structure-exploiting interior-point NLP solver",
}

IPOPT_DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
}

_QUIET_SQP: dict[str, Any] = {
    "print_time": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": False,
}

#: Defaults of the SQP backends: exact Hessian, residual tolerances 1e-8 (IPOPT's ``tol``; the
#: closed loop must match IPOPT's to 1e-4), caps on the SQP (10) and qrqp (25) iterations: a
#: warm-started solve takes 1-5 SQP iterations here (8 at a cold start), and a solve that is
#: going to fail then fails in ~10-20 ms instead of ~50 ms before it falls back.
SQP_DEFAULTS: dict[str, Any] = {
    "hessian_approximation": "exact",
    "tol_pr": 1e-8,
    "tol_du": 1e-8,
    "max_iter": 10,
    "min_step_size": 1e-12,
}

IPOPT_OK = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})


@dataclass(frozen=True)
class OCPStructure:
    """Stage structure of the NLP, in the convention of CasADi's HPIPM/FATROP interfaces.

    Attributes:
        N: number of stages.
        nx: states per stage, length N+1 (0 at stage 0: x_0 is a parameter).
        nu: "controls" (u_k, v_k, e_k) per stage, length N+1 (0 at stage N).
        ng: non-gap constraint rows per stage, length N+1.
    """

    N: int
    nx: tuple[int, ...]
    nu: tuple[int, ...]
    ng: tuple[int, ...]

    def options(self) -> dict[str, Any]:
        return {"N": self.N, "nx": list(self.nx), "nu": list(self.nu), "ng": list(self.ng)}


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to call (e.g. Windows)
        pass


@contextlib.contextmanager
def quiet_stdout():
    """Discard what is written to standard output during the block, by C code or by Python.

    qpOASES prints its licence banner whenever CasADi builds one of its solvers (three times
    per MPC), through C's stdout or, when CasADi routes its output to Python, through
    ``sys.stdout``; both go to /dev/null here (``sys.stdout`` is flushed before and restored
    after, so nothing printed before the block is lost).  Where file descriptor 1 cannot be
    redirected only ``sys.stdout`` is.
    """
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        saved = None
    try:
        if saved is not None:
            with open(os.devnull, "wb") as null:
                os.dup2(null.fileno(), 1)
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        if saved is not None:
            _flush_c_stdio()  # the banner may still sit in C's stdout buffer
            os.dup2(saved, 1)
            os.close(saved)


def _merge(base: dict[str, Any], extra: dict[str, Any] | None) -> dict[str, Any]:
    """``base`` updated by ``extra``, merging nested dicts one level deep."""
    out = dict(base)
    for key, val in (extra or {}).items():
        if isinstance(val, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **val}
        else:
            out[key] = val
    return out


def make_solver(
    backend: str, nlp: dict, structure: OCPStructure, options: dict[str, Any] | None = None
) -> ca.Function:
    """The interpreted CasADi solver ``Function`` of ``backend`` for ``nlp``.

    Args:
        backend: a key of :data:`BACKEND_INFO` (``"sqp-qrqp-c"`` gives the interpreted solver
            that is code-generated, see :func:`compile_external`).
        nlp: ``{"x", "p", "f", "g"}`` CasADi SX expressions.
        structure: the stage structure (used by HPIPM and FATROP).
        options: solver options merged over the backend's defaults (``nlpsol`` options; for
            the SQP backends also ``qpsol_options``).

    Raises:
        ValueError: for an unknown backend.
        RuntimeError: when CasADi cannot build the solver (e.g. the structure does not fit).
    """
    if backend == "ipopt":
        return ca.nlpsol("mpc", "ipopt", nlp, _merge(IPOPT_DEFAULTS, options))
    if backend in ("sqp-qrqp", "sqp-qrqp-c"):
        qp_opts = {
            "print_iter": False,
            "print_header": False,
            "error_on_fail": False,
            "max_iter": 25,
        }
        opts = {**_QUIET_SQP, **SQP_DEFAULTS, "qpsol": "qrqp", "qpsol_options": qp_opts}
        return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _merge(opts, options))
    if backend == "sqp-hpipm":
        # "balance" with 30 iterations and 1e-9 residuals: "robust" with 1e-10 was 3-6x
        # slower per solve here, "speed" fell back on ~10 % of the steps
        hp = {"mode": "balance", "iter_max": 30}
        hp.update({k: 1e-9 for k in ("res_g_max", "res_b_max", "res_d_max", "res_m_max")})
        qp_opts = {**structure.options(), "hpipm": hp, "error_on_fail": False}
        opts = {**_QUIET_SQP, **SQP_DEFAULTS, "qpsol": "hpipm", "qpsol_options": qp_opts}
        return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _merge(opts, options))
    if backend == "sqp-qpoases":
        qp_opts = {"printLevel": "none", "sparse": False, "error_on_fail": False}
        opts = {**_QUIET_SQP, **SQP_DEFAULTS, "qpsol": "qpoases", "qpsol_options": qp_opts}
        return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _merge(opts, options))
    if backend == "fatrop":
        opts = {
            "print_time": False,
            "expand": True,
            "structure_detection": "manual",
            **structure.options(),
            "fatrop": {"print_level": 0, "max_iter": 50, "tol": 1e-8},
        }
        return ca.nlpsol("mpc_fatrop", "fatrop", nlp, _merge(opts, options))
    raise ValueError(f"unknown backend {backend!r}; expected one of {tuple(BACKEND_INFO)}")


def cache_dir() -> Path:
    """Directory of compiled generated solvers (``$OCBF_GYM_CACHE`` or ~/.cache/ocbf_gym)."""
    root = os.environ.get("OCBF_GYM_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "ocbf_gym"
    return base / "codegen"


#: Default size limit of the compiled-solver cache [MB] (``$OCBF_GYM_CACHE_MB`` overrides).
CACHE_MB = 256.0


def _cache_limit_bytes() -> float:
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


def cache_info(folder: Path | None = None) -> tuple[Path, int, int]:
    """(directory, number of compiled libraries, their total size [bytes])."""
    folder = cache_dir() if folder is None else Path(folder)
    libs = _libraries(folder) if folder.is_dir() else []
    size = 0
    for lib in libs:
        with contextlib.suppress(OSError):
            size += lib.stat().st_size
    return folder, len(libs), size


#: Libraries compiled or loaded less than this long ago [s] are never pruned (a compiled one
#: may be waiting for its MPC's next solve to be loaded, in this or another process).
PRUNE_GRACE = 600.0


def prune_cache(
    folder: Path | None = None, max_bytes: float | None = None, grace: float = PRUNE_GRACE
) -> int:
    """Delete the least recently used libraries until the cache fits ``max_bytes``.

    A library counts as used when it is compiled or loaded (its modification time is set
    then); libraries this process has loaded, and any used less than ``grace`` seconds ago,
    are kept.  Deleting a library another process has loaded is harmless on POSIX systems
    (the mapping stays valid); a new MPC of that problem compiles it again, and an MPC whose
    library vanished before it was loaded runs interpreted (with a warning).

    Returns:
        How many libraries were deleted.
    """
    folder = cache_dir() if folder is None else Path(folder)
    limit = _cache_limit_bytes() if max_bytes is None else float(max_bytes)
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
        if _SHARERS.get(str(lib), 0) > 0 or mtime > recent:
            continue
        try:
            lib.unlink()
        except OSError:
            continue
        total -= size
        removed += 1
    return removed


def clear_cache(folder: Path | None = None) -> int:
    """Delete every compiled library of the cache not loaded by this process; their count.

    Temporary files of compiles that never finished (older than an hour) go too.
    """
    folder = cache_dir() if folder is None else Path(folder)
    removed = prune_cache(folder, max_bytes=0, grace=0.0)
    if folder.is_dir():
        _remove_stale(folder)
    return removed


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    for cand in ([cc] if cc else []) + ["cc", "gcc", "clang"]:
        if cand and shutil.which(cand):
            return cand
    return None


#: Memory slots of a generated solver: every ``external`` object and every buffer of the same
#: library checks one out of a static pool (CasADi's default pool has one slot, and a second
#: MPC of the same problem would crash); see :data:`MAX_SHARERS`.
MAX_NUM_THREADS = 512
_CFLAGS = ("-O2", "-fPIC", "-shared", f"-DCASADI_MAX_NUM_THREADS={MAX_NUM_THREADS}")
#: Most MPCs of one process that may share one compiled library (each takes <= 3 slots); more
#: run interpreted, with a warning.
MAX_SHARERS = MAX_NUM_THREADS // 4
_SHARERS: dict[str, int] = {}


def _release(lib: str) -> None:
    _SHARERS[lib] = _SHARERS.get(lib, 1) - 1


@dataclass(frozen=True)
class GeneratedSource:
    """C source of a solver and the cache path of its compiled library."""

    name: str
    text: bytes
    lib: Path
    cc: str


def generate_source(
    fn: ca.Function, *extra: ca.Function, transform: Callable[[str], str] | None = None
) -> GeneratedSource | None:
    """Generate ``fn``'s C code (in memory, ~10-30 ms) and name its library in the cache.

    ``extra`` functions go into the same library (load them with
    ``casadi.external(f.name(), str(src.lib))``); their names must differ from ``fn``'s.
    ``transform`` rewrites the generated text before it is hashed (the SQP changes of
    :mod:`ocbf_gym.sqp_source`).

    Returns None (with a warning) when no C compiler is available.
    """
    cc = _compiler()
    if cc is None:
        warnings.warn(
            "no C compiler found (set $CC); the generated backend runs interpreted",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    name = fn.name()
    with tempfile.TemporaryDirectory(prefix="ocbf_gen_") as tmp:
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            for f in (fn, *extra):
                gen.add(f)
            gen.generate()
        finally:
            os.chdir(cwd)
        text = (Path(tmp) / f"{name}.c").read_bytes()
    if transform is not None:
        text = transform(text.decode()).encode()
    digest = hashlib.sha256(text + " ".join((cc, *_CFLAGS)).encode()).hexdigest()[:24]
    return GeneratedSource(name, text, cache_dir() / f"{name}_{digest}.so", cc)


def compile_source(src: GeneratedSource) -> str | None:
    """Compile ``src`` into its cache path unless it is there; None on success, else the error.

    Safe to run in a worker thread (it only runs the compiler and renames a file).
    """
    if src.lib.exists():
        return None
    try:
        src.lib.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(src.lib.parent)
        tag = f"{os.getpid()}.{threading.get_ident()}"
        c_file = src.lib.with_name(f".{src.lib.stem}.{tag}.c")
        part = src.lib.with_name(f".{src.lib.name}.{tag}.part")
        c_file.write_bytes(src.text)
        try:
            subprocess.run(
                [src.cc, *_CFLAGS, str(c_file), "-o", str(part), "-lm"],
                check=True,
                capture_output=True,
                timeout=600,
            )
            os.replace(part, src.lib)  # atomic: concurrent builders never see half a file
        finally:
            c_file.unlink(missing_ok=True)
            part.unlink(missing_ok=True)
        prune_cache(src.lib.parent)
    except (OSError, subprocess.SubprocessError) as exc:
        msg = getattr(exc, "stderr", b"") or b""
        return f"{exc}; {msg[:300]!r}"
    return None


def _remove_stale(folder: Path, age: float = 3600.0) -> None:
    """Delete temporary files of compiles that never finished (a process that exited)."""
    now = time.time()
    for path in folder.glob(".*"):
        try:
            if now - path.stat().st_mtime > age:
                path.unlink()
        except OSError:
            pass


def load_external(src: GeneratedSource, owner: object | None = None) -> ca.Function | None:
    """The compiled library of ``src`` as an ``external`` Function (None, warned, if full).

    Args:
        src: a source whose library exists.
        owner: the object whose lifetime holds the library's memory slots (the MPC); when it
            is garbage-collected its slots count as free again.
    """
    key = str(src.lib)
    if _SHARERS.get(key, 0) >= MAX_SHARERS:
        warnings.warn(
            f"more than {MAX_SHARERS} MPCs of one problem share a generated solver; this one "
            "runs interpreted",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    try:
        ext = ca.external(src.name, key)
    except RuntimeError as exc:  # e.g. deleted by `ocbf-gym cache --clear` since its compile
        warnings.warn(
            f"cannot load the generated solver {key} ({str(exc)[-200:]}); running interpreted",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    _SHARERS[key] = _SHARERS.get(key, 0) + 1
    with contextlib.suppress(OSError):
        os.utime(key)  # recently used: the cache's pruning keeps it longest
    if owner is not None:
        weakref.finalize(owner, _release, key)
    return ext


def compile_external(fn: ca.Function, owner: object | None = None) -> ca.Function | None:
    """``fn`` as generated C code compiled (now, or from the cache) and loaded with ``external``.

    The library is cached by the SHA-256 of the generated source and the compiler flags, so
    the same problem compiles once per machine (1-2 s with gcc -O2 on an idle core, up to
    ~6 s on a loaded one).

    Returns:
        The external ``Function`` (same inputs and outputs as ``fn``), or None (with a
        warning) when no C compiler is available, compiling fails, or too many MPCs of this
        process already share the library.
    """
    src = generate_source(fn)
    if src is None:
        return None
    err = compile_source(src)
    if err is not None:
        warnings.warn(
            f"compiling the generated solver failed ({err}); running interpreted",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    return load_external(src, owner)


class BackgroundCompiler:
    """One daemon thread that compiles generated solvers one at a time, off the solve path.

    :meth:`submit` returns a :class:`threading.Event`-like job whose ``error`` is None on
    success.  At most one compiler process runs at a time (the machine is small and shared);
    jobs of objects that no longer exist are still compiled (the library is cached for the
    next run).  Being a daemon, the thread never delays the interpreter's exit.
    """

    def __init__(self) -> None:
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def submit(self, src: GeneratedSource) -> CompileJob:
        job = CompileJob(src)
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._work, name="ocbf-gym-codegen", daemon=True
                )
                self._thread.start()
        self._queue.put(job)
        return job

    def _work(self) -> None:
        while True:
            job = self._queue.get()
            try:
                job.error = compile_source(job.src)
            except Exception as exc:  # never let the worker die
                job.error = repr(exc)
            job.done.set()


class CompileJob:
    """A queued compilation: ``done`` is set when finished, ``error`` None on success."""

    def __init__(self, src: GeneratedSource) -> None:
        self.src = src
        self.done = threading.Event()
        self.error: str | None = None


#: The process-wide background compiler of ``"sqp-qrqp-c"``.
COMPILER = BackgroundCompiler()


class NLPBuffer:
    """A CasADi ``nlpsol``-shaped Function called through ``Function.buffer()``.

    Inputs and outputs live in preallocated numpy arrays (``x0``, ``p``, ``lam_x0``,
    ``lam_g0`` are written before :meth:`run`; ``x``, ``f``, ``lam_x``, ``lam_g`` are read
    after), which removes the argument conversion of an ordinary Python call.

    Args:
        fn: the solver (interpreted ``nlpsol`` or its ``external`` twin).
        lbx, ubx, lbg, ubg: the constant bounds of the problem.
        has_stats: whether ``fn`` keeps solver statistics (``external`` functions do not).
        objective_scale: the factor ``fn``'s objective carries (``fn`` solves
            min s J(w)); the multipliers written to ``lam_x0``/``lam_g0`` and read from
            ``lam_x``/``lam_g``, and ``f``, stay in the units of the unscaled problem.
    """

    def __init__(
        self,
        fn: ca.Function,
        lbx,
        ubx,
        lbg,
        ubg,
        *,
        has_stats: bool = True,
        objective_scale: float = 1.0,
    ) -> None:
        self.fn = fn
        self.has_stats = has_stats
        self.objective_scale = float(objective_scale)
        n_w, n_g = len(lbx), len(lbg)
        n_p = fn.nnz_in(1)
        self.x0 = np.zeros(n_w)
        self.p = np.zeros(n_p)
        self.lam_x0 = np.zeros(n_w)
        self.lam_g0 = np.zeros(n_g)
        self._bounds = [np.array(b, dtype=float) for b in (lbx, ubx, lbg, ubg)]
        if self.objective_scale == 1.0:
            self._lam0_scaled = None  # the solver reads lam_x0 / lam_g0 directly
            lam_in = [self.lam_x0, self.lam_g0]
        else:
            self._lam0_scaled = (np.zeros(n_w), np.zeros(n_g))
            lam_in = list(self._lam0_scaled)
        ins = [self.x0, self.p, *self._bounds, *lam_in]
        self.x = np.zeros(n_w)
        self.f = np.zeros(1)
        self.g = np.zeros(n_g)
        self.lam_x = np.zeros(n_w)
        self.lam_g = np.zeros(n_g)
        self.lam_p = np.zeros(n_p)
        outs = [self.x, self.f, self.g, self.lam_x, self.lam_g, self.lam_p]
        self._buf, self._eval = fn.buffer()
        for i, arr in enumerate(ins):
            self._buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(outs):
            self._buf.set_res(i, memoryview(arr))
        self._keep = (ins, outs)

    def run(self) -> tuple[bool, str, int]:
        """Solve with the current inputs.

        Returns:
            (solver_ok, status, iterations); without statistics (generated code) the status
            is ``"generated"`` and iterations -1, and the caller's own checks decide.
        """
        scale = self.objective_scale
        if self._lam0_scaled is None:
            self._eval()
        else:
            np.multiply(self.lam_x0, scale, out=self._lam0_scaled[0])
            np.multiply(self.lam_g0, scale, out=self._lam0_scaled[1])
            self._eval()
            self.lam_x /= scale
            self.lam_g /= scale
            self.lam_p /= scale
            self.f /= scale
        if not self.has_stats:
            ok = self._buf.ret() == 0
            return ok, "generated" if ok else "generated_failed", -1
        st = self._buf.stats()
        status = str(st.get("return_status", "unknown"))
        ok = bool(st.get("success", False)) or status in IPOPT_OK
        return ok, status, int(st.get("iter_count", -1))
