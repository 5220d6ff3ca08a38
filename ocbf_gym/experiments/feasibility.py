"""Sec. 5.2 (1), Fig. 7: feasibility regions of MPC-GCBF and MPC-OCBF on the triple integrator.

For every initial state of the grid -2 <= x <= 0, 0 <= v <= 2, 0 <= a <= 2 (11 points per
axis, 1,331 states; ``quick=True``: 5 per axis) the first MPC step is solved once (cold start)
and classified feasible / infeasible / failed / unsafe by :func:`ocbf_gym.feasibility.
feasibility_maps`.  Set-up (``TripleIntegrator-v0``'s ``control_spec()``, i.e. ref. [4]'s
numbers): dt = 0.1 s, |u| <= 1, Q = 10 I3, R = 1, P = 10 I3, N = 8, goal the origin (Eq. 23),
h = x^2 + v^2 + a^2 - 1 (the paper's barrier).

Methods, for each gamma in {0.05, 0.10, 0.15, 0.20}:

``gcbf``
    MPC-GCBF, Eq. (17) with m = 3: h(x_3) >= (1 - gamma)^3 h(x_0), the only CBF row.
``ocbf``
    MPC-OCBF, Eq. (14e) at every stage, with the *target* cost (15c),
    Phi = W (gamma_k - gamma0)^2, gamma0 = gamma, W = 10.  The paper does not say what "OCBF at
    gamma" means (OCBF's gamma_k is a decision variable).  With the target cost the fixed gamma
    of the other methods becomes OCBF's preferred rate, so the four OCBF problems really differ
    (in their cost), and the claim "the OCBF feasible region does not depend on gamma" is a test
    of something: the constraint set {h(x_{k+1}) >= (1 - gamma_k) h(x_k), 0 <= gamma_k <= 1}
    does not contain gamma at all, so the feasible set must not change, only the solution.
    W = 10 is the omega weight of ref. [4]'s code, used for the ODCBF column as well.
``dcbf``, ``odcbf``
    extra columns: MPC-DCBF, Eq. (11) at every stage; MPC-ODCBF, Eq. (13), omega weight 10,
    omega0 = 1.

and, gamma-free: ``ocbf-conservative`` (the cost (15a), W = 10: the other reading of "OCBF at
gamma"; its problem is literally the same for every gamma, so it is solved once) and ``dc`` (MPC-DC,
h(x_{k+1}) >= 0).  With gamma_k = 1 (OCBF) or omega_k = 0 (ODCBF) the CBF rows reduce to
h(x_{k+1}) >= 0, so mathematically OCBF, ODCBF and DC have the same feasible set; the map shows
whether the local solver finds it.

Outputs under ``out_dir``: ``points.csv`` (one row per method, gamma and grid point),
``fig7_gamma_<g>.png`` (3D scatter of the feasible, infeasible and failed states of GCBF, OCBF,
DCBF and ODCBF at one gamma, like Fig. 7 (a)-(d)), ``summary.md`` (the verdicts of
:data:`PAPER_FIG7` first) and ``verdicts.json``.

``barrier="half-space"`` (``python -m ocbf_gym.experiments.feasibility --barrier half-space``)
maps the same methods with ref. [4]'s h = -x instead of the paper's ball, to show how much the
claims depend on the barrier; the verdicts are then about that barrier, not the paper's.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from .. import forms
from ..envs.triple_integrator import START_BOX, TripleIntegratorEnv
from ..executors import default_jobs
from ..feasibility import (
    FAILED,
    FEASIBLE,
    INFEASIBLE,
    STATUSES,
    UNSAFE,
    FeasibilityMap,
    feasibility_maps,
    grid_points,
)
from .report import Claim, claims_markdown, command_line, header, write_verdicts

__all__ = [
    "GAMMAS",
    "HORIZON",
    "OCBF_WEIGHT",
    "OMEGA_WEIGHT",
    "PAPER_FIG7",
    "check_claims",
    "methods",
    "run",
]

#: The decay rates of Fig. 7 (a)-(d).
GAMMAS = (0.05, 0.10, 0.15, 0.20)
#: MPC horizon N (ref. [4]'s code).
HORIZON = 8
#: GCBF's step m of Eq. (17).
GCBF_M = 3
#: p_omega of ODCBF (ref. [4]'s code).
OMEGA_WEIGHT = 10.0
#: W of OCBF's Phi(gamma) (chosen equal to the omega weight; see the module docstring).
OCBF_WEIGHT = 10.0
#: Sec. 5.2 (1), the text under Fig. 7: its two claims.  The paper draws the regions as
#: scatter plots and gives no counts of feasible states.
PAPER_FIG7 = {
    "subset": "the feasibility region of MPC-GCBF is always a subset of MPC-OCBF's",
    "independent": "the feasibility region of MPC-OCBF is independent of gamma",
}


def methods(gammas=GAMMAS) -> dict[str, forms.CBFForm]:
    """Label -> form of every map: ``"<method>@<gamma>"`` and the gamma-free ones."""
    out: dict[str, forms.CBFForm] = {}
    for g in gammas:
        out[f"gcbf@{g:.2f}"] = forms.GCBF(gamma=g, m=GCBF_M)
        out[f"ocbf@{g:.2f}"] = forms.OCBF("target", weight=OCBF_WEIGHT, gamma0=g)
        out[f"dcbf@{g:.2f}"] = forms.DCBF(gamma=g)
        out[f"odcbf@{g:.2f}"] = forms.ODCBF(gamma=g, weight=OMEGA_WEIGHT, omega0=1.0)
    out["ocbf-conservative"] = forms.OCBF("conservative", weight=OCBF_WEIGHT)
    out["dc"] = forms.DC()
    return out


def fig7_grid(n: int = 11) -> np.ndarray:
    """The n x n x n grid of Fig. 7 over START_BOX, (n^3, 3)."""
    lo, hi = START_BOX
    return grid_points(*(np.linspace(lo[i], hi[i], n) for i in range(3)))


def compute(
    n: int = 11,
    *,
    barrier: str = "ball",
    backend: str | None = None,
    jobs: int | None = None,
    executor: str = "process",
    progress: bool = True,
) -> tuple[dict[str, FeasibilityMap], float]:
    """All maps of Fig. 7 on the n^3 grid and the wall time [s].

    Args:
        n: grid points per axis.
        barrier: ``"ball"`` (the paper's h, Fig. 7) or ``"half-space"`` (ref. [4]'s h = -x).
        backend: MPC backend (None: the default of :mod:`ocbf_gym.mpc`).
        jobs, executor, progress: see :func:`ocbf_gym.feasibility.feasibility_maps`.
    """
    spec = TripleIntegratorEnv(barrier=barrier).control_spec()
    t0 = time.perf_counter()
    maps = feasibility_maps(
        spec,
        methods(),
        fig7_grid(n),
        HORIZON,
        backend=backend,
        executor=executor,
        jobs=jobs,
        progress=progress,
        desc="Fig. 7 maps",
    )
    return maps, time.perf_counter() - t0


def _plot(maps: dict[str, FeasibilityMap], out_dir: Path) -> list[Path]:
    from ..envs.rendering import require_matplotlib

    plt = require_matplotlib()
    paths = []

    def scatter(ax, m: FeasibilityMap, title: str) -> None:
        p = m.points
        for status, style in (
            (FEASIBLE, {"c": "tab:blue", "s": 6, "alpha": 0.6}),
            (FAILED, {"c": "tab:orange", "s": 14, "marker": "x"}),
            (INFEASIBLE, {"c": "tab:red", "s": 14, "marker": "^"}),
        ):
            sel = m.mask(status)
            if sel.any():
                ax.scatter(p[sel, 0], p[sel, 1], p[sel, 2], label=status, **style)
        c = m.counts()
        ax.set_title(f"{title}\nfeasible {c[FEASIBLE]}/{c[FEASIBLE] + c[INFEASIBLE] + c[FAILED]}")
        ax.set_xlabel("x")
        ax.set_ylabel("v")
        ax.set_zlabel("a")
        ax.set_xticks([-2, -1, 0])  # few ticks: 3D tick drawing dominates the plotting time
        ax.set_yticks([0, 1, 2])
        ax.set_zticks([0, 1, 2])

    for g in GAMMAS:
        fig = plt.figure(figsize=(16, 4.4))
        for j, name in enumerate(("gcbf", "ocbf", "dcbf", "odcbf")):
            ax = fig.add_subplot(1, 4, j + 1, projection="3d")
            scatter(ax, maps[f"{name}@{g:.2f}"], f"MPC-{name.upper()}, gamma = {g:.2f}")
        fig.axes[0].legend(loc="upper left", fontsize=7)
        fig.subplots_adjust(left=0.0, right=0.96, bottom=0.05, top=0.88, wspace=0.15)
        path = out_dir / f"fig7_gamma_{g:.2f}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def _write_csv(maps: dict[str, FeasibilityMap], path: Path) -> None:
    with path.open("w", newline="") as fh:
        writer = None
        for label, m in maps.items():
            for row in m.to_rows():
                row = {"method": label, **row}
                if writer is None:
                    writer = csv.DictWriter(fh, fieldnames=list(row))
                    writer.writeheader()
                writer.writerow(row)


def check_claims(maps: dict[str, FeasibilityMap]) -> list[Claim]:
    """The verdicts of Fig. 7's two claims, computed from the maps (:data:`PAPER_FIG7`)."""
    outside = {g: int(np.sum(_gc(maps, g) & ~_oc(maps, g))) for g in GAMMAS}
    ref = _oc(maps, GAMMAS[0])
    changed = {g: int(np.sum(_oc(maps, g) != ref)) for g in GAMMAS[1:]}
    counts = ", ".join(str(int(_oc(maps, g).sum())) for g in GAMMAS)
    return [
        Claim(
            "Fig. 7",
            PAPER_FIG7["subset"],
            "at every gamma, no state is feasible for MPC-GCBF and not for MPC-OCBF",
            "subset at gamma = " + ", ".join(f"{g:.2f}" for g in GAMMAS) + " (no counts)",
            "GCBF-feasible, OCBF-infeasible states: "
            + ", ".join(f"{outside[g]} (gamma {g:.2f})" for g in GAMMAS),
            not any(outside.values()),
        ),
        Claim(
            "Fig. 7",
            PAPER_FIG7["independent"],
            "MPC-OCBF (15c, gamma0 = gamma) feasible at exactly the same states at every gamma",
            "the same region at every gamma (no counts)",
            f"feasible states {counts}; states differing from gamma {GAMMAS[0]:.2f}: "
            + ", ".join(f"{changed[g]} (gamma {g:.2f})" for g in GAMMAS[1:]),
            not any(changed.values()),
        ),
    ]


def _gc(maps: dict[str, FeasibilityMap], g: float) -> np.ndarray:
    return maps[f"gcbf@{g:.2f}"].feasible


def _oc(maps: dict[str, FeasibilityMap], g: float) -> np.ndarray:
    return maps[f"ocbf@{g:.2f}"].feasible


def summarize(
    maps: dict[str, FeasibilityMap],
    n: int,
    wall: float,
    jobs: int,
    barrier: str = "ball",
    command: str = "ocbf-gym reproduce feasibility",
) -> str:
    """The summary.md text."""
    h_text = {"ball": "h = x^2 + v^2 + a^2 - 1", "half-space": "h = -x (ref. [4])"}[barrier]
    n_pts = n**3
    any_map = next(iter(maps.values()))
    n_unsafe = int(any_map.mask(UNSAFE).sum())
    lines = [
        *header(
            "Sec. 5.2 (1), Fig. 7: feasibility regions on the triple integrator",
            command,
            jobs=jobs,
            wall=wall,
        ),
        f"Grid {n} x {n} x {n} = {n_pts} states over -2 <= x <= 0, 0 <= v <= 2, 0 <= a <= 2; "
        f"{n_unsafe} have h <= 0 (unsafe, not counted), {n_pts - n_unsafe} are counted. "
        f"N = {HORIZON}, Q = 10 I3, R = 1, P = 10 I3, goal the origin, {h_text}, "
        f"GCBF m = {GCBF_M}, OCBF target cost (15c) with gamma0 = gamma and W = {OCBF_WEIGHT:g}, "
        f"ODCBF omega weight {OMEGA_WEIGHT:g}. Cold start at every point."
        + (
            ""
            if barrier == "ball"
            else "  **Not the paper's barrier**: the verdicts are about h = -x."
        ),
        "",
        claims_markdown(check_claims(maps)),
        "## Feasible states per method and gamma (the paper gives no counts)",
        "",
        "| method | " + " | ".join(f"gamma = {g:.2f}" for g in GAMMAS) + " |",
        "|---|" + "---:|" * len(GAMMAS),
    ]
    for name in ("gcbf", "ocbf", "dcbf", "odcbf"):
        cells = [str(int(maps[f"{name}@{g:.2f}"].feasible.sum())) for g in GAMMAS]
        lines.append(f"| MPC-{name.upper()} | " + " | ".join(cells) + " |")
    for label in ("ocbf-conservative", "dc"):
        c = int(maps[label].feasible.sum())
        lines.append(f"| {label} (gamma-free) | " + " | ".join([str(c)] * len(GAMMAS)) + " |")
    lines += [
        "",
        "## GCBF vs OCBF per gamma",
        "",
        "| gamma | GCBF feasible, OCBF not | OCBF feasible, GCBF not | OCBF differs from "
        "OCBF at 0.05 | OCBF differs from DC |",
        "|---:|---:|---:|---:|---:|",
    ]
    ref = _oc(maps, GAMMAS[0])
    dc = maps["dc"].feasible
    for g in GAMMAS:
        gc, oc = _gc(maps, g), _oc(maps, g)
        lines.append(
            f"| {g:.2f} | {int(np.sum(gc & ~oc))} | {int(np.sum(oc & ~gc))} | "
            f"{int(np.sum(oc != ref))} | {int(np.sum(oc != dc))} |"
        )
    lines += [
        "",
        "## Status counts (every map)",
        "",
        "`infeasible`: the solver reported infeasibility and the phase-1 (elastic) problem "
        "confirmed it; `failed`: any other non-success (iteration limit, restoration failure, "
        "numerical trouble, or an infeasibility report the phase-1 problem did not confirm); "
        "`failed, feasible point`: failed points where the phase-1 problem found a point "
        "satisfying every constraint; `feasible, plan enters h < 0`: feasible points whose "
        "optimal plan has h(x_k) < 0 at some k >= 1 (allowed by GCBF's single row).",
        "",
        "| map | " + " | ".join(STATUSES) + " | failed, feasible point | feasible, plan enters "
        "h < 0 | solver statuses | mean solve [ms] |",
        "|---|" + "---:|" * (len(STATUSES) + 2) + "---|---:|",
    ]
    for label, m in maps.items():
        c = m.counts()
        st = ", ".join(f"{k}: {v}" for k, v in m.solver_status_counts().items())
        lines.append(
            f"| {label} | "
            + " | ".join(str(c[s]) for s in STATUSES)
            + f" | {m.failed_with_feasible_point()} | {m.unsafe_plans()} | {st} | "
            f"{1e3 * np.nanmean(m.solve_time):.2f} |"
        )
    n_solves = sum(int(m.counted.sum()) for m in maps.values())
    solver_time = sum(float(np.nansum(m.solve_time)) for m in maps.values())
    lines += [
        "",
        "## Timing",
        "",
        f"{len(maps)} maps, {n_solves} MPC solves (plus the phase-1 cross-checks); total "
        f"solver time {solver_time:.1f} s "
        f"({1e3 * solver_time / max(n_solves, 1):.2f} ms per solve).",
        "",
        "Figures: " + ", ".join(f"`fig7_gamma_{g:.2f}.png`" for g in GAMMAS) + ".",
        "",
    ]
    return "\n".join(lines)


def run(
    out_dir: Path, *, quick: bool = False, jobs: int | None = None, barrier: str = "ball"
) -> Path:
    """Compute the maps, write ``points.csv``, the figures and ``summary.md``; return its path.

    Args:
        out_dir: output directory (created).
        quick: a 5 x 5 x 5 grid instead of 11 x 11 x 11.
        jobs: worker processes (default every core; 1 runs in this process).
        barrier: ``"ball"`` (the paper's, Fig. 7) or ``"half-space"`` (ref. [4]'s h = -x;
            ``python -m ocbf_gym.experiments.feasibility --barrier half-space``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = 5 if quick else 11
    given_jobs = jobs
    jobs = default_jobs() if jobs is None else int(jobs)
    maps, wall = compute(n, barrier=barrier, jobs=jobs)
    _write_csv(maps, out_dir / "points.csv")
    _plot(maps, out_dir)
    if barrier == "ball":
        command = command_line("feasibility", __name__, quick=quick, jobs=given_jobs)
    else:
        command = f"python -m {__name__} --barrier {barrier}" + " --quick" * quick
        command += f" --jobs {given_jobs}" if given_jobs is not None else ""
    write_verdicts(out_dir, check_claims(maps))
    summary = out_dir / "summary.md"
    summary.write_text(summarize(maps, n, wall, jobs, barrier, command))
    return summary


def main(argv: list[str] | None = None) -> int:
    """``python -m ocbf_gym.experiments.feasibility [--barrier half-space] [--out DIR] ...``"""
    import argparse

    ap = argparse.ArgumentParser(description="Fig. 7 feasibility maps (Sec. 5.2 (1))")
    ap.add_argument("--out", default="results/feasibility", help="output directory")
    ap.add_argument("--quick", action="store_true", help="5 x 5 x 5 grid")
    ap.add_argument("--jobs", type=int, default=None, help="worker processes")
    ap.add_argument("--barrier", choices=("ball", "half-space"), default="ball")
    args = ap.parse_args(argv)
    print(run(Path(args.out), quick=args.quick, jobs=args.jobs, barrier=args.barrier))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
