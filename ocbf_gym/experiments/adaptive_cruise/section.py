"""``ocbf-gym reproduce acc``: run the Fig. 8 episodes, write data, figures and the summary."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ...checks import check_int
from ..report import claims_markdown, command_line, header, md_table, write_verdicts
from .claims import check_claims, fmt
from .episodes import QUICK_DURATION, T_FINAL, V0S, job, metrics
from .figures import plot_controller

__all__ = ["run"]


def run(
    out_dir: Path,
    *,
    quick: bool = False,
    jobs: int | None = None,
    duration: float | None = None,
    controllers: Sequence[str] | None = None,
    v0s: Sequence[float] | None = None,
) -> Path:
    """Reproduce Fig. 8; returns the path of ``summary.md``.

    Args:
        out_dir: output directory (created).
        quick: 5 s episodes instead of 30 s: the start of the closing phase, where the
            input bound and the CBF conflict; the claim about the final h is then not tested.
        jobs: worker processes (default: every core; at most the number of runs).
        duration: episode length [s] overriding ``quick``.
        controllers: subset of :data:`ocbf_gym.controllers.clf_cbf_qp.CONTROLLERS` (default
            all four).
        v0s: initial speeds (default :data:`V0S`).
    """
    from ...controllers.clf_cbf_qp import CONTROLLERS

    library = {"duration": duration, "controllers": controllers, "v0s": v0s}
    command = command_line("acc", __package__, quick=quick, jobs=jobs, library=library)
    if duration is None:
        duration = QUICK_DURATION if quick else T_FINAL
    if isinstance(duration, bool) or not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a finite number of seconds > 0, got {duration!r}")
    names = tuple(controllers) if controllers is not None else tuple(CONTROLLERS)
    if not names:
        raise ValueError("controllers must name at least one controller")
    for name in names:
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; expected some of {list(CONTROLLERS)}")
    speeds = tuple(V0S if v0s is None else v0s)
    if not speeds or not all(np.isfinite(v) and v > 0 for v in speeds):
        raise ValueError(f"v0s must be speeds > 0 [m/s], at least one, got {v0s!r}")
    jobs = (os.cpu_count() or 1) if jobs is None else check_int("jobs", jobs, 1)
    out_dir = Path(out_dir)
    (out_dir / "data").mkdir(parents=True, exist_ok=True)
    tasks = [(name, float(v0), float(duration)) for name in names for v0 in speeds]
    t0 = time.perf_counter()
    workers = max(1, min(jobs, len(tasks)))
    if workers == 1:
        results = [job(t) for t in tasks]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(job, tasks))
    wall = time.perf_counter() - t0
    by_name: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    for ep in results:
        by_name[ep["controller"]].append(ep)
        np.savez_compressed(
            out_dir / "data" / f"{ep['controller']}_v0{ep['v0']:g}.npz",
            **{k: v for k, v in ep.items() if isinstance(v, np.ndarray)},
        )
    verdicts = check_claims(results, duration)
    rows = []
    for name, eps in by_name.items():
        eps.sort(key=lambda e: e["v0"])
        for ep in eps:
            m = metrics(ep)
            vr = "-" if m["var_range"] is None else "{:.4g} .. {:.4g}".format(*m["var_range"])
            rows.append(
                [name, f"{ep['v0']:g}", fmt(m["first_failure"]), fmt(m["first_infeasible"]),
                 m["n_failed"], m["n_disagree"], f"{m['h_min']:.3f}", f"{m['h_final']:.3f}",
                 f"{m['v_final']:.3f}", fmt(m["t_half"]), vr,
                 f"{m['solve_ms_median']:.2f} / {m['solve_ms_p95']:.2f}"]
            )  # fmt: skip
        plot_controller(name, eps, out_dir / f"fig8_{name}.png")
    head = ["controller", "v0 [m/s]", "first failure [s]", "infeasible [s]", "failed steps",
            "disagree", "min h [m]", "final h [m]", "final v [m/s]", "t_half [s]", "var range",
            "solve ms median / p95"]  # fmt: skip
    lines = [
        *header("Sec. 5.2 (2): adaptive cruise control, Fig. 8", command, jobs=workers, wall=wall),
        f"Episodes of {duration:g} s (dt = 0.01 s, {round(duration / 0.01)} QPs of "
        f"horizon 1 each), z0 = 100 m, v_l = 16 m/s, v_d = 30 m/s; {len(tasks)} runs.  A failed "
        "QP applies full braking.",
        "",
        claims_markdown(verdicts),
        "## Runs",
        "",
        "first failure: first time [s] a QP failed (solver status or constraint check); "
        "infeasible: first time the independent check "
        "(`ocbf_gym.controllers.clf_cbf_qp.qp_feasible`, the CBF row "
        "at full braking) says the QP has no solution; disagree: steps where the two differ; "
        "t_half: first time the speed is half-way from v0 to 16 m/s; var range: omega (ref. "
        "[5]'s continuous convention) or S over the successful steps.",
        "",
        md_table(head, rows),
        "",
        "Figures: " + ", ".join(f"`fig8_{n}.png`" for n in names),
        "",
    ]
    write_verdicts(out_dir, verdicts)
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines))
    return summary
