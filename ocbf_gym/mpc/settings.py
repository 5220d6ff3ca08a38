"""``MPCSettings``: how an MPC is solved (not what it solves), one frozen object for every layer.

The problem (system, barrier, CBF form, horizon, objective) comes from the task and the user's
choice of form; *how* it is solved is this object, handed whole from a policy, a safety filter,
a parallel filter or an evaluation sweep down to :class:`~ocbf_gym.mpc.MPC`::

    from ocbf_gym.mpc import MPCSettings
    settings = MPCSettings(backend="ipopt", solver_options={"ipopt.tol": 1e-10})
    ctrl = MPCController.from_env(env, horizon=8, form="gocbf", settings=settings)
"""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import backends as _backends
from ..backends import sqp_source as _sqp_source
from ..checks import check_int

__all__ = ["MPCSettings"]


def _positive(name: str, value: Any) -> float:
    if (
        isinstance(value, (bool, np.bool_))
        or not isinstance(value, numbers.Real)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class MPCSettings:
    """How an MPC is solved.

    Attributes:
        backend: solver backend, a key of :data:`ocbf_gym.backends.REGISTRY`; None selects
            ``"ipopt"`` when every key of ``solver_options`` is an IPOPT option
            (``"ipopt.*"``) and the default backend (``"auto"``, which names a solver for
            the problem, :mod:`ocbf_gym.backends.auto`) otherwise (see
            :attr:`resolved_backend`).
        solver_options: options of the backend's solver, merged over its defaults
            (``nlpsol`` options; for the SQP backends e.g. ``{"max_iter": 5}`` or
            ``{"qpsol_options": {...}}``).  Keys ``"ipopt.*"`` configure IPOPT, also when it
            is only the fallback of a fast backend.  Iteration caps and tolerances are
            checked here; unknown names are refused when the solver is built.
        check_tol: largest constraint violation a successful solve may have, each bound's
            relative to max(1, |bound|) (IPOPT relaxes bounds by 1e-8 max(1, |bound|): an
            absolute test would reject its converged points on a bound of 4000 N).
        kkt_tol: largest relative first-order optimality error a fast backend's answer may
            have (stationarity of the Lagrangian and complementarity).
        backoff_max: after a fast answer is rejected, the next 1, 2, 4, ... (at most this
            many) solves skip the fast backend and go straight to the rescues and the reference
            backend; 0 turns it off.
        rescue: when the fast backend's answers are rejected, solve with its rescues
            (``Backend.rescue``, ``"sqp-daqp"`` then ``"sqp-proxqp"``: robust where the
            feasible set has almost no interior, :mod:`~ocbf_gym.backends.sqp`) before the
            reference; False: straight to the reference.
        prove_infeasible: where every answer of a solve so far was infeasible, try to prove
            that no point can pass the check (a row over its variables' box,
            :mod:`~ocbf_gym.mpc.vertex_bound`, then an LP over the affine rows,
            :mod:`~ocbf_gym.mpc.infeasibility`) before the rescues and the reference; a
            proved solve fails at once.  False: the rescues and the reference decide.
        cold_retry: when a warm-started solve fails, solve once more from the cold-start
            guess and return the better of the two (the adaptive-cruise QPs use it: a warm
            start from a plan that became infeasible can leave IPOPT in its restoration phase).
        tail_weight: rho of a safety filter's cost ||u_0 - u_ref||^2 + rho sum_k>=1 ||u_k||^2
            (:class:`~ocbf_gym.objectives.FilterObjective`); unused by a tracking MPC.
        viability_margin: of a certified MPC (one with a terminal ingredient that supports
            it, :meth:`~ocbf_gym.certificates.TerminalIngredient.tightened`): the fraction of
            each finitely bounded state's range by which its bounds are tightened at stage N,
            growing linearly from stage 1 (k / N of it at stage k), with the terminal set
            tightened to match.  The growth keeps the shifted plan strictly inside the next
            step's bounds, so the problem after a step that ran along the edge of the viable
            set (braking towards a wall at full deceleration) keeps an interior: without it
            that problem's feasible set is a single braking sequence, whose non-unique
            multipliers stall the interior-point solvers and send the step to the rescues.
            The default 1e-5 tightens the double integrator's 10 m box by 0.1 mm at stage
            N, a hundred times the check's tolerance; 0: the untightened certified problem.
        free_optimum: before any solver, try the problem's free optimum (the minimiser of a
            cost that is a sum of one-variable quadratics over the variable bounds alone,
            e.g. a filter's u_0 = u_ref with the plan coasting): where it satisfies every row
            exactly it is the global minimum, and no solver runs (status ``"Free_Optimum"``,
            backend ``"free-optimum"``, :mod:`~ocbf_gym.mpc.free_optimum`); a cost of another
            form (a tracking MPC's) never has one.  False: every solve runs the solver.
        codegen_changes: changes applied to a generated SQP's source
            (:mod:`ocbf_gym.backends.sqp_source`).
    """

    backend: str | None = None
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    check_tol: float = 1e-6
    kkt_tol: float = 1e-6
    backoff_max: int = 8
    rescue: bool = True
    prove_infeasible: bool = True
    cold_retry: bool = False
    tail_weight: float = 1e-3
    viability_margin: float = 1e-5
    free_optimum: bool = True
    codegen_changes: tuple[str, ...] = _sqp_source.DEFAULT_CHANGES

    def __post_init__(self) -> None:
        if self.backend is not None:
            _backends.get(self.backend)  # ValueError naming the valid ones
        options = _backends.check_options(self.solver_options)
        object.__setattr__(self, "solver_options", copy.deepcopy(options))
        object.__setattr__(self, "check_tol", _positive("check_tol", self.check_tol))
        object.__setattr__(self, "kkt_tol", _positive("kkt_tol", self.kkt_tol))
        object.__setattr__(self, "backoff_max", check_int("backoff_max", self.backoff_max, 0))
        if not isinstance(self.rescue, (bool, np.bool_)):
            raise TypeError(f"rescue must be True or False, got {self.rescue!r}")
        for name in ("rescue", "prove_infeasible", "cold_retry", "free_optimum"):
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                raise TypeError(f"{name} must be True or False, got {value!r}")
            object.__setattr__(self, name, bool(value))
        rho = self.tail_weight
        if (
            isinstance(rho, (bool, np.bool_))
            or not isinstance(rho, numbers.Real)
            or not (math.isfinite(rho) and rho >= 0)
        ):
            raise ValueError(f"tail_weight must be a finite number >= 0, got {rho!r}")
        object.__setattr__(self, "tail_weight", float(rho))
        margin = self.viability_margin
        if (
            isinstance(margin, (bool, np.bool_))
            or not isinstance(margin, numbers.Real)
            or not (math.isfinite(margin) and 0 <= margin < 0.5)
        ):
            raise ValueError(
                f"viability_margin must be a number in [0, 0.5) (a fraction of each state's "
                f"range), got {margin!r}"
            )
        object.__setattr__(self, "viability_margin", float(margin))
        changes = self.codegen_changes
        if isinstance(changes, str) or not all(
            c in _sqp_source.KNOWN_CHANGES for c in tuple(changes)
        ):
            raise ValueError(
                f"codegen_changes must be names from {_sqp_source.KNOWN_CHANGES}, got {changes!r}"
            )
        object.__setattr__(self, "codegen_changes", tuple(dict.fromkeys(changes)))

    __hash__ = None  # type: ignore[assignment]  # solver_options is a dict

    @property
    def resolved_backend(self) -> str:
        """The backend that runs (``backend``, or the rule for None: see the attribute)."""
        if self.backend is not None:
            return self.backend
        keys = [str(k) for k in self.solver_options]
        if keys and all(k.startswith("ipopt.") for k in keys):
            return _backends.REFERENCE_BACKEND
        return _backends.DEFAULT_BACKEND

    def fast_options(self) -> dict[str, Any]:
        """The options of the fast backend's solver (every key but ``"ipopt.*"``)."""
        return {k: v for k, v in self.solver_options.items() if not str(k).startswith("ipopt.")}

    def reference_options(self) -> dict[str, Any]:
        """The options of the reference solver (``"ipopt.*"`` keys)."""
        return {k: v for k, v in self.solver_options.items() if str(k).startswith("ipopt.")}

    def replace(self, **changes: Any) -> MPCSettings:
        """A copy with ``changes`` (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def with_backend(self, backend: str | None) -> MPCSettings:
        """These settings with ``backend`` if it is given (not None).

        The user-facing constructors take ``backend=`` beside ``settings=``; giving both with
        different backends is a contradiction, not an override.

        Raises:
            ValueError: if ``backend`` and ``self.backend`` are both set and differ.
        """
        if backend is None or backend == self.backend:
            return self
        if self.backend is not None:
            raise ValueError(
                f"backend={backend!r} contradicts settings.backend={self.backend!r}; give one"
            )
        return self.replace(backend=backend)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (for results files and sweep configurations)."""
        out = dataclasses.asdict(self)
        out["solver_options"] = copy.deepcopy(dict(self.solver_options))
        out["codegen_changes"] = list(self.codegen_changes)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPCSettings:
        """The inverse of :meth:`to_dict`; unknown keys raise ``TypeError``."""
        data = dict(data)
        if "codegen_changes" in data:
            data["codegen_changes"] = tuple(data["codegen_changes"])
        return cls(**data)

    @classmethod
    def coerce(cls, settings: MPCSettings | Mapping[str, Any] | None) -> MPCSettings:
        """``settings`` as an :class:`MPCSettings` (None gives the defaults, a dict its fields).

        Raises:
            TypeError: for anything else.
        """
        if settings is None:
            return cls()
        if isinstance(settings, cls):
            return settings
        if isinstance(settings, Mapping):
            return cls.from_dict(settings)
        raise TypeError(f"settings must be an MPCSettings (or None), got {settings!r}")
