"""Recording a closed loop's fast solves to replay them (not a benchmark itself).

A replay solves the very inputs a loop gave its fast solver again, with other solvers or
options, so that two set-ups are compared on the same problems (a closed loop of each would
drift apart at the first different answer).
"""

from __future__ import annotations

import collections
import time

import numpy as np


def record_fast_solves(mpc) -> list[tuple[np.ndarray, np.ndarray, tuple | None]]:
    """Record ``(w0, p, lam)`` of every later fast solve of ``mpc`` (``lam``: the initial
    multipliers or None), into the list returned.  The step kernel is bypassed so that every
    solve goes through ``FastSolver.solve`` (the same answers, bit for bit);
    :func:`stop_recording` restores the solver."""
    fast, inputs = mpc.fast_solver, []
    solve = fast.solve

    def spy(w0, p, lam=None):
        lam_copy = None if lam is None else (lam[0].copy(), lam[1].copy())
        inputs.append((np.array(w0, float), np.array(p, float), lam_copy))
        return solve(w0, p, lam)

    fast.solve = spy
    mpc._kernel = lambda *args, **kw: None
    return inputs


def stop_recording(mpc) -> None:
    """The fast solver's own ``solve`` again (the kernel stays bypassed)."""
    vars(mpc.fast_solver).pop("solve", None)


def random_episode(f, seed: int, counts: collections.Counter | None = None) -> float:
    """One episode of the safety filter ``f`` under uniform random proposals in [-1, 1]^2
    (seeded by ``seed``, as the env's reset); its wall time in ``f.step`` [s].  ``counts``:
    steps, and steps by the backend that answered instead of the fast one ("fast": none)."""
    rng = np.random.default_rng(seed)
    f.reset(seed=seed)
    wall = 0.0
    while True:
        action = rng.uniform(-1.0, 1.0, 2)
        t0 = time.perf_counter()
        *_, terminated, truncated, _ = f.step(action)
        wall += time.perf_counter() - t0
        if counts is not None:
            counts["steps"] += 1
            counts[f.last_result.solution.fallback_backend or "fast"] += 1
        if terminated or truncated:
            return wall
