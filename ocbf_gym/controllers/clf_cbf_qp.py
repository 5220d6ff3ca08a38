"""Adaptive cruise control as CLF-CBF-QP (ref. [5]; Sec. 5.2 (2) and Fig. 8 of the paper).

What the ACC controllers of Fig. 8 need on top of the generic MPC: ref. [5]'s QP cost
(:class:`ACCObjective`), its CLF row with slack (:class:`CLFConstraint`), the exact mapping of
its continuous-time CBF conditions onto the package's discrete forms, the controllers
(:func:`make_controller`) and an independent feasibility test of the horizon-1 QP
(:func:`qp_feasible`).

Model (Eq. 24, forward Euler), x = [x1, v, z]; barrier h = z - 1.8 v [m] with
L_f h = v_l - v + 1.8 F_r / m, L_g h = -1.8 / m; Lyapunov function V = (v - v_d)^2.  Ref. [5]
solves per step ``min ((u - F_r)/m)^2 + p delta^2 [+ p_omega (omega - omega0)^2]`` subject to
the CLF row ``L_f V + c V + L_g V u <= delta`` and the CBF row ``L_f h + L_g h u + gamma h >= 0``
(fixed rate) or ``... + omega gamma h >= 0`` (optimal decay), with u in [-c_d m g, c_a m g].

**Exact mapping.**  h is linear and the model forward Euler, so h(x_{k+1}) = h(x_k) +
dt (L_f h + L_g h u) holds exactly, and with a = gamma dt the fixed-rate row *is*
``DCBF(a)``: h_{k+1} >= (1 - a) h_k.  The optimal-decay row h_{k+1} >= (1 - a omega_c) h_k is
``ODCBF``'s h_{k+1} >= omega_d (1 - gamma_d) h_k exactly when omega_d (1 - gamma_d) =
1 - a omega_c; writing 1 - gamma_d = sigma a gives omega_c = 1/a - sigma omega_d and
``ODCBF(1 - sigma a, p_omega sigma^2, (1/a - omega0) / sigma)``, the same feasible set and
minimiser for any sigma.  sigma only sets the conditioning: sigma = 1 (or gamma_d = a) puts
the omega weight 1e8-1e12 beside the input's 1/m^2 = 3.7e-7, which IPOPT cannot step on, so
:func:`optimal_decay_form` uses sigma = 1e-2 (weight 1e4, as the GOCBF controller).
``ODCBF`` bounds omega_d >= 0, i.e. omega_c <= 1/a (h_{k+1} >= 0 at the extreme), a bound
ref. [5]'s QP does not have; the experiment reports the range omega_c takes.
The GOCBF-CLF-QP (Eqs. 18-19 at N = 1) is already discrete (``forms.GOCBF``).  The CLF row is
kept in ref. [5]'s continuous form at x_k (V is not linear, so its Euler step is not exact).

**Solving.**  Each step is a QP (its rows are affine in the decision variables once the state
is a parameter), which the default backend detects and solves as one; IPOPT with
:data:`SOLVER_OPTIONS` (tight constraint tolerance for a force of O(4000 N), adaptive barrier)
answers a rejected solve, and a failed warm-started solve is retried from the cold guess.  A
safety filter's cost is in N^2 rather than (m/s^2)^2, so :func:`filter_form` multiplies the
form weights by m^2.

**Infeasibility.**  The CLF has a free slack, so the QP is infeasible exactly when the CBF row
cannot be met inside the input bounds; L_g h < 0 makes full braking the least restrictive
input, where :func:`qp_feasible` checks the row.  Controllers fall back to full braking
(``fallback="backup"``, :class:`~ocbf_gym.envs.adaptive_cruise.FullBrake`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import forms
from ..forms import CBFForm
from ..mpc import MPCSettings
from ..objectives import Objective, StageTerm
from ..systems import AdaptiveCruise, System
from .policy import MPCController

__all__ = [
    "CONTROLLERS",
    "SOLVER_OPTIONS",
    "ACCObjective",
    "CLFConstraint",
    "filter_form",
    "fixed_rate_form",
    "make_controller",
    "make_form",
    "omega_continuous",
    "optimal_decay_form",
    "qp_feasible",
]


def _require_acc(name: str, system: Any) -> None:
    """TypeError unless ``system`` is the :class:`~ocbf_gym.systems.AdaptiveCruise` model."""
    if not isinstance(system, AdaptiveCruise):
        raise TypeError(
            f"{name} must be the AdaptiveCruise system (ocbf_gym.systems.AdaptiveCruise), "
            f"got {type(system).__name__}"
        )


def _check_dt(dt: Any) -> float:
    if isinstance(dt, (bool, np.bool_)) or not isinstance(
        dt, (int, float, np.integer, np.floating)
    ):
        raise TypeError(f"dt must be a number of seconds, got {dt!r} ({type(dt).__name__})")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


#: The IPOPT options of the ACC controllers (tight tolerances, since the input is O(4000 N)).
SOLVER_OPTIONS: dict[str, Any] = {
    "ipopt.tol": 1e-8,
    "ipopt.constr_viol_tol": 1e-9,
    "ipopt.mu_strategy": "adaptive",
    "ipopt.max_iter": 200,
}

#: The controllers of Fig. 8, name -> (kind, parameters); rates and weights are ref. [5]'s.
CONTROLLERS: dict[str, dict[str, Any]] = {
    "cbf": {"kind": "fixed", "gamma": 0.5},
    "odcbf": {"kind": "optimal_decay", "gamma": 0.5, "p_omega": 1e8, "omega0": 1.0},
    "gocbf25": {"kind": "gocbf", "s0": 25.0, "weight": 1e4},
    "gocbf40": {"kind": "gocbf", "s0": 40.0, "weight": 1e4},
}


@dataclass(frozen=True)
class ACCObjective(Objective):
    """Ref. [5]'s QP cost sum_k ((u_k - F_r(v_k)) / m)^2 [(m/s^2)^2]: the squared acceleration.

    The reference (the goal state x_ref, (n_x,)) is accepted for compatibility with the env's
    decoder and ``MPCController`` but not used by this term (the CLF uses v_d = x_ref[1]).

    Args:
        system: the :class:`~ocbf_gym.systems.AdaptiveCruise` model (m and F_r are read off it).
    """

    system: AdaptiveCruise

    def __post_init__(self) -> None:
        _require_acc("ACCObjective's system", self.system)

    def reference_size(self, system: System) -> int:
        return system.n_x

    def expr(self, xs, us, ref):
        total = 0
        for x, u in zip(xs[:-1], us, strict=True):
            a = (u[0] - self.system.rolling_resistance(x[1])) / self.system.m
            total += a**2
        return total


class CLFConstraint(StageTerm):
    """CLF constraint of ref. [5] with slack: phi0 + phi1 u <= delta, cost p delta^2.

    phi0 = -2 (v - v_d) F_r(v) / m + rate (v - v_d)^2 [m^2/s^3], phi1 = 2 (v - v_d) / m,
    evaluated at x_k (continuous-time, as ref. [5] writes it); v_d = ref[1], the desired speed
    [m/s] of the goal state.  One free slack delta per stage.

    Args:
        system: the ACC model (m, F_r).
        rate: the CLF rate c of L_f V + L_g V u + c V <= delta (1 in ref. [5]).
        weight: p of the slack cost p delta^2 (1 in ref. [5]).
    """

    n_var = 1
    var_bounds = (-np.inf, np.inf)
    name = "delta"

    def __init__(self, system: AdaptiveCruise, rate: float = 1.0, weight: float = 1.0) -> None:
        _require_acc("CLFConstraint's system", system)
        for label, val in (("rate", rate), ("weight", weight)):
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"{label} must be finite and >= 0, got {val!r}")
        self.system = system
        self.rate = float(rate)
        self.weight = float(weight)

    def phi(self, x, v_d):
        """(phi0, phi1) at state ``x`` for desired speed ``v_d`` (numpy or CasADi)."""
        e = x[1] - v_d
        m = self.system.m
        phi0 = -2.0 * e * self.system.rolling_resistance(x[1]) / m + self.rate * e**2
        phi1 = 2.0 * e / m
        return phi0, phi1

    def rows(self, k, x, u, x_next, v, ref):
        phi0, phi1 = self.phi(x, ref[1])
        return [(phi0 + phi1 * u[0] - v[0], -np.inf, 0.0)]

    def cost(self, k, v):
        return self.weight * v[0] ** 2

    def __repr__(self) -> str:
        return f"CLFConstraint(rate={self.rate}, weight={self.weight})"


def fixed_rate_form(gamma: float, dt: float) -> forms.DCBF:
    """``DCBF`` equal to L_f h + L_g h u + gamma h >= 0 under forward Euler: DCBF(gamma dt)."""
    return forms.DCBF(gamma=gamma * dt)


def optimal_decay_form(
    gamma: float, p_omega: float, omega0: float, dt: float, sigma: float = 1e-2
) -> forms.ODCBF:
    """``ODCBF`` equal to ref. [5]'s L_f h + L_g h u + omega gamma h >= 0, cost p_omega (w - w0)^2.

    With a = gamma dt and 1 - gamma_d = sigma a: omega_c = 1/a - sigma omega_d, weight
    p_omega sigma^2, preferred omega_d0 = (1/a - omega0) / sigma (see the module docstring;
    sigma only changes the solver's conditioning, not the QP).
    """
    a = gamma * dt
    if not (0.0 < a < 1.0):
        raise ValueError(f"gamma * dt must lie in (0, 1), got gamma={gamma!r}, dt={dt!r}")
    if not (0.0 < sigma * a <= 1.0):
        raise ValueError(f"sigma must lie in (0, 1/(gamma dt)], got {sigma!r}")
    omega_d0 = (1.0 / a - omega0) / sigma
    if omega_d0 < 0:
        raise ValueError(f"omega0={omega0!r} > 1/(gamma dt) maps to a negative discrete omega")
    return forms.ODCBF(gamma=1.0 - sigma * a, weight=p_omega * sigma**2, omega0=omega_d0)


def omega_continuous(omega_d, form: forms.ODCBF, gamma: float, dt: float):
    """Ref. [5]'s omega_c from the ``ODCBF`` variable: (1 - omega_d (1 - gamma_d)) / (gamma dt)."""
    return (1.0 - np.asarray(omega_d, dtype=float) * (1.0 - form.gamma)) / (gamma * dt)


def make_form(name: str, dt: float) -> CBFForm:
    """The CBF form of one of Fig. 8's controllers (a key of :data:`CONTROLLERS`)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown ACC controller {name!r}; expected one of {list(CONTROLLERS)}")
    dt = _check_dt(dt)
    c = CONTROLLERS[name]
    if c["kind"] == "fixed":
        return fixed_rate_form(c["gamma"], dt)
    if c["kind"] == "optimal_decay":
        return optimal_decay_form(c["gamma"], c["p_omega"], c["omega0"], dt)
    return forms.GOCBF(s0=c["s0"], weight=c["weight"])


def filter_form(name: str, system: AdaptiveCruise) -> CBFForm:
    """The form of one of Fig. 8's controllers for a *safety filter* on ``AdaptiveCruise-v0``.

    A safety filter's cost is ||u - u_ref||^2 in N^2, ref. [5]'s is ((u - F_r)/m)^2 in
    (m/s^2)^2; to keep ref. [5]'s balance between the input and the form's own cost, the form's
    weights are multiplied by m^2 (2.72e6): p_omega = 1e8 m^2 and W_S = 1e4 m^2.  (With the
    unscaled weights the filter hardly weighs S or omega against a newton of correction, keeps
    a full-throttle proposal until h_1 >= 0 binds, and then cannot stop in time.)  The fixed
    rate has no weight.  For the optimal decay sigma = 1e-4 keeps the weight moderate.
    """
    c = CONTROLLERS.get(name)
    if c is None:
        raise ValueError(f"unknown ACC controller {name!r}; expected one of {list(CONTROLLERS)}")
    _require_acc("filter_form's system", system)
    m2, dt = system.m**2, system.dt
    if c["kind"] == "fixed":
        return fixed_rate_form(c["gamma"], dt)
    if c["kind"] == "optimal_decay":
        return optimal_decay_form(c["gamma"], c["p_omega"] * m2, c["omega0"], dt, sigma=1e-4)
    return forms.GOCBF(s0=c["s0"], weight=c["weight"] * m2)


def make_controller(
    env: Any,
    name: str,
    *,
    clf_rate: float = 1.0,
    clf_weight: float = 1.0,
    backend: str | None = None,
    settings: MPCSettings | None = None,
) -> MPCController:
    """One of Fig. 8's CLF-CBF-QP controllers for an ``AdaptiveCruise-v0`` env (horizon 1).

    Args:
        env: the env (or a wrapper of it); its ``control_spec()`` is used.
        name: ``"cbf"`` (fixed rate 0.5), ``"odcbf"`` (optimal decay, p_omega = 1e8,
            omega0 = 1), ``"gocbf25"`` / ``"gocbf40"`` (GOCBF, W_S = 1e4, s0 = 25 / 40).
        clf_rate, clf_weight: the CLF's rate c and slack weight p (ref. [5]: 1 and 1).
        backend: MPC backend, shorthand for ``settings.backend`` (None: ``"auto"``, which
            solves these QPs with the generated QP backend; IPOPT with :data:`SOLVER_OPTIONS`
            answers a rejected solve).
        settings: how the QP is solved (:class:`~ocbf_gym.mpc.MPCSettings`); its
            ``solver_options`` are merged over :data:`SOLVER_OPTIONS` (whose ``ipopt.*`` keys
            configure IPOPT, as the backend or as the fallback), and ``cold_retry`` is always
            on.

    Returns:
        An :class:`~ocbf_gym.controllers.MPCController` with ``fallback="backup"`` (full
        braking when a QP is infeasible).
    """
    from ..spec import spec_of

    spec = spec_of(env)
    system = spec.system
    _require_acc("make_controller's env (its control_spec().system)", system)
    settings = MPCSettings.coerce(settings).with_backend(backend)
    if settings.backend is None:  # the QP path; IPOPT (with SOLVER_OPTIONS) is its fallback
        settings = settings.replace(backend="auto")
    options = {**SOLVER_OPTIONS, **settings.solver_options}
    settings = settings.replace(solver_options=options, cold_retry=True)
    return MPCController(
        spec,
        horizon=1,
        form=make_form(name, system.dt),
        settings=settings,
        fallback="backup",
        objective=ACCObjective(system),
        stage_terms=(CLFConstraint(system, rate=clf_rate, weight=clf_weight),),
    )


def qp_feasible(system: AdaptiveCruise, x, form: CBFForm, tol: float = 0.0) -> tuple[bool, float]:
    """Independent feasibility test of the horizon-1 ACC QP at state ``x`` (n_x,).

    The CLF row has a free slack, and every ACC form's CBF row is increasing in h(x_1), which
    is decreasing in u (L_g h < 0); so the QP is feasible iff the CBF row holds at full braking
    u = -c_d m g.  Forms with a variable take its least restrictive value: omega_d = 0 for
    ``ODCBF`` and S = 0 for ``GOCBF`` (both: h(x_1) >= 0 when h(x_0) >= 0).

    Returns:
        (feasible, margin): margin [m] is the CBF row's value at full braking (>= -tol means
        feasible).  It is computed with the model's own step, so it is exact up to rounding
        (a few ulps of the headway).  A solver that accepts rows violated by its constraint
        tolerance (``MPC.check_tol``) may decide a state with |margin| below that tolerance
        either way: such a state is on the feasibility boundary to solver precision.
    """
    _require_acc("qp_feasible's system", system)
    x = np.asarray(x, dtype=float)
    if x.shape != (system.n_x,) or not np.all(np.isfinite(x)):
        raise ValueError(f"x must be {system.n_x} finite numbers [x1, v, z], got {x!r}")
    if isinstance(tol, (bool, np.bool_)) or not isinstance(
        tol, (int, float, np.integer, np.floating)
    ):
        raise TypeError(f"tol must be a number, got {tol!r} ({type(tol).__name__})")
    if not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be finite and >= 0, got {tol!r}")
    h = x[2] - 1.8 * x[1]
    x1 = system.step(x, system.u_lb)
    h1 = x1[2] - 1.8 * x1[1]
    if isinstance(form, forms.DCBF):
        margin = h1 - (1.0 - form.gamma) * h
    elif isinstance(form, forms.ODCBF):
        # h1 >= omega_d (1-a) h, omega_d >= 0: least restrictive is omega_d = 0 when h >= 0;
        # when h < 0 a large omega_d makes the right-hand side arbitrarily negative.
        margin = h1 if h >= 0 else np.inf
    elif isinstance(form, (forms.GOCBF, forms.DC)):
        margin = h1
    else:
        raise TypeError(f"qp_feasible does not know the form {type(form).__name__}")
    margin = float(margin)
    return margin >= -tol, margin
