"""One closed loop of Fig. 8: a CLF-CBF-QP controller on ``AdaptiveCruise-v0`` from one v0."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

__all__ = ["CHECK_TOL", "QUICK_DURATION", "T_FINAL", "V0S", "metrics", "run_episode"]

log = logging.getLogger("ocbf_gym")

#: Initial speeds of Fig. 8 [m/s].
V0S = (26.0, 28.0, 30.0, 32.0)
#: Episode length [s] (the paper's 30 s; ref. [5] ran 12 s) and that of a ``quick`` run.
T_FINAL, QUICK_DURATION = 30.0, 5.0
#: Tolerance [m] of the independent feasibility check (tighter than the solver's check_tol,
#: so that a QP the solver reports infeasible is not called feasible by rounding).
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


def metrics(ep: dict[str, Any]) -> dict[str, Any]:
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


def job(args: tuple[str, float, float]) -> dict[str, Any]:
    t0 = time.perf_counter()
    ep = run_episode(*args)
    log.info("   %s v0=%g: %.1f s", args[0], args[1], time.perf_counter() - t0)
    return ep
