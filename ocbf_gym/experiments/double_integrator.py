"""Sec. 5.1 of the paper: the 2D double integrator around a static obstacle, Figs. 1-6.

Every run is a closed loop of ``DoubleIntegrator-v0`` at its paper set-up (start [-5,-5,0,0],
goal the origin, obstacle (-2,-2.25) with radius 1.5, |x_i| <= 5, |u_i| <= 1, dt = 0.2 s, cost
Q = 10 I, R = I, P = 100 I) for the 100 steps (20 s) of ref. [30]'s code, with
``MPCController`` and the form of the run.  The five comparisons:

1. ``conservative`` (Fig. 1): MPC-CBF gamma in {0.01, 0.1}, MPC-OCBF (15a) with W in
   {1e2, 1e3, 1e4, 1e5}, N = 8; and ``horizon2`` (Fig. 2): MPC-OCBF (15a) at N = 2 against
   MPC-CBF at N = 8 and at N = 2 (the paper: MPC-CBF "has no feasible solution when N = 2");
2. ``aggressive`` (Fig. 3): MPC-CBF gamma in {0.9, 1.0}, MPC-OCBF (15b), the same weights;
3. ``user-defined`` (Fig. 4): MPC-CBF gamma = 0.5 and MPC-OCBF (15c) gamma0 = 0.5, W = 1e2;
4. ``odcbf`` (Fig. 5): MPC-ODCBF gamma in {0.3, 0.8} (p_w = 1e2, omega0 = 1) against MPC-OCBF
   (15c) gamma0 in {0.3, 0.8}, W = 1e2; the decay coefficient plotted is omega_k (1 - gamma) and
   1 - gamma_k;
5. ``gocbf`` (Fig. 6): MPC-GOCBF s0 in {0, 1, 2}, W_S = 1e2, against MPC-DC.

What is plotted over time is the first stage of each solve (gamma_0, omega_0, S_0), which is
what acts on the applied input.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from .. import forms
from ..controllers import MPCController
from ..executors import TaskError, run_tasks

__all__ = ["COMPARISONS", "ClosedLoop", "Run", "run", "run_closed_loop"]

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
WEIGHTS = (1e2, 1e3, 1e4, 1e5)


@dataclass(frozen=True)
class Run:
    """One closed loop of a comparison: a label, a form (name + parameters) and a horizon."""

    label: str
    form: str
    params: dict = field(default_factory=dict)
    horizon: int = 8

    def make_form(self) -> forms.CBFForm:
        return forms.make(self.form, **self.params)


def _w(w: float) -> str:
    return f"1e{int(np.log10(w))}"


#: comparison name -> (paper figure, runs)
COMPARISONS: dict[str, tuple[str, tuple[Run, ...]]] = {
    "conservative": (
        "Fig. 1",
        (
            Run("MPC-CBF g=0.01", "dcbf", {"gamma": 0.01}),
            Run("MPC-CBF g=0.1", "dcbf", {"gamma": 0.1}),
            *(Run(f"MPC-OCBF W={_w(w)}", "ocbf-conservative", {"weight": w}) for w in WEIGHTS),
        ),
    ),
    "horizon2": (
        "Fig. 2",
        (
            Run("MPC-CBF g=0.01 N=8", "dcbf", {"gamma": 0.01}),
            Run("MPC-CBF g=0.1 N=8", "dcbf", {"gamma": 0.1}),
            Run("MPC-CBF g=0.01 N=2", "dcbf", {"gamma": 0.01}, horizon=2),
            Run("MPC-CBF g=0.1 N=2", "dcbf", {"gamma": 0.1}, horizon=2),
            *(
                Run(f"MPC-OCBF W={_w(w)} N=2", "ocbf-conservative", {"weight": w}, horizon=2)
                for w in WEIGHTS
            ),
        ),
    ),
    "aggressive": (
        "Fig. 3",
        (
            Run("MPC-CBF g=0.9", "dcbf", {"gamma": 0.9}),
            Run("MPC-CBF g=1.0", "dcbf", {"gamma": 1.0}),
            *(Run(f"MPC-OCBF W={_w(w)}", "ocbf-aggressive", {"weight": w}) for w in WEIGHTS),
        ),
    ),
    "user-defined": (
        "Fig. 4",
        (
            Run("MPC-CBF g=0.5", "dcbf", {"gamma": 0.5}),
            Run("MPC-OCBF g0=0.5 W=1e2", "ocbf-target", {"gamma0": 0.5, "weight": 1e2}),
        ),
    ),
    "odcbf": (
        "Fig. 5",
        (
            Run("MPC-ODCBF g=0.3", "odcbf", {"gamma": 0.3, "weight": 1e2, "omega0": 1.0}),
            Run("MPC-OCBF g0=0.3", "ocbf-target", {"gamma0": 0.3, "weight": 1e2}),
            Run("MPC-ODCBF g=0.8", "odcbf", {"gamma": 0.8, "weight": 1e2, "omega0": 1.0}),
            Run("MPC-OCBF g0=0.8", "ocbf-target", {"gamma0": 0.8, "weight": 1e2}),
        ),
    ),
    "gocbf": (
        "Fig. 6",
        (
            Run("MPC-DC", "dc"),
            *(Run(f"MPC-GOCBF S0={s0:g}", "gocbf", {"s0": s0, "weight": 1e2}) for s0 in (0, 1, 2)),
        ),
    ),
}


@dataclass
class ClosedLoop:
    """Data of one closed loop.

    Attributes:
        states: (T+1, 4) states [m, m, m/s, m/s].
        inputs: (T, 2) applied inputs [m/s^2].
        h: (T+1,) barrier value of Eq. (22) [m^2].
        variable: the form's variable name or None.
        v0: (T,) first-stage value of the form's variable (gamma_0, omega_0 or S_0), NaN if none.
        decay: (T,) actual first-stage decay coefficient (1-gamma_0 or omega_0 (1-gamma)), NaN
            where the form has none.
        success: (T,) solver success per step.
        fallback: (T,) fallback used per step ("" if none).
        solve_time: (T,) solver wall time [s].
        iterations: (T,) solver iterations.
        dt: time step [s].
    """

    states: np.ndarray
    inputs: np.ndarray
    h: np.ndarray
    variable: str | None
    v0: np.ndarray
    decay: np.ndarray
    success: np.ndarray
    fallback: list[str]
    solve_time: np.ndarray
    iterations: np.ndarray
    dt: float

    @property
    def infeasible_steps(self) -> int:
        return int(np.sum(~self.success))

    @property
    def path_length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.states[:, :2], axis=0), axis=1)))

    def time_to_goal(self, tol: float = 0.1) -> float:
        """First time [s] the position is within ``tol`` m of the origin and speed below ``tol``.

        NaN if never.
        """
        pos = np.linalg.norm(self.states[:, :2], axis=1)
        vel = np.linalg.norm(self.states[:, 2:], axis=1)
        hit = np.flatnonzero((pos <= tol) & (vel <= tol))
        return float(hit[0] * self.dt) if hit.size else float("nan")


def run_closed_loop(
    form: forms.CBFForm | str,
    horizon: int = 8,
    steps: int = 100,
    *,
    backend: str | None = None,
    env_kwargs: dict | None = None,
) -> ClosedLoop:
    """Run ``MPCController`` with ``form`` on ``DoubleIntegrator-v0`` for ``steps`` steps.

    The episode runs the full ``steps`` (``terminate_on_goal=False``) unless it collides.
    """
    kwargs = {"terminate_on_goal": False, "max_episode_steps": steps, **(env_kwargs or {})}
    env = gym.make(ENV_ID, **kwargs)
    ctrl = MPCController.from_env(env, horizon=horizon, form=form, backend=backend)
    obs, info = env.reset(seed=0)
    states, inputs, hs = [env.unwrapped.state], [], [info["h_min"]]
    v0, decay, ok, fb, st, it = [], [], [], [], [], []
    for _ in range(steps):
        ctrl.predict(obs)
        sol = ctrl.last_solution
        obs, _, terminated, truncated, info = env.step(sol.applied)
        states.append(env.unwrapped.state)
        inputs.append(sol.applied)
        hs.append(info["h_min"])
        has_v = sol.v.size > 0
        v0.append(float(sol.v[0, 0]) if has_v else np.nan)
        d = ctrl.form.decay_coefficient(sol.v[0, 0] if has_v else None)
        decay.append(np.nan if d is None else d)
        ok.append(sol.success)
        fb.append(sol.fallback or "")
        st.append(sol.solve_time)
        it.append(sol.iterations)
        if terminated or truncated:
            break
    env.close()
    return ClosedLoop(
        states=np.array(states),
        inputs=np.array(inputs),
        h=np.array(hs),
        variable=ctrl.form.variable,
        v0=np.array(v0),
        decay=np.array(decay),
        success=np.array(ok, dtype=bool),
        fallback=fb,
        solve_time=np.array(st),
        iterations=np.array(it),
        dt=env.unwrapped.system.dt,
    )


def _task(item: tuple[str, Run, int]) -> ClosedLoop:
    _, r, steps = item
    return run_closed_loop(r.make_form(), r.horizon, steps)


def _summary_rows(runs: tuple[Run, ...], loops: list[ClosedLoop]) -> list[dict]:
    rows = []
    for r, cl in zip(runs, loops, strict=True):
        rows.append(
            {
                "run": r.label,
                "N": r.horizon,
                "min h [m^2]": float(np.min(cl.h)),
                "time to goal [s]": cl.time_to_goal(),
                "path length [m]": cl.path_length,
                "infeasible steps": cl.infeasible_steps,
                "steps": len(cl.inputs),
                "mean solve [ms]": 1e3 * float(np.mean(cl.solve_time)),
                "median solve [ms]": 1e3 * float(np.median(cl.solve_time)),
            }
        )
    return rows


def _markdown_table(rows: list[dict]) -> str:
    if not rows:
        return ""
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        cells = []
        for k in keys:
            v = row[k]
            if isinstance(v, float):
                cells.append("—" if np.isnan(v) else f"{v:.3f}")
            else:
                cells.append(str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _plot(
    name: str, fig_name: str, runs: tuple[Run, ...], loops: list[ClosedLoop], path: Path
) -> None:
    from ..envs.double_integrator import DEFAULT_OBSTACLES
    from ..envs.rendering import require_matplotlib

    plt = require_matplotlib()
    from matplotlib.patches import Circle

    has_var = any(cl.variable is not None for cl in loops)
    colors = [f"C{i % 10}" for i in range(len(runs))]  # one colour per run in every panel
    ncols = 3 if has_var else 2
    fig, axes = plt.subplots(1, ncols, figsize=(5 * ncols, 4.4))
    ax = axes[0]
    for ox, oy, r in DEFAULT_OBSTACLES:
        ax.add_patch(Circle((ox, oy), r, color="tab:red", alpha=0.35))
    for r, cl, c in zip(runs, loops, colors, strict=True):
        ax.plot(cl.states[:, 0], cl.states[:, 1], label=r.label, lw=1.3, color=c)
    ax.plot(-5, -5, "D", color="tab:blue")
    ax.plot(0, 0, "D", color="tab:red")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{fig_name}a: trajectories")
    ax.legend(fontsize=7)
    if has_var:
        ax = axes[1]
        for r, cl, c in zip(runs, loops, colors, strict=True):
            if cl.variable is None:
                continue
            t = np.arange(len(cl.v0)) * cl.dt
            if name == "odcbf":
                ax.plot(t, cl.decay, label=r.label, color=c)
                ax.set_ylabel("decay coefficient: omega(1-g) / 1-g_k")
            else:
                ax.plot(t, cl.v0, label=r.label, color=c)
                ax.set_ylabel(cl.variable)
        ax.set_xlabel("t [s]")
        ax.set_title(f"{fig_name}b: first-stage variable")
        ax.legend(fontsize=7)
    ax = axes[-1]
    for r, cl, c in zip(runs, loops, colors, strict=True):
        ax.plot(np.arange(len(cl.h)) * cl.dt, cl.h, label=r.label, color=c)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("h(x) [m^2]")
    ax.set_title(f"{fig_name}{'c' if has_var else 'b'}: barrier")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(out_dir: Path, *, quick: bool = False, jobs: int | None = None) -> Path:
    """Run the five comparisons; write ``<name>.png``, ``<name>.json`` and ``summary.md``.

    Args:
        out_dir: output directory (created).
        quick: 30 steps instead of 100 (smoke test).
        jobs: worker processes (default: every core).

    Returns:
        Path of ``summary.md``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = 30 if quick else 100
    items = [(name, r, steps) for name, (_, runs) in COMPARISONS.items() for r in runs]
    results: dict[int, ClosedLoop] = {}
    for i, res in run_tasks(_task, items, jobs=jobs, desc="Sec. 5.1 closed loops"):
        if isinstance(res, TaskError):
            raise RuntimeError(f"closed loop {items[i][1].label} failed: {res.error}")
        results[i] = res
    lines = [
        "# Sec. 5.1: double integrator (Figs. 1-6)",
        "",
        f"Closed loops of {steps} steps (dt = 0.2 s) from [-5, -5, 0, 0]; obstacle (-2, -2.25),"
        " r = 1.5. 'time to goal': first time within 0.1 m and 0.1 m/s of the origin. "
        "'infeasible steps': solves that failed (the controller then applied its fallback).",
        "",
    ]
    k = 0
    for name, (fig_name, runs) in COMPARISONS.items():
        loops = [results[k + j] for j in range(len(runs))]
        k += len(runs)
        rows = _summary_rows(runs, loops)
        _plot(name, fig_name, runs, loops, out_dir / f"{name}.png")
        data = {
            r.label: {
                **asdict(r),
                "states": cl.states.tolist(),
                "h": cl.h.tolist(),
                "v0": cl.v0.tolist(),
                "decay": cl.decay.tolist(),
                "success": cl.success.tolist(),
                "fallback": cl.fallback,
                "solve_time": cl.solve_time.tolist(),
            }
            for r, cl in zip(runs, loops, strict=True)
        }
        (out_dir / f"{name}.json").write_text(json.dumps(data, default=float))
        lines += [
            f"## {name} ({fig_name})",
            "",
            f"![{name}]({name}.png)",
            "",
            _markdown_table(rows),
            "",
        ]
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines))
    return summary
