"""The claims of Sec. 5.1 (Figs. 1-6) and their verdicts, computed from the closed loops.

The paper states these claims in words about its figures; the only numbers it gives are the
solve times of Fig. 1 (:data:`PAPER_SOLVE_TIME_MS`).  Each claim is turned into a test that the
closed loops can fail, with the tolerances below; the tolerances come from the set-up (the
range of gamma, the obstacle's size, the solver's accuracy), not from a run.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ..report import Claim
from .closed_loop import ClosedLoop, Run

__all__ = [
    "EXACT_PATH_TOL",
    "GAMMA_TOL",
    "PAPER_SOLVE_TIME_MS",
    "SAME_PATH_TOL",
    "check_claims",
    "past_obstacle",
]

#: Sec. 5.1 (1), the text after Fig. 2: per-step solve time [ms] (mean, std) of MPC-CBF and
#: MPC-OCBF in Fig. 1, on "a notebook PC with 1.8 GHz CPU" with MATLAB, YALMIP and IPOPT.
PAPER_SOLVE_TIME_MS = {"MPC-CBF": (21.6, 6.7), "MPC-OCBF": (39.4, 14.5)}
#: [-] gamma_k closer than this to a value is "at" it: 0.1 % of gamma's range [0, 1] (an
#: interior-point solver stops short of an active bound by far less).
GAMMA_TOL = 1e-3
#: [m] two closed loops whose positions stay this close at every step are "almost the same":
#: 1/15 of the obstacle's radius of 1.5 m, below what a figure of the 10 m workspace resolves.
SAME_PATH_TOL = 0.1
#: [m] "exactly the same": equal up to the solver's accuracy (IPOPT's tolerance is 1e-8).
EXACT_PATH_TOL = 1e-6

_Loops = Mapping[str, Sequence[tuple[Run, ClosedLoop]]]


def past_obstacle(cl: ClosedLoop) -> np.ndarray:
    """(T,) True at the steps where the robot is closer to the goal (the origin) than the far
    edge of the obstacle is: from there on going to the goal and avoiding it no longer
    conflict."""
    from ...envs.double_integrator import DEFAULT_GOAL, DEFAULT_OBSTACLES

    ox, oy, r = DEFAULT_OBSTACLES[0]
    goal = np.asarray(DEFAULT_GOAL)
    edge = np.hypot(ox - goal[0], oy - goal[1]) - r
    return np.linalg.norm(cl.states[:-1, :2] - goal, axis=1) < edge


def _g(x: float) -> str:
    return f"{x:.3g}"


def _e(w: float) -> str:
    """A weight as a power of ten (1e2, not 1e+02)."""
    return f"1e{np.log10(w):.0f}" if np.log10(w).is_integer() else f"{w:g}"


def _pick(loops: _Loops, comparison: str, keep: Callable[[Run], bool]) -> list:
    return [(r, cl) for r, cl in loops[comparison] if keep(r)]


def _path_gap(a: ClosedLoop, b: ClosedLoop) -> float:
    """Largest distance [m] between the two positions at the same step (inf if the loops
    have different lengths, e.g. one ended in a collision)."""
    if a.states.shape != b.states.shape:
        return float("inf")
    return float(np.max(np.linalg.norm(a.states[:, :2] - b.states[:, :2], axis=1)))


def _increasing(values: Sequence[float]) -> bool:
    return all(a < b for a, b in itertools.pairwise(values))


def _fig1(loops: _Loops, replay: Mapping[str, np.ndarray] | None) -> list[Claim]:
    ocbf = _pick(loops, "conservative", lambda r: r.form == "ocbf-conservative")
    ws = ", ".join(_e(r.params["weight"]) for r, _ in ocbf)
    mins = [float(cl.h.min()) for _, cl in ocbf]
    means = [float(np.mean(cl.v0)) for _, cl in ocbf]
    out = [
        Claim(
            "Fig. 1a",
            "the larger W_gamma, the more conservative the MPC-OCBF (15a) trajectory",
            f"min h over the run strictly increases with W_gamma = {ws}",
            "qualitative",
            "min h = " + ", ".join(map(_g, mins)) + " m^2",
            _increasing(mins),
        ),
        Claim(
            "Fig. 1b",
            "the larger W_gamma, the smaller the optimized gamma",
            "mean of gamma_0 over the run strictly decreases with W_gamma",
            "qualitative",
            "mean gamma_0 = " + ", ".join(map(_g, means)),
            _increasing(means[::-1]),
        ),
    ]
    parts, ok, untested = [], True, False
    for r, cl in ocbf:
        past = past_obstacle(cl)
        w = f"W={_e(r.params['weight'])}"
        if not past.any():
            parts.append(f"{w}: never past the obstacle in {len(cl.v0)} steps")
            untested = True
            continue
        rise = float(cl.v0[~past].max() - cl.v0[0])
        after = float(cl.v0[past].max())
        ok &= rise > GAMMA_TOL and after <= GAMMA_TOL
        parts.append(f"{w}: rise {_g(rise)}, max after {_g(after)}")
    out.append(
        Claim(
            "Fig. 1b",
            "gamma rises while the constraints conflict and becomes as small as possible "
            "once the conflict vanishes",
            f"every W_gamma: max gamma_0 before the robot is past the obstacle exceeds the "
            f"first step's by > {GAMMA_TOL:g}, and gamma_0 <= {GAMMA_TOL:g} at every step "
            "after (past: closer to the goal than the obstacle's far edge)",
            "qualitative",
            "; ".join(parts),
            None if untested else ok,
        )
    )
    out.append(_solve_time_claim(loops, ocbf, replay))
    return out


def _solve_time_claim(loops: _Loops, ocbf, replay: Mapping[str, np.ndarray] | None) -> Claim:
    """Sec. 5.1 (1) from the replay (:func:`~.closed_loop.replay_solve_times`): the closed
    loops' own solve times compare different states at different moments (a loop that
    hovers at the obstacle solves harder problems, and the load changes between loops), so the
    verdict compares every Fig. 1 controller on the same observations, solved side by side."""
    cbf = _pick(loops, "conservative", lambda r: r.form == "dcbf")
    t_cbf = 1e3 * np.concatenate([cl.solve_time for _, cl in cbf])
    t_ocbf = 1e3 * np.concatenate([cl.solve_time for _, cl in ocbf])
    paper = PAPER_SOLVE_TIME_MS
    loops_text = (
        f"closed loops: CBF {np.mean(t_cbf):.3g}/{np.std(t_cbf):.2g} ms, OCBF "
        f"{np.mean(t_ocbf):.3g}/{np.std(t_ocbf):.2g} ms"
    )
    holds = None
    if replay is None:
        loops_text += "; not tested: the side-by-side replay did not run"
    else:
        r_cbf = 1e3 * np.concatenate([replay[r.label] for r, _ in cbf])
        r_ocbf = 1e3 * np.concatenate([replay[r.label] for r, _ in ocbf])
        m_cbf, m_ocbf = float(np.median(r_cbf)), float(np.median(r_ocbf))
        loops_text = (
            f"same observations, median: CBF {m_cbf:.3g} ms, OCBF {m_ocbf:.3g} ms "
            f"({m_ocbf / m_cbf:.3g}x, {r_cbf.size} and {r_ocbf.size} solves); {loops_text}"
        )
        holds = m_ocbf > m_cbf
    return Claim(
        "Sec. 5.1 (1)",
        "the optimizable gamma adds solve time: MPC-OCBF is slower per step than MPC-CBF",
        "median per-step solve of the MPC-OCBF controllers of Fig. 1 above the MPC-CBF ones', "
        "every controller solving the observations of every Fig. 1 loop side by side (the "
        "closed loops' mean/std shown as the paper gives them)",
        f"CBF {paper['MPC-CBF'][0]}/{paper['MPC-CBF'][1]} ms, OCBF "
        f"{paper['MPC-OCBF'][0]}/{paper['MPC-OCBF'][1]} ms",
        loops_text,
        holds,
    )


def _fig2(loops: _Loops, steps: int) -> list[Claim]:
    cbf = _pick(loops, "horizon2", lambda r: r.form == "dcbf" and r.horizon == 2)
    ocbf = _pick(loops, "horizon2", lambda r: r.form == "ocbf-conservative")
    ocbf_parts = [
        f"W={_e(r.params['weight'])}: {cl.infeasible_steps} infeasible steps"
        + (f", ended at step {len(cl.inputs)} of {steps}" if len(cl.inputs) < steps else "")
        + f", min h {_g(cl.h.min())}"
        for r, cl in ocbf
    ]
    complete = all(cl.infeasible_steps == 0 and len(cl.inputs) == steps for _, cl in ocbf)
    return [
        Claim(
            "Fig. 2",
            "MPC-CBF has no feasible solution at N = 2",
            "each MPC-CBF run (gamma = 0.01, 0.1) at N = 2 has at least one infeasible step",
            "no feasible solution",
            "; ".join(
                f"gamma={r.params['gamma']:g}: {cl.infeasible_steps} infeasible of "
                f"{len(cl.inputs)} steps"
                for r, cl in cbf
            ),
            all(cl.infeasible_steps > 0 for _, cl in cbf),
        ),
        Claim(
            "Fig. 2",
            "MPC-OCBF (15a) still produces various behaviours at N = 2",
            "every W_gamma: feasible at every step of the whole run, and min h strictly "
            "increases with W_gamma",
            "feasible, behaviours differ with W_gamma",
            "; ".join(ocbf_parts),
            complete and _increasing([float(cl.h.min()) for _, cl in ocbf]),
        ),
    ]


def _fig3(loops: _Loops) -> list[Claim]:
    ocbf = _pick(loops, "aggressive", lambda r: r.form == "ocbf-aggressive")
    ref = ocbf[0][1]
    gaps = [_path_gap(cl, ref) for _, cl in ocbf[1:]]
    lows = [float(cl.v0.min()) for _, cl in ocbf]
    return [
        Claim(
            "Fig. 3a",
            "with (15b) the trajectories for every W_gamma are almost the same",
            f"every run within {SAME_PATH_TOL:g} m of W_gamma = "
            f"{_e(ocbf[0][0].params['weight'])}'s at every step",
            "almost the same",
            "largest gap " + _g(max(gaps)) + " m",
            max(gaps) <= SAME_PATH_TOL,
        ),
        Claim(
            "Fig. 3b",
            "with (15b) gamma stays at 1",
            f"gamma_0 >= 1 - {GAMMA_TOL:g} at every step, every W_gamma",
            "gamma = 1",
            "min gamma_0 = " + ", ".join(f"{x:.6f}" for x in lows),
            min(lows) >= 1 - GAMMA_TOL,
        ),
    ]


def _fig4(loops: _Loops) -> list[Claim]:
    ((r, cl),) = _pick(loops, "user-defined", lambda r: r.form == "ocbf-target")
    g0 = r.params["gamma0"]
    past = past_obstacle(cl)
    peak = float(cl.v0.max())
    if not past.any():
        holds, ours = None, f"never past the obstacle in {len(cl.v0)} steps"
    else:
        off = float(max(abs(cl.v0[0] - g0), np.max(np.abs(cl.v0[past] - g0))))
        holds = off <= GAMMA_TOL and peak > g0 + GAMMA_TOL
        ours = f"first step and past the obstacle within {_g(off)} of gamma0; peak {_g(peak)}"
    return [
        Claim(
            "Fig. 4b",
            f"with (15c) gamma stays at gamma0 = {g0:g} except near the obstacle, where it "
            "rises, and returns",
            f"|gamma_0 - gamma0| <= {GAMMA_TOL:g} at the first step and at every step past "
            f"the obstacle; max gamma_0 > gamma0 + {GAMMA_TOL:g}",
            "qualitative",
            ours,
            holds,
        )
    ]


def _fig5(loops: _Loops) -> list[Claim]:
    pairs = []
    for r, cl in loops["odcbf"]:
        if r.form == "odcbf":
            g = r.params["gamma"]
            ((_, oc),) = _pick(loops, "odcbf", lambda q, g=g: q.params.get("gamma0") == g)
            pairs.append((g, cl, oc))
    gaps = [_path_gap(od, oc) for _, od, oc in pairs]
    spans = [(float(np.ptp(od.decay)), float(np.ptp(oc.decay))) for _, od, oc in pairs]
    return [
        Claim(
            "Fig. 5a",
            "MPC-ODCBF and MPC-OCBF (15c) give almost the same trajectories",
            f"for each gamma, the two runs within {SAME_PATH_TOL:g} m at every step",
            "almost the same",
            "; ".join(
                f"gamma={g:g}: gap {_g(x)} m" for (g, _, _), x in zip(pairs, gaps, strict=True)
            ),
            max(gaps) <= SAME_PATH_TOL,
        ),
        Claim(
            "Fig. 5b",
            "OCBF's decay coefficient 1 - gamma_k changes more in amplitude than ODCBF's "
            "omega_k (1 - gamma)",
            "for each gamma, peak-to-peak of the decay coefficient larger for OCBF",
            "larger for OCBF in both examples",
            "; ".join(
                f"gamma={g:g}: ODCBF {_g(a)}, OCBF {_g(b)}"
                for (g, _, _), (a, b) in zip(pairs, spans, strict=True)
            ),
            all(b > a for a, b in spans),
        ),
    ]


def _fig6(loops: _Loops) -> list[Claim]:
    ((_, dc),) = _pick(loops, "gocbf", lambda r: r.form == "dc")
    gocbf = _pick(loops, "gocbf", lambda r: r.form == "gocbf")
    s0 = {r.params["s0"]: cl for r, cl in gocbf}
    gap = _path_gap(s0[0], dc)
    mins = [float(s0[s].h.min()) for s in sorted(s0)]
    positive = [s for s in sorted(s0) if s > 0]
    return [
        Claim(
            "Fig. 6a",
            "MPC-GOCBF with S0 = 0 and MPC-DC are exactly the same",
            f"positions equal to {EXACT_PATH_TOL:g} m at every step",
            "exactly the same",
            f"largest gap {gap:.2g} m",
            gap <= EXACT_PATH_TOL,
        ),
        Claim(
            "Fig. 6a",
            "a larger S0 keeps a larger safety margin",
            "min h strictly increases with S0 = " + ", ".join(f"{s:g}" for s in sorted(s0)),
            "S0 = 2 more conservative than S0 = 1",
            "min h = " + ", ".join(map(_g, mins)) + " m^2",
            _increasing(mins),
        ),
        Claim(
            "Fig. 6b",
            "h is not always above S0 (GOCBF trades the margin for feasibility)",
            "min h < S0 for S0 = " + ", ".join(f"{s:g}" for s in positive),
            "h below S0 at times",
            "; ".join(f"S0={s:g}: min h {_g(s0[s].h.min())}" for s in positive),
            all(s0[s].h.min() < s for s in positive),
        ),
    ]


def check_claims(
    loops: _Loops, steps: int, replay: Mapping[str, np.ndarray] | None = None
) -> list[Claim]:
    """The verdicts of Sec. 5.1.

    Args:
        loops: comparison name (a key of :data:`COMPARISONS`) -> its (run, closed loop) pairs.
        steps: the number of steps every closed loop was run for.
        replay: run label -> per-solve times [s] of that run's controller on the Fig. 1
            loops' observations (:func:`~.closed_loop.replay_solve_times`), for the
            solve-time claim (None: that claim is not tested).
    """
    return [
        *_fig1(loops, replay),
        *_fig2(loops, steps),
        *_fig3(loops),
        *_fig4(loops),
        *_fig5(loops),
        *_fig6(loops),
    ]
