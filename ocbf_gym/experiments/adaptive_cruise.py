"""Sec. 5.2 (2) of the paper: adaptive cruise control with CLF-CBF-QPs, Fig. 8.

Runs the four controllers of :data:`ocbf_gym.controllers.clf_cbf_qp.CONTROLLERS` (CLF-CBF-QP
with the fixed rate
0.5; ref. [5]'s optimal-decay CLF-CBF-QP, p_omega = 1e8, omega0 = 1; GOCBF-CLF-QP, W_S = 1e4,
s0 = 25 and 40) on ``ocbf_gym/AdaptiveCruise-v0`` from v0 in {26, 28, 30, 32} m/s, z0 = 100 m,
for 30 s (3000 QPs of horizon N = 1 each), and writes

- ``fig8_<controller>.png``: speed, h, the form's variable (omega in ref. [5]'s continuous
  convention, or S) and the applied input in kN over time, one colour per v0 (Fig. 8 (a)-(f)
  shows speed, h and S of the two GOCBF controllers);
- ``data/<controller>_v0<v0>.npz``: every recorded series;
- ``summary.md``: per run, the first time a QP failed (and whether the independent
  feasibility check of :func:`ocbf_gym.controllers.clf_cbf_qp.qp_feasible` agreed that it
  was infeasible), the
  number of failed steps, min h, final h, final speed, and the time the speed first came
  half-way from v0 down to the lead's 16 m/s ("slows down sooner").

A failed QP is recorded and the episode goes on with the documented fallback, full braking
u = -c_d m g (``fallback="backup"``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..checks import check_int

__all__ = ["V0S", "run", "run_episode"]

#: Initial speeds of Fig. 8 [m/s].
V0S = (26.0, 28.0, 30.0, 32.0)
#: Episode length [s] (the paper's 30 s; ref. [5] ran 12 s).
T_FINAL = 30.0
#: Tolerance [m] of the independent feasibility check (the solver's check_tol is 1e-6).
CHECK_TOL = 1e-7


def run_episode(
    controller: str, v0: float, duration: float = T_FINAL, *, stop_after_failure: int | None = None
) -> dict[str, Any]:
    """Run one controller from v0 [m/s] for ``duration`` seconds; every series as an array.

    ``stop_after_failure=n`` ends the run n steps after the first failed QP (for tests that
    only need to see it happen).

    Returns a dict of arrays of length n_steps (t [s] at the start of each step, v [m/s],
    z [m], h [m], u [N] applied, success, feasible (independent check), margin [m],
    var (omega_c or S; NaN for the fixed rate), delta (CLF slack), solve_time [s], fallback)
    plus the final state (``v_final``, ``h_final``) and scalars of the set-up.
    """
    import gymnasium as gym

    import ocbf_gym  # noqa: F401  (registers the env)
    from ocbf_gym import forms
    from ocbf_gym.controllers import clf_cbf_qp as acc

    env = gym.make("ocbf_gym/AdaptiveCruise-v0", v0=float(v0)).unwrapped
    dt = env.system.dt
    n = round(duration / dt)
    ctrl = acc.make_controller(env, controller)
    form = ctrl.form
    spec = acc.CONTROLLERS[controller]
    obs, info = env.reset()
    rec: dict[str, list] = {
        k: []
        for k in (
            "t",
            "v",
            "z",
            "h",
            "u",
            "success",
            "feasible",
            "margin",
            "var",
            "delta",
            "solve_time",
            "fallback",
            "status",
        )
    }
    for k in range(n):
        x = obs[:3].copy()
        feasible, margin = acc.qp_feasible(env.system, x, form, tol=CHECK_TOL)
        u, _ = ctrl.predict(obs)
        sol = ctrl.last_solution
        if isinstance(form, forms.ODCBF):
            var = float(acc.omega_continuous(sol.v[0, 0], form, spec["gamma"], dt))
        elif isinstance(form, forms.GOCBF):
            var = float(sol.v[0, 0])
        else:
            var = float("nan")
        rec["t"].append(k * dt)
        rec["v"].append(x[1])
        rec["z"].append(x[2])
        rec["h"].append(info["h_min"])
        rec["u"].append(float(sol.applied[0]))
        rec["success"].append(bool(sol.success))
        rec["feasible"].append(bool(feasible))
        rec["margin"].append(margin)
        rec["var"].append(var if sol.success else float("nan"))
        rec["delta"].append(float(sol.extra["delta"][0, 0]) if sol.success else float("nan"))
        rec["solve_time"].append(sol.solve_time)
        rec["fallback"].append(sol.fallback or "")
        rec["status"].append(sol.status)
        obs, _, terminated, _, info = env.step(u)
        if terminated:
            break
        if stop_after_failure is not None and not all(rec["success"]):
            if len(rec["success"]) - rec["success"].index(False) > stop_after_failure:
                break
    out = {k: np.asarray(v) for k, v in rec.items()}
    out.update(
        controller=controller,
        v0=float(v0),
        v_final=float(obs[1]),
        h_final=float(info["h_min"]),
        crashed=bool(info["crash"]),
    )
    return out


def _metrics(ep: dict[str, Any]) -> dict[str, Any]:
    fail = ~ep["success"]
    infeas = ~ep["feasible"]
    t = ep["t"]
    v0, vl = ep["v0"], 16.0
    half = np.nonzero(ep["v"] - vl <= 0.5 * (v0 - vl))[0]
    var = ep["var"][np.isfinite(ep["var"])]
    return {
        "first_failure": float(t[fail][0]) if fail.any() else None,
        "first_infeasible": float(t[infeas][0]) if infeas.any() else None,
        "n_failed": int(fail.sum()),
        "n_disagree": int((fail != infeas).sum()),
        "h_min": float(min(ep["h"].min(), ep["h_final"])),
        "h_final": ep["h_final"],
        "v_final": ep["v_final"],
        "t_half": float(t[half[0]]) if len(half) else None,
        "var_range": (float(var.min()), float(var.max())) if var.size else None,
        "solve_ms_median": 1e3 * float(np.median(ep["solve_time"])),
        "solve_ms_p95": 1e3 * float(np.percentile(ep["solve_time"], 95)),
    }


def _job(args: tuple[str, float, float]) -> dict[str, Any]:
    t0 = time.perf_counter()
    ep = run_episode(*args)
    print(f"   {args[0]} v0={args[1]:g}: {time.perf_counter() - t0:.1f} s", flush=True)
    return ep


_TITLES = {
    "cbf": "CLF-CBF-QP, fixed rate 0.5",
    "odcbf": "optimal-decay CLF-CBF-QP (ref. [5])",
    "gocbf25": "GOCBF-CLF-QP, s0 = 25, W_S = 1e4",
    "gocbf40": "GOCBF-CLF-QP, s0 = 40, W_S = 1e4",
}


def _plot(name: str, episodes: list[dict[str, Any]], path: Path) -> None:
    from ..envs.rendering import require_matplotlib

    plt = require_matplotlib()
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    var_label = {"odcbf": "omega (ref. [5]'s)", "gocbf25": "S [m]", "gocbf40": "S [m]"}
    for ep, color in zip(
        episodes, ("tab:blue", "tab:orange", "tab:green", "tab:red"), strict=False
    ):
        t = ep["t"]
        lab = f"v0 = {ep['v0']:g}"
        axes[0].plot(t, ep["v"], color=color, label=lab)
        axes[1].plot(t, ep["h"], color=color, label=lab)
        if name == "cbf":  # no variable: the independent feasibility margin instead
            axes[2].plot(t, ep["margin"] / 0.01, color=color, label=lab)
        else:
            axes[2].plot(t, ep["var"], color=color, label=lab)
        axes[3].plot(t, ep["u"] / 1e3, color=color, label=lab)
        fail = ~ep["success"]
        if fail.any():
            axes[1].plot(t[fail], ep["h"][fail], "x", color=color, ms=3)
            axes[3].plot(t[fail], ep["u"][fail] / 1e3, "x", color=color, ms=3)
    axes[0].set_ylabel("speed [m/s]")
    axes[1].set_ylabel("h = z - 1.8 v [m]")
    axes[1].axhline(0.0, color="k", lw=0.7)
    axes[2].set_ylabel(var_label.get(name, "CBF row at full braking [m/s]"))
    if name == "cbf":
        axes[2].axhline(0.0, color="k", lw=0.7)
        axes[2].set_title("< 0: QP infeasible", fontsize=9)
    axes[3].set_ylabel("u [kN]")
    for ax in axes:
        ax.set_xlabel("t [s]")
    axes[0].legend(fontsize=8)
    fig.suptitle(_TITLES[name] + "   (x: failed QP, full braking applied)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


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
        quick: 5 s episodes instead of 30 s (the fixed-rate infeasibility of v0 = 30, 32 comes
            before 3 s, the final values do not).
        jobs: worker processes (default: every core; at most the number of runs).
        duration: episode length [s] overriding ``quick``.
        controllers: subset of :data:`ocbf_gym.controllers.clf_cbf_qp.CONTROLLERS` (default
            all four).
        v0s: initial speeds (default :data:`V0S`).
    """
    from ..controllers.clf_cbf_qp import CONTROLLERS

    if duration is None:
        duration = 5.0 if quick else T_FINAL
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
        results = [_job(t) for t in tasks]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(_job, tasks))
    wall = time.perf_counter() - t0
    by_name: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    for ep in results:
        by_name[ep["controller"]].append(ep)
        np.savez_compressed(
            out_dir / "data" / f"{ep['controller']}_v0{ep['v0']:g}.npz",
            **{k: v for k, v in ep.items() if isinstance(v, np.ndarray)},
        )
    lines = [
        "# Sec. 5.2 (2): adaptive cruise control, Fig. 8",
        "",
        f"Episodes of {duration:g} s (dt = 0.01 s, {round(duration / 0.01)} QPs of "
        f"horizon 1 each), z0 = 100 m, v_l = 16 m/s, v_d = 30 m/s; {len(tasks)} runs in "
        f"{wall:.0f} s with {workers} worker(s).  A failed QP applies full braking.",
        "",
        "first failure: first time [s] a QP failed (solver status or constraint check); "
        "infeasible: first time the independent check "
        "(`ocbf_gym.controllers.clf_cbf_qp.qp_feasible`, the CBF row "
        "at full braking) says the QP has no solution; disagree: steps where the two differ; "
        "t_half: first time the speed is half-way from v0 to 16 m/s; var range: omega (ref. "
        "[5]'s continuous convention) or S over the successful steps.",
        "",
        "| controller | v0 [m/s] | first failure [s] | infeasible [s] | failed steps | disagree "
        "| min h [m] | final h [m] | final v [m/s] | t_half [s] | var range | solve ms "
        "median / p95 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, eps in by_name.items():
        for ep in sorted(eps, key=lambda e: e["v0"]):
            m = _metrics(ep)
            vr = "-" if m["var_range"] is None else "{:.4g} .. {:.4g}".format(*m["var_range"])
            lines.append(
                f"| {name} | {ep['v0']:g} | {_fmt(m['first_failure'])} | "
                f"{_fmt(m['first_infeasible'])} | {m['n_failed']} | {m['n_disagree']} | "
                f"{m['h_min']:.3f} | {m['h_final']:.3f} | {m['v_final']:.3f} | "
                f"{_fmt(m['t_half'])} | {vr} | {m['solve_ms_median']:.2f} / "
                f"{m['solve_ms_p95']:.2f} |"
            )
        _plot(name, sorted(eps, key=lambda e: e["v0"]), out_dir / f"fig8_{name}.png")
    lines += ["", "Figures: " + ", ".join(f"`fig8_{n}.png`" for n in names), ""]
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines))
    return summary
