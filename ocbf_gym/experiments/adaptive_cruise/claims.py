"""The claims of Sec. 5.2 (2) about Fig. 8 and their verdicts, computed from the episodes."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ...mpc import MPCSettings
from ..report import Claim
from .episodes import T_FINAL, V0S, metrics

__all__ = ["H_TOL", "PAPER_FIG8", "check_claims", "fmt"]

#: The claims of Sec. 5.2 (2) about Fig. 8 (text after the figure): the initial speeds [m/s]
#: at which the fixed-rate CLF-CBF-QP "becomes infeasible during the simulations" (as in
#: ref. [5]; the others, 26 and 28, do not), and the final h [m] each GOCBF-CLF-QP stays above
#: ("the final CBF value can increase from above 0 to above 9.7", Figs. 8b and 8e).
PAPER_FIG8: dict[str, Any] = {
    "fixed_rate_infeasible_v0": (30.0, 32.0),
    "final_h_above": {"gocbf25": 0.0, "gocbf40": 9.7},
}


#: [m] h this close below a bound is on it: the solver's constraint tolerance (check_tol).
H_TOL = MPCSettings().check_tol


def fmt(x, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def check_claims(episodes: Sequence[dict[str, Any]], duration: float) -> list[Claim]:
    """The verdicts of Fig. 8's claims (:data:`PAPER_FIG8`), from episodes of :func:`run_episode`.

    A claim about a controller or a speed that is not among ``episodes`` is not tested; the
    final-h claim needs the paper's full 30 s episodes.
    """
    runs = {(ep["controller"], ep["v0"]): metrics(ep) for ep in episodes}
    speeds = sorted({v for _, v in runs})
    over = f"over {duration:g} s"

    def have(*names: str) -> bool:
        return all((n, v) in runs for n in names for v in V0S)

    def failures(name: str) -> str:
        return ", ".join(
            f"v0={v:g}: " + ("none" if (m := runs[(name, v)])["first_failure"] is None else
                             f"{m['n_failed']} from {m['first_failure']:.2f} s")
            for v in speeds
            if (name, v) in runs
        )  # fmt: skip

    out = []
    bad = PAPER_FIG8["fixed_rate_infeasible_v0"]
    if have("cbf"):
        failed = {v for v in V0S if runs[("cbf", v)]["first_failure"] is not None}
        agree = all(runs[("cbf", v)]["n_disagree"] == 0 for v in V0S)
        holds, ours = failed == set(bad) and agree, f"failed QPs {over}: {failures('cbf')}"
        ours += "; the independent check agrees at every step" if agree else (
            "; the independent check disagrees at some steps")  # fmt: skip
    else:
        holds, ours = None, "not every v0 of Fig. 8 was run"
    out.append(
        Claim(
            "Fig. 8 (text)",
            "the fixed-rate CLF-CBF-QP becomes infeasible for v0 = 30 and 32 m/s",
            "a failed QP, confirmed infeasible by the independent check, for v0 = 30 and 32 "
            f"and none for 26 and 28, {over}",
            "infeasible for v0 = " + ", ".join(f"{v:g}" for v in bad),
            ours,
            holds,
        )
    )
    for names, label in ((("odcbf",), "the optimal-decay CLF-CBF-QP"),
                         (("gocbf25", "gocbf40"), "GOCBF-CLF-QP (s0 = 25, 40)")):  # fmt: skip
        ok = have(*names)
        out.append(
            Claim(
                "Fig. 8 (text)",
                f"{label} stays feasible at every v0",
                f"no failed QP at v0 = 26, 28, 30, 32, {over}",
                "feasible",
                "; ".join(f"{n}: {failures(n)}" for n in names) if ok else "not every v0 run",
                all(runs[(n, v)]["n_failed"] == 0 for n in names for v in V0S) if ok else None,
            )
        )
    above = PAPER_FIG8["final_h_above"]
    final = {n: [runs[(n, v)]["h_final"] for v in V0S] for n in above} if have(*above) else {}
    if not final:
        holds, ours = None, "not every v0 run"
    elif duration < T_FINAL:
        holds, ours = None, f"needs the {T_FINAL:g} s episodes (this run: {duration:g} s)"
    else:
        holds = all(min(final[n]) >= above[n] - H_TOL for n in above)
        ours = "; ".join(f"{n}: " + ", ".join(f"{h:.2f}" for h in final[n]) + " m" for n in above)
    out.append(
        Claim(
            "Figs. 8b, 8e",
            "a larger s0 keeps a larger final h: above 0 (s0 = 25) and above 9.7 m (s0 = 40)",
            f"final h at every v0 at least the paper's bound, to the solver's {H_TOL:g} m "
            "(after 30 s)",
            ", ".join(f"{n}: > {b:g} m" for n, b in above.items()),
            ours,
            holds,
        )
    )
    if have("gocbf25", "gocbf40"):
        t25 = [runs[("gocbf25", v)]["t_half"] for v in V0S]
        t40 = [runs[("gocbf40", v)]["t_half"] for v in V0S]
        inf = float("inf")
        holds = all((b if b is not None else inf) < (a if a is not None else inf)
                    for a, b in zip(t25, t40, strict=True))  # fmt: skip
        ours = "t_half (s0 = 25 / 40): " + ", ".join(
            f"{fmt(a)} / {fmt(b)} s" for a, b in zip(t25, t40, strict=True)
        )
    else:
        holds, ours = None, "not every v0 run"
    out.append(
        Claim(
            "Figs. 8a, 8d",
            "with s0 = 40 the speed decreases more quickly than with s0 = 25",
            "at every v0, s0 = 40 reaches half-way from v0 to the lead's 16 m/s sooner "
            f"(t_half; never counts as infinitely late), {over}",
            "sooner with s0 = 40",
            ours,
            holds,
        )
    )
    return out
