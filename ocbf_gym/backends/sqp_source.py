"""Changes to the generated C code of CasADi's ``sqpmethod`` (the ``"sqp-qrqp-c"`` backend).

``"sqp-qrqp-c"`` compiles the C code that CasADi generates for its SQP method (exact Hessian,
l1-merit line search) around the active-set QP solver qrqp.  Before compiling, the changes named
in :attr:`ocbf_gym.mpc.MPCSettings.codegen_changes` (default :data:`DEFAULT_CHANGES`) are
applied to that source.  Each one changes *how* the SQP gets to a KKT point (or, for
``"qp_failure_stop"``, how soon it gives up), never the conditions of its converged answer,
and every answer is still checked by the MPC (constraint violation and first-order
optimality), so a change can cost speed or an answer but never correctness.  The compiled solver
is the only implementation of its backend (it is compiled before the first solve), so a change
never makes results depend on when a compile finished.

``"first_hessian"`` (on by default)
    The first QP of a solve is built with the Hessian of the Lagrangian evaluated with the
    multipliers of the *equality* rows only (the dynamics gaps); the inequality multipliers
    (CBF and stage-term rows) enter from the second SQP iteration on.  Why: a warm start
    brings the previous solution's multipliers, shifted one stage; on a CBF row
    ``h(x_{k+1}) - (1 - gamma) h(x_k) >= 0`` they put the barrier's curvature into the
    Hessian with a negative sign (for the double integrator's circle: -2 lambda I on
    p_{k+1}), so the first QP is nonconvex and qrqp, starting from the shifted active set,
    alternates between enforcing and dropping constraints.  With the equality multipliers only
    (for linear dynamics: the cost's own Hessian, positive definite) the first QP is convex
    and the exact Hessian takes over at once.  A cold start (zero multipliers) is unchanged.
    ``benchmarks/sqp_changes.py`` measures it.
``"zero_step"`` (on by default)
    A step whose primal part vanishes (``||dx||_inf`` at most the SQP's ``min_step_size``) is
    taken whole.  The point does not move, so the l1 merit function cannot decrease beyond
    rounding, and CasADi's Armijo test then fails on the rounding of the constraint violation
    alone (``sigma * 4e-16`` against zero), backtracks to its limit and accepts ``t = 0.64``,
    which blends the multipliers as ``0.36 lam + 0.64 lam_QP``; the SQP then stops (its step
    is below ``min_step_size``) with multipliers off by a third, and the MPC's KKT test
    rejects a point that is optimal.  The full step gives the QP's multipliers.  Where it
    matters: a cold start at the optimum itself (a filter at rest in a corner of its box,
    the proposal pointing into the wall: zero input is both the guess and the answer).
``"qp_failure_stop"`` (on by default)
    The SQP stops when its QP has failed (qrqp at its iteration cap, or without a search
    direction) in :data:`QP_FAILURES_TO_STOP` SQP iterations in a row.  CasADi's SQP takes
    a failed QP's step and goes on to its own cap; where the QPs keep failing it does not
    converge, and those iterations, each a QP at qrqp's cap, make the most expensive fast
    solves of a filter.  The point where it stops is checked as any answer (and rejected),
    so the MPC's retry and rescues take over as they would after the cap, sooner.  Why a
    run of four: an isolated failure is common on the way to an accepted answer (the first
    QPs start from a shifted or blended active set), a run of them is not; on the
    double-integrator filters of ``benchmarks/qp_failure_stop.py`` a run of four turns 8 of
    about 10,000 accepted fast answers into rejected ones, a run of two 82.  It only
    shortens solves: the conditions of an accepted answer are unchanged.
``"qp_warm_start_last"`` (off)
    Warm-start the QP of every SQP iteration after the first from the previous QP's
    multipliers instead of CasADi's line-search blend ``(1 - t) lam + t lam_QP`` (whose
    nonzero pattern is the union of two active sets, a singular start for qrqp).  It changes
    the path of cold starts too, so generated and interpreted SQP then differ even from zero
    multipliers; it stays an option.

A change whose anchor is not found in the source (another CasADi version) is skipped with a
warning: the solver is then CasADi's own.
"""

from __future__ import annotations

import re
import warnings

__all__ = ["DEFAULT_CHANGES", "KNOWN_CHANGES", "QP_FAILURES_TO_STOP", "patch_sqp_source"]

#: Every change :func:`patch_sqp_source` knows.
KNOWN_CHANGES = ("first_hessian", "zero_step", "qp_failure_stop", "qp_warm_start_last")

#: The changes applied to the generated SQP unless the MPC's settings name others.
DEFAULT_CHANGES: tuple[str, ...] = ("first_hessian", "zero_step", "qp_failure_stop")

#: QPs failing in a row after which ``"qp_failure_stop"`` ends the SQP.
QP_FAILURES_TO_STOP = 4


def patch_sqp_source(text: str, n_x: int, n_g: int, changes=None) -> str:
    """``text`` (a generated ``sqpmethod``) with ``changes`` applied.

    Args:
        text: C source from ``casadi.CodeGenerator`` holding one ``sqpmethod`` function.
        n_x: number of decision variables of the NLP.
        n_g: number of constraint rows of the NLP.
        changes: names from :data:`KNOWN_CHANGES`; None means :data:`DEFAULT_CHANGES`.

    Returns:
        The changed source (``text`` itself if nothing applies).

    Raises:
        ValueError: for an unknown change name.
    """
    changes = tuple(dict.fromkeys(DEFAULT_CHANGES if changes is None else changes))  # no repeats
    unknown = [c for c in changes if c not in KNOWN_CHANGES]
    if unknown:
        raise ValueError(f"unknown SQP change(s) {unknown}; expected names from {KNOWN_CHANGES}")
    for change in changes:
        new = _APPLY[change](text, n_x, n_g)
        if new is None:
            warnings.warn(
                f"the generated SQP does not have the expected form; change {change!r} skipped "
                "(the solver is CasADi's own)",
                RuntimeWarning,
                stacklevel=2,
            )
        else:
            text = new
    return text


_DECL = "  int ret;\n"  # the last declaration of the generated solver function


def _locals_at(text: str, pos: int) -> int:
    """Where the declarations of the generated function holding ``pos`` end (-1: not
    found); a change's own variables go there (C90: declarations first).  A change that
    edits ``text`` after this point (its body) keeps the position valid."""
    fn_start = text.rfind("static int casadi_f", 0, pos)
    decl = text.find(_DECL, fn_start, pos) if fn_start >= 0 else -1
    return decl + len(_DECL) if decl >= 0 else -1


def _first_hessian(text: str, n_x: int, n_g: int) -> str | None:
    if n_g == 0:
        return text  # no constraint rows: nothing to leave out
    head = "/* Update/reset exact Hessian */"
    if text.count(head) != 1:
        return None
    start = text.index(head)
    line = re.compile(rf"\n(\s*)d->arg\[3\] = d_nlp\.lam\+{n_x};\n")
    m = line.search(text, start, start + 300)
    decl = _locals_at(text, start)
    if m is None or decl < 0:
        return None
    ind = m.group(1)
    body = (
        f"\n{ind}if (iter_count == 0) {{\n"
        f"{ind}  /* ocbf_gym: first QP of a solve without the inequality multipliers */\n"
        f"{ind}  for (ocbf_i = 0; ocbf_i < {n_g}; ++ocbf_i) ocbf_lam_h[ocbf_i] =\n"
        f"{ind}    d_nlp.lbz[{n_x}+ocbf_i] == d_nlp.ubz[{n_x}+ocbf_i]\n"
        f"{ind}    ? d_nlp.lam[{n_x}+ocbf_i] : 0.;\n"
        f"{ind}  d->arg[3] = ocbf_lam_h;\n"
        f"{ind}}} else {{\n"
        f"{ind}  d->arg[3] = d_nlp.lam+{n_x};\n"
        f"{ind}}}\n"
    )
    text = text[: m.start()] + body + text[m.end() :]
    return text[:decl] + f"  casadi_int ocbf_i;\n  casadi_real ocbf_lam_h[{n_g}];\n" + text[decl:]


def _zero_step(text: str, n_x: int, n_g: int) -> str | None:
    loop = "    /* Line-search loop */\n"
    armijo = re.compile(r"if \(l1_cand <= l1 \+ t \* [0-9.e+-]+\* tl1\)")
    floor = re.compile(r"dx_norminf <= ([0-9.e+-]+)\) break;")
    if text.count(loop) != 1 or len(armijo.findall(text)) != 1 or len(floor.findall(text)) != 1:
        return None
    decl = _locals_at(text, text.index(loop))
    if decl < 0:
        return None
    step_floor = floor.search(text).group(1)
    text = text.replace(
        loop, f"    ocbf_dx_inf = casadi_norm_inf({n_x}, d->dx);  /* ocbf_gym: zero step */\n{loop}"
    )
    m = armijo.search(text)
    accept = f"({m.group(0)[3:]} || ocbf_dx_inf <= {step_floor})"
    text = text[: m.start()] + "if " + accept + text[m.end() :]
    return text[:decl] + "  casadi_real ocbf_dx_inf;\n" + text[decl:]


def _qp_warm_start_last(text: str, n_x: int, n_g: int) -> str | None:
    anchor = f"/* Initial guess */\n    casadi_copy(d_nlp.lam, {n_x + n_g}, d->dlam);"
    if text.count(anchor) != 1:
        return None
    # d->dlam still holds the last QP's multipliers (the line search only reads it)
    new = anchor.replace("casadi_copy(", "if (iter_count == 0) casadi_copy(")
    return text.replace(anchor, new)


_QP_CALL = re.compile(
    r"\n(\s*)ret = casadi_f\d+\(d->arg, d->res, d->iw, d->w, 0\);"
    r"\n\s*if \(ret == -1000\) return -1000;"
)  # the SQP's QP solve (its other calls test their return code in the ``if``)


def _qp_failure_stop(text: str, n_x: int, n_g: int) -> str | None:
    if len(_QP_CALL.findall(text)) != 1:
        return None
    m = _QP_CALL.search(text)
    decl = _locals_at(text, m.start())
    if decl < 0:
        return None
    k = QP_FAILURES_TO_STOP
    ind = m.group(1)
    stop = (
        f"\n{ind}/* ocbf_gym: stop after {k} QPs in a row failed */"
        f"\n{ind}ocbf_qp_fails = ret == 0 ? 0 : ocbf_qp_fails + 1;"
        f"\n{ind}if (ocbf_qp_fails >= {k}) break;"
    )
    text = text[: m.end()] + stop + text[m.end() :]
    return text[:decl] + "  casadi_int ocbf_qp_fails = 0;\n" + text[decl:]


_APPLY = {
    "first_hessian": _first_hessian,
    "zero_step": _zero_step,
    "qp_failure_stop": _qp_failure_stop,
    "qp_warm_start_last": _qp_warm_start_last,
}
