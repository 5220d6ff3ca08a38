"""Fig. 8's adaptive-cruise closed loops (CLF-CBF-QP, N = 1): the QP path against IPOPT.

    python benchmarks/acc_qp.py [--v0 30] [--steps 3000] [--controllers odcbf,cbf] [--out -]

Three methods drive their own ``AdaptiveCruise-v0`` (v0 = 30 m/s) side by side in one process,
interleaved in blocks of ``--block`` steps (short enough that a load change hits every method,
long enough that IPOPT's working set does not evict the fast method's between its steps):

- ``qp path``: ``clf_cbf_qp.make_controller(env, name)`` (the default): the default backend
  detects the QP (:mod:`ocbf_gym.backends.qp`) and solves it with qrqp as generated C code,
  IPOPT (with the controllers' ``SOLVER_OPTIONS``) answering any rejected QP;
- ``ocbf_gym IPOPT``: ``make_controller(env, name, backend="ipopt")`` (IPOPT with
  ``SOLVER_OPTIONS``, cold-start retry);
- ``plain IPOPT QP``: a Python loop calling a CasADi IPOPT solver (default options, printing
  off, primal warm start) on the same QP written directly (:class:`PlainQP`): u, the CLF slack
  and the form's variable, full braking when it fails.

Timed per step: ``predict`` and ``env.step`` together (the loop as a user runs it).  Reported:
the loop time of each method, per-step median and p95, failed QPs, and the largest difference
of the applied force from the plain QP's [N].
"""

from __future__ import annotations

import argparse
import time
import warnings

import casadi as ca
import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, percentile

import ocbf_gym  # noqa: F401
from ocbf_gym import forms
from ocbf_gym.controllers import clf_cbf_qp as acc


class PlainQP:
    """The QP of one of Fig. 8's controllers, as a user would write it with CasADi + IPOPT.

    The same QP as the controller's (``clf_cbf_qp.make_form``'s discrete rows, so both solve
    one problem): variables (u [N], delta, v) with v the form's variable (omega_d of ``ODCBF``,
    S of ``GOCBF``, none for the fixed rate); parameters the observation [x1, v, z, v_d].
    Rows: the CLF L_f V + L_g V u + V <= delta at the measured state and the CBF row on
    h(x_1) = h + dt (L_f h + L_g h u); cost ((u - F_r) / m)^2 + delta^2 + the form's.
    """

    def __init__(self, system, name: str) -> None:
        s = system
        form = acc.make_form(name, s.dt)
        self.system = s
        u, delta, var = ca.SX.sym("u"), ca.SX.sym("delta"), ca.SX.sym("var")
        p = ca.SX.sym("p", 4)  # x1, v, z, v_d
        v, z, v_d = p[1], p[2], p[3]
        fr = s.rolling_resistance(v)
        h = z - 1.8 * v
        h1 = h + s.dt * (s.v_lead - v + 1.8 * fr / s.m - 1.8 / s.m * u)
        e = v - v_d
        clf = -2 * e * fr / s.m + e**2 + 2 * e / s.m * u - delta
        cost = ((u - fr) / s.m) ** 2 + delta**2
        lbv, ubv = 0.0, 0.0
        if isinstance(form, forms.DCBF):
            cbf = h1 - (1 - form.gamma) * h
        elif isinstance(form, forms.ODCBF):
            cbf = h1 - var * (1 - form.gamma) * h
            cost += form.weight * (var - form.omega0) ** 2
            lbv, ubv = 0.0, np.inf
        else:
            cbf = h1 - var
            cost += form.weight * (var - form.s0) ** 2
            lbv, ubv = 0.0, np.inf
        x = ca.vertcat(u, delta, var)
        opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
        self.solver = ca.nlpsol("plain_qp", "ipopt", {"x": x, "p": p, "f": cost,
                                "g": ca.vertcat(clf, cbf)}, opts)  # fmt: skip
        self.lbx = [s.u_lb[0], -np.inf, lbv]
        self.ubx = [s.u_ub[0], np.inf, ubv]
        self.guess = np.zeros(3)
        self.failures = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        res = self.solver(
            x0=self.guess, p=obs, lbx=self.lbx, ubx=self.ubx, lbg=[-np.inf, 0], ubg=[0, np.inf]
        )
        if not self.solver.stats()["success"]:
            self.failures += 1
            return self.system.u_lb.copy()  # full braking
        self.guess = np.asarray(res["x"]).ravel()
        return self.guess[:1].copy()


def _method(kind: str, env, name: str):
    if kind == "plain IPOPT QP":
        return PlainQP(env.unwrapped.system, name)
    return acc.make_controller(env, name, backend="ipopt" if kind == "ocbf_gym IPOPT" else None)


METHODS = ("qp path", "ocbf_gym IPOPT", "plain IPOPT QP")


def run(name: str, v0: float, steps: int, block: int) -> dict:
    """One closed loop per method, interleaved in blocks of ``block`` steps."""
    runs = {}
    for kind in METHODS:
        env = gym.make("ocbf_gym/AdaptiveCruise-v0", v0=v0)
        runs[kind] = {"env": env, "m": _method(kind, env, name), "t": [], "u": [], "fail": 0}
        runs[kind]["obs"] = env.reset(seed=0)[0]
    for start in range(0, steps, block):
        for kind, r in runs.items():
            _steps(kind, r, min(block, steps - start))
    runs["plain IPOPT QP"]["fail"] = runs["plain IPOPT QP"]["m"].failures
    backend = runs["qp path"]["m"].mpc.backend
    return {"runs": runs, "backend": backend}


def _steps(kind: str, r: dict, n: int) -> None:
    for _ in range(n):
        t0 = time.perf_counter()
        if kind == "plain IPOPT QP":
            a = r["m"].act(r["obs"])
        else:
            a, _ = r["m"].predict(r["obs"])
            r["fail"] += not r["m"].last_solution.success
        r["obs"], _, term, trunc, _ = r["env"].step(a)
        r["t"].append(time.perf_counter() - t0)
        r["u"].append(float(np.ravel(a)[0]))
        if term or trunc:
            r["obs"] = r["env"].reset(seed=0)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--v0", type=float, default=30.0)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--controllers", default="odcbf,cbf,gocbf25,gocbf40")
    parser.add_argument("--block", type=int, default=100, help="steps per interleaved block")
    add_out_argument(parser, "acc_qp")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    rep = Report("Fig. 8 closed loops: the QP path against IPOPT", args.out)
    rep.add(__doc__.split("\n\n", 2)[2].strip())
    rows, ratios = [], {}
    for name in args.controllers.split(","):
        res = run(name, args.v0, args.steps, args.block)
        runs = res["runs"]
        u_ref = np.asarray(runs["plain IPOPT QP"]["u"])
        total_plain = sum(runs["plain IPOPT QP"]["t"])
        for kind, r in runs.items():
            t = 1e3 * np.asarray(r["t"])
            label = f"{kind} ({res['backend']})" if kind == "qp path" else kind
            rows.append([
                name, label, f"{t.sum() / 1e3:.2f}", f"{total_plain / (t.sum() / 1e3):.1f}",
                f"{np.median(t):.3f}", f"{percentile(t, 95):.3f}", r["fail"],
                f"{np.max(np.abs(np.asarray(r['u']) - u_ref)):.2e}",
            ])  # fmt: skip
        ratios[name] = total_plain / sum(runs["qp path"]["t"])
    rep.table(
        ["controller", "method", "loop [s]", "plain / method", "step median [ms]",
         "step p95 [ms]", "failed QPs", "max abs u - u_plain [N]"],
        rows,
        note=f"v0 = {args.v0:g} m/s, {args.steps} steps per loop (predict + env.step), "
        f"interleaved in blocks of {args.block} steps.",
    )  # fmt: skip
    if "odcbf" in ratios:
        rep.target("ACC Fig. 8 loop (odcbf): plain IPOPT QP / QP path", ratios["odcbf"], 20)
    rep.write()


if __name__ == "__main__":
    main()
