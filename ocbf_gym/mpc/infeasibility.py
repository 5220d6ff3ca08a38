"""``AffineCertificate``: a proof, from a step's affine rows alone, that no answer can pass.

The rows of the NLP whose Jacobian does not depend on the decision vector w (the dynamics
gaps of linear dynamics, affine stage rows) and the bounds on w (the input and state boxes)
describe a polyhedron that holds every feasible point.  One linear program finds the smallest
violation t* of that polyhedron that any w can reach, in the check's own measure (each bound's
violation relative to max(1, |bound|), :mod:`~ocbf_gym.mpc.check`)::

    min t  over (w, t >= 0)   s.t.   lo_i - t s_i <= a_i(p)' w + b_i(p) <= hi_i + t s_i,
                                     s_i = max(1, |lo_i|) or max(1, |hi_i|) (per side)

(every affine row and every bound on w, each finite side).  If t* exceeds ``check_tol`` by
more than :data:`MARGIN`, every point violates some row by more than the check lets an answer
through, whichever solver found it (:func:`~ocbf_gym.mpc.solution.assemble` requires
``max_violation <= check_tol`` for success): the step is infeasible, and the fallback chain
skips the rescues and IPOPT, which would spend milliseconds failing (IPOPT's restoration phase
takes 3-8 ms to declare such a step infeasible).

t* is at most the violation of any one point, so the LP runs only where the points at hand
(the chain's guess, the cold guess) violate those rows by more than that bound: on a problem
whose rows a point holds (the unicycle at rest satisfies its dynamics and its box) the proof
costs one compiled evaluation per point instead of the LP.

Where it matters: a step whose infeasibility takes several affine rows together (a state
that no input sequence of the horizon keeps inside the box, though each stage's row alone
could be met); where one row alone shows it (the state at the box's wall moving outwards,
the first stage's gap row), the bound of :mod:`~ocbf_gym.mpc.vertex_bound`, tried first,
proves it without the LP.  The certificate runs only when every answer of the chain so far
was infeasible, so a feasible step never pays for it; a solved LP is needed (otherwise: no
certificate, the chain goes on as before).

The LP is solved by HiGHS (dual simplex without presolve, deterministic), interpreted (it
runs rarely), called with its data through bound buffers; a solve that is not optimal raises
(``error_on_fail``), so no statistics are read for its status.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..backends.buffer import BufferedFunction, bound_buffer
from .transcription import Transcription

__all__ = ["MARGIN", "STATUS", "AffineCertificate"]

#: How far t* must exceed ``check_tol`` for a certificate: ten times HiGHS's primal and
#: dual feasibility tolerances (1e-7), so that the LP's own rounding cannot make one.
MARGIN = 1e-6

#: The status of a solution the certificate ended.
STATUS = "Infeasible_Affine_Rows"


class AffineCertificate:
    """The LP of the module docstring for the problem ``tr``, built once.

    Attributes:
        n_rows: affine rows of g in the LP (each finite side of them and of the bounds on w
            is one LP row).
    """

    def __init__(self, tr: Transcription) -> None:
        w, p, g = tr.nlp["x"], tr.nlp["p"], tr.nlp["g"]
        jac = ca.jacobian(g, w)
        rows = [i for i in range(tr.n_g) if not ca.depends_on(jac[i, :], w)]
        self.n_rows = len(rows)
        n = tr.n_w
        A = ca.densify(jac[rows, :]) if rows else ca.SX(0, n)
        b = ca.substitute(g[rows], w, ca.SX.zeros(n)) if rows else ca.SX(0, 1)
        lbg, ubg = np.asarray(tr.lbg, float)[rows], np.asarray(tr.ubg, float)[rows]
        lbw, ubw = np.asarray(tr.lbw, float), np.asarray(tr.ubw, float)
        eye = ca.SX.eye(n)
        blocks, lower, upper = [], [], []  # LP rows [a', -+s] with one-sided bounds
        viol = [ca.SX(0.0)]  # the check's measure of the same rows at a point w
        for mat, off, lo, hi in ((A, b, lbg, ubg), (eye, ca.SX.zeros(n), lbw, ubw)):
            for i in range(mat.shape[0]):
                value = ca.mtimes(mat[i, :], w) + off[i]
                if np.isfinite(hi[i]):  # a' w + b - s t <= hi
                    scale = max(1.0, abs(hi[i]))
                    blocks.append(ca.horzcat(mat[i, :], -scale))
                    lower.append(-np.inf)
                    upper.append(hi[i] - off[i])
                    viol.append((value - hi[i]) / scale)
                if np.isfinite(lo[i]):  # a' w + b + s t >= lo
                    scale = max(1.0, abs(lo[i]))
                    blocks.append(ca.horzcat(mat[i, :], scale))
                    lower.append(lo[i] - off[i])
                    upper.append(np.inf)
                    viol.append((lo[i] - value) / scale)
        M = ca.vertcat(*blocks) if blocks else ca.SX(0, n + 1)
        self._data = ca.Function("affine_lp_data", [p], [M, ca.vertcat(*lower), ca.vertcat(*upper)])
        at = ca.Function("affine_violation", [w, p], [ca.mmax(ca.vertcat(*viol))])
        self._at = BufferedFunction(at)  # a point's test costs microseconds, not tens
        # HiGHS without presolve: on these LPs of a few dozen rows presolve costs more than
        # it saves (the same t*, 1.4-1.8x faster)
        highs = {"output_flag": False, "threads": 1, "presolve": "off"}
        # error_on_fail: a call that returns is an optimal solve, so no statistics are read
        # (reading them took half a proof's time)
        self._lp = ca.conic(
            "affine_lp", "highs", {"a": M.sparsity()}, {"error_on_fail": True, "highs": highs}
        )
        # both called through bound buffers (the data function writes the LP's a, lba and
        # uba where the LP reads them): a Python call of each costs more than the LP's solve
        self._p = np.zeros(p.shape[0])
        lp_in = {name: np.zeros(self._lp.nnz_in(name)) for name in self._lp.name_in()}
        lp_in["g"][-1] = 1.0  # min t
        lp_in["lbx"][:] = np.r_[np.full(n, -np.inf), 0.0]
        lp_in["ubx"][:] = np.inf
        data_out = [lp_in["a"], lp_in["lba"], lp_in["uba"]]
        self._data_buf, self._data_eval = bound_buffer(self._data, [self._p], data_out)
        lp_out = [np.zeros(self._lp.nnz_out(i)) for i in range(self._lp.n_out())]
        self._x = lp_out[self._lp.index_out("x")]
        ins = [lp_in[name] for name in self._lp.name_in()]
        self._lp_buf, self._lp_eval = bound_buffer(self._lp, ins, lp_out)
        self._keep = (lp_in, lp_out)

    def violation(self, p: np.ndarray) -> float:
        """t* at the parameters ``p``: the smallest relative violation of the affine rows and
        the bounds that any point reaches; NaN when the LP did not solve."""
        self._p[:] = p
        self._data_eval()
        try:
            self._lp_eval()  # raises unless HiGHS reports the LP solved to optimality
        except RuntimeError:
            return float("nan")
        return float(self._x[-1])

    def violation_at(self, w: np.ndarray, p: np.ndarray) -> float:
        """The affine rows' and the bounds' largest relative violation at the point ``w`` (an
        upper bound on :meth:`violation`)."""
        return float(self._at(w, p)[0])

    def proves_infeasible(self, p: np.ndarray, check_tol: float, points=()) -> bool:
        """Whether no point at ``p`` can pass a check with ``check_tol``: t* above it by more
        than :data:`MARGIN` (NaN, an unsolved LP, proves nothing).  ``points``: decision
        vectors at hand; where one of them is within that bound, t* is too, and the LP does
        not run."""
        bound = check_tol + MARGIN
        if any(self.violation_at(w, p) <= bound for w in points):
            return False
        return self.violation(p) > bound
