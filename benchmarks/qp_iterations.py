"""Where the SQP backends' time goes: QP iterations per SQP iteration, step by step.

Diagnostic of the DCBF p95.  Drives the Sec. 5.1 closed loop (DI, N = 8, the
paper's start, 100 steps) with the interpreted ``"sqp-qrqp"`` backend, records what every
solve was given (parameters, primal guess, shifted multipliers), then replays each solve with
a Python copy of CasADi's ``sqpmethod`` as configured by ``ocbf_gym.backends.sqp.SQP_DEFAULTS``
(exact Hessian, l1-merit Armijo line search: 3 trials, factor 0.8, c1 = 1e-4; duals blended
``lam = (1 - t) lam + t lam_QP``) around CasADi's own ``qrqp``, and prints the QP iteration
count of every SQP iteration for the steps that need more than ``--min`` QP iterations in all.
A step's solve time is close to proportional to that total (~20 us per qrqp iteration here).

``--first-hessian`` builds the first QP of each solve without the inequality multipliers, as
the generated ``"sqp-qrqp-c"`` does (``ocbf_gym.backends.sqp_source``).  ``--warm-start last``
starts every QP after the first from the previous QP's multipliers instead of the blended ones (the
blend marks the union of two active sets as active, which makes qrqp start from a singular KKT
matrix); ``--log STEP,ITER`` prints qrqp's own iteration log of one QP (its "Enforced ... /
Dropped ... for regularity" notes show the cycling).

Usage::

    python benchmarks/qp_iterations.py
    python benchmarks/qp_iterations.py --form ocbf --warm-start last
    python benchmarks/qp_iterations.py --log 7,0
    python benchmarks/qp_iterations.py --first-hessian
"""

from __future__ import annotations

import argparse
import warnings

import casadi as ca
import gymnasium as gym
import numpy as np
from _replay import record_fast_solves
from _report import Report, add_out_argument

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.backends.sqp import SQP_DEFAULTS

FORMS = {
    "dcbf": forms.DCBF(0.1),
    "ocbf": forms.OCBF("conservative", 1e3),
    "gocbf": forms.GOCBF(1.0, 1e2),
}
QRQP_MAX_ITER = 25  # as in ocbf_gym.backends.sqp


def record(form, steps: int):
    """The MPC and the inputs of each of its solves along the closed loop."""
    env = gym.make("ocbf_gym/DoubleIntegrator-v0", terminate_on_goal=False)
    ctrl = MPCController.from_env(env, horizon=8, form=form, backend="sqp-qrqp")
    mpc = ctrl.mpc
    recorded = record_fast_solves(mpc)
    obs, _ = env.reset(seed=0)
    ctrl.reset()
    for _ in range(steps):
        action, _ = ctrl.predict(obs)
        obs, *_ = env.step(action)
    return mpc, [(p, w0, lam) for w0, p, lam in recorded]


class Replica:
    """CasADi's sqpmethod (exact Hessian, l1 line search) in Python around qrqp."""

    def __init__(
        self, mpc, warm_start: str, scaled: bool = True, first_hessian: bool = False
    ) -> None:
        tr = mpc.transcription
        nlp = tr.nlp
        # the objective scaling of the qrqp backends (Transcription.objective_scale)
        self.scale = mpc.objective_scale if scaled else 1.0
        x, p, f, g = nlp["x"], nlp["p"], self.scale * nlp["f"], nlp["g"]
        self.nx, ng = x.shape[0], g.shape[0]
        lam_g = ca.SX.sym("lam_g", ng)
        jac = ca.jacobian(g, x)
        self.fg = ca.Function("fg", [x, p], [f, ca.gradient(f, x), g, jac])
        lag_hess = ca.hessian(f + ca.dot(lam_g, g), x)[0]
        self.hess = ca.Function("lagrangian_hessian", [x, p, lam_g], [lag_hess])
        qp = {"h": self.hess.sparsity_out(0), "a": jac.sparsity()}
        opts = {"print_header": False, "error_on_fail": False, "max_iter": QRQP_MAX_ITER}
        self.qp = ca.conic("qp", "qrqp", qp, {**opts, "print_iter": False})
        self.qp_log = ca.conic("qp_log", "qrqp", qp, {**opts, "print_iter": True})
        self.lbz = np.concatenate([tr.lbw, tr.lbg])
        self.ubz = np.concatenate([tr.ubw, tr.ubg])
        self.warm_start = warm_start
        # the first QP without the inequality multipliers (ocbf_gym.backends.sqp_source)
        self.hess_mask = np.ones(ng)
        if first_hessian:
            self.hess_mask = (tr.lbg == tr.ubg).astype(float)
        self.tol = (SQP_DEFAULTS["tol_pr"], SQP_DEFAULTS["tol_du"] * self.scale)
        self.max_iter = SQP_DEFAULTS["max_iter"]

    def _viol(self, z):
        return np.maximum(0.0, np.maximum(self.lbz - z, z - self.ubz))

    def _eval(self, z, p):
        f, gf, g, jac = self.fg(z, p)
        return float(f), np.asarray(gf).ravel(), np.asarray(g).ravel(), jac

    def solve(self, p, w0, lam0, log_iter: int | None = None):
        """(converged, QP iterations per SQP iteration)."""
        nx = self.nx
        z = w0.copy()
        lam = np.zeros(len(self.lbz)) if lam0 is None else self.scale * np.concatenate(lam0)
        sigma, last_qp_lam, dx, counts = 0.0, None, np.zeros(nx), []
        for it in range(self.max_iter + 1):
            f, gf, g, jac = self._eval(z, p)
            zz = np.concatenate([z, g])
            grad_lag = gf + np.asarray(jac.T @ lam[nx:]).ravel() + lam[:nx]
            if self._viol(zz).max() < self.tol[0] and np.abs(grad_lag).max() < self.tol[1]:
                return True, counts
            if it == self.max_iter or (it >= 1 and np.abs(dx).max() <= 1e-12):
                return False, counts
            guess = last_qp_lam if (self.warm_start == "last" and it > 0) else lam
            qp = self.qp_log if log_iter == it else self.qp
            lam_h = lam[nx:] * self.hess_mask if it == 0 else lam[nx:]
            r = qp(
                h=self.hess(z, p, lam_h),
                g=gf,
                a=jac,
                lbx=self.lbz[:nx] - z,
                ubx=self.ubz[:nx] - z,
                lba=self.lbz[nx:] - g,
                uba=self.ubz[nx:] - g,
                x0=np.zeros(nx),
                lam_x0=guess[:nx],
                lam_a0=guess[nx:],
            )
            counts.append(int(qp.stats()["iter_count"]))
            dx = np.asarray(r["x"]).ravel()
            qp_lam = np.concatenate([np.ravel(r["lam_x"]), np.ravel(r["lam_a"])])
            sigma = max(sigma, 1.01 * np.abs(qp_lam).max())
            infeas = self._viol(zz).sum()
            merit, slope, t = f + sigma * infeas, gf @ dx - sigma * infeas, 1.0
            for trial in range(1, 4):
                f_c, _, g_c, _ = self._eval(z + t * dx, p)
                merit_c = f_c + sigma * self._viol(np.concatenate([z + t * dx, g_c])).sum()
                if merit_c <= merit + t * 1e-4 * slope or trial == 3:
                    break
                t *= 0.8
            lam = (1 - t) * lam + t * qp_lam
            last_qp_lam = qp_lam
            dx = t * dx
            z = z + dx
        return False, counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--form", choices=sorted(FORMS), default="dcbf")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--warm-start", choices=("blend", "last"), default="blend")
    ap.add_argument(
        "--unscaled", action="store_true", help="J as it is, without the objective scaling"
    )
    ap.add_argument(
        "--first-hessian",
        action="store_true",
        help="first QP without the inequality multipliers (the generated solver's change)",
    )
    ap.add_argument("--min", type=int, default=15, help="print steps with more QP iterations")
    ap.add_argument("--log", default=None, help="STEP,ITER: print qrqp's log of that QP")
    add_out_argument(ap, "qp_iterations")
    args = ap.parse_args(argv)
    rep = Report("QP iterations per SQP iteration (DI closed loop, N = 8)", args.out)
    log = tuple(int(v) for v in args.log.split(",")) if args.log else None
    warnings.simplefilter("ignore")
    mpc, inputs = record(FORMS[args.form], args.steps)
    replica = Replica(
        mpc, args.warm_start, scaled=not args.unscaled, first_hessian=args.first_hessian
    )
    total, failed, solves = 0, 0, 0
    lines = [
        f"{args.form}, objective scale {replica.scale:g}, warm start of the QPs: "
        f"{args.warm_start}, first Hessian without inequality multipliers: {args.first_hessian}",
        "step  converged  QP iterations per SQP iteration",
    ]
    for step, (p, w0, lam0) in enumerate(inputs):
        ok, counts = replica.solve(p, w0, lam0, log[1] if log and log[0] == step else None)
        total += sum(counts)
        solves += 1
        failed += not ok
        if sum(counts) > args.min:
            lines.append(f"{step:4d}  {ok!s:9s}  {counts}")
        if log and log[0] == step:
            break
    lines.append(f"total QP iterations {total} over {solves} solves, {failed} not converged")
    rep.add("```\n" + "\n".join(lines) + "\n```")
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
