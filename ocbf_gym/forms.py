"""CBF *forms*: how the barrier values along the MPC horizon become constraints and costs.

A form sees, for each barrier instance and each stage k = 0..N-1, the values h_0 = h(x_0),
h_k = h(x_k) and h_{k+1} = h(x_{k+1}) (CasADi expressions, or plain numbers when a test checks
a solution), and optionally one decision variable v_k of its own (gamma_k, omega_k or S_k).  It
returns a constraint row that must be >= 0 and a cost term.  The MPC builder knows nothing about
any particular form, and a form knows nothing about any particular system.

=================  =================  ======================================  ===================
form               variable v_k       constraint (>= 0), k = 0..N-1           cost per stage
=================  =================  ======================================  ===================
``DC``             --                 h_{k+1}                                 --
``DCBF(g)``        --                 h_{k+1} - (1-g) h_k          Eq. (11)   --
``GCBF(g, m)``     --                 h_m - (1-g)^m h_0 (k=m-1)    Eq. (17)   --
``ODCBF(g,W,w0)``  omega_k >= 0       h_{k+1} - omega_k (1-g) h_k  Eq. (13)   W (omega_k - w0)^2
``OCBF(pref,W)``   0 <= gamma_k <= 1  h_{k+1} - (1-gamma_k) h_k    Eq. (14e)  (15a)/(15b)/(15c)
``GOCBF(s0, W)``   S_k >= 0           h_{k+1} - S_k                Eq. (19e)  W (S_k - s0)^2
=================  =================  ======================================  ===================

The paper writes 0 < gamma <= 1; here gamma (fixed or optimised) lies in the closed interval
[0, 1], which a solver needs (an open bound is not a constraint it can enforce) and which only
adds the limiting case gamma = 0 (h non-decreasing along the horizon).

Forms are built directly (``OCBF("conservative", weight=1e3)``) or by name with
:func:`make` (``make("ocbf-conservative", weight=1e3)``) for configuration files and the CLI.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from .checks import as_real, check_int

__all__ = [
    "DC",
    "DCBF",
    "GCBF",
    "GOCBF",
    "OCBF",
    "ODCBF",
    "CBFForm",
    "available",
    "make",
    "resolve",
]


def _check_unit(name: str, value: float) -> float:
    value = as_real(name, value)
    if not (0.0 <= value <= 1.0):
        raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
    return value


def _check_nonneg(name: str, value: float) -> float:
    value = as_real(name, value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class CBFForm(ABC):
    """Base class of every form.

    Class attributes a subclass sets:
        key: registry name.
        variable: name of the per-stage decision variable ("gamma", "omega", "S") or None.
        variable_bounds: (lower, upper) bound of that variable.
        keeps_sign: whether the row keeps the sign of h (see below).

    ``keeps_sign`` is False where the row's decay factor is unbounded, as ODCBF's omega_k: a
    solution with h(x_k) a solver tolerance below 0 may then have h(x_{k+1}) far below 0; a
    certified filter adds h(x_{k+1}) >= 0 rows to such a form.
    """

    key: ClassVar[str] = ""
    variable: ClassVar[str | None] = None
    variable_bounds: ClassVar[tuple[float, float]] = (0.0, math.inf)
    keeps_sign: ClassVar[bool] = True

    def variable_guess(self) -> float:
        """Initial guess of the per-stage variable for a cold start."""
        return 0.0

    def check_horizon(self, horizon: int) -> None:  # noqa: B027 - optional hook
        """Raise ``ValueError`` if the form cannot be used with this horizon N."""

    @abstractmethod
    def constraint(self, k: int, h0, hk, hk1, v):
        """Constraint row of stage k (must be >= 0), or None if the form has none at stage k.

        Args:
            k: stage index, 0..N-1.
            h0: h(x_0), the barrier at the measured state.
            hk: h(x_k).
            hk1: h(x_{k+1}).
            v: the form's variable at stage k (None for forms without one).
        """

    def cost(self, v):
        """Cost term of stage k's variable ``v`` (0 for forms without a variable)."""
        return 0.0

    def decay_coefficient(self, v) -> float | None:
        """The actual decay coefficient of stage k, where the form has one (Fig. 5b)."""
        return None


@dataclass(frozen=True)
class DC(CBFForm):
    """MPC-DC (Sec. 3.2): the distance constraint h(x_{k+1}) >= 0 at every stage."""

    key: ClassVar[str] = "dc"

    def constraint(self, k, h0, hk, hk1, v):
        return hk1


@dataclass(frozen=True)
class DCBF(CBFForm):
    """MPC-CBF, discrete-time CBF of Eq. (11): h(x_{k+1}) >= (1 - gamma) h(x_k).

    Args:
        gamma: decay rate in [0, 1]; larger is less restrictive.
    """

    gamma: float = 0.1
    key: ClassVar[str] = "dcbf"

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma", _check_unit("gamma", self.gamma))

    def constraint(self, k, h0, hk, hk1, v):
        return hk1 - (1.0 - self.gamma) * hk

    def decay_coefficient(self, v) -> float:
        return 1.0 - self.gamma


@dataclass(frozen=True)
class GCBF(CBFForm):
    """MPC-GCBF of ref. [31], Eq. (17): the one constraint h(x_m) >= (1 - gamma)^m h(x_0).

    Args:
        gamma: decay rate in [0, 1].
        m: the step the constraint is placed on, 1 <= m <= N.
    """

    gamma: float = 0.1
    m: int = 1
    key: ClassVar[str] = "gcbf"

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma", _check_unit("gamma", self.gamma))
        object.__setattr__(self, "m", check_int("m", self.m, 1))

    def check_horizon(self, horizon: int) -> None:
        if self.m > horizon:
            raise ValueError(f"GCBF m={self.m} needs a horizon >= m, got horizon={horizon}")

    def constraint(self, k, h0, hk, hk1, v):
        if k != self.m - 1:
            return None
        return hk1 - (1.0 - self.gamma) ** self.m * h0


@dataclass(frozen=True)
class ODCBF(CBFForm):
    """Optimal-decay CBF of refs. [4]/[5], Eq. (13): h(x_{k+1}) >= omega_k (1 - gamma) h(x_k).

    Args:
        gamma: fixed decay rate in [0, 1].
        weight: p_omega >= 0 of the cost p_omega (omega_k - omega0)^2.
        omega0: preferred omega >= 0 (1 in refs. [4]/[5] and the paper's Fig. 5).
    """

    gamma: float = 0.1
    weight: float = 1e2
    omega0: float = 1.0
    key: ClassVar[str] = "odcbf"
    variable: ClassVar[str | None] = "omega"
    variable_bounds: ClassVar[tuple[float, float]] = (0.0, math.inf)
    keeps_sign: ClassVar[bool] = False  # omega_k is unbounded

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma", _check_unit("gamma", self.gamma))
        object.__setattr__(self, "weight", _check_nonneg("weight", self.weight))
        object.__setattr__(self, "omega0", _check_nonneg("omega0", self.omega0))

    def variable_guess(self) -> float:
        return self.omega0

    def constraint(self, k, h0, hk, hk1, v):
        return hk1 - v * (1.0 - self.gamma) * hk

    def cost(self, v):
        return self.weight * (v - self.omega0) ** 2

    def decay_coefficient(self, v) -> float:
        return float(v) * (1.0 - self.gamma)


_PREFERENCES = ("conservative", "aggressive", "target")


@dataclass(frozen=True)
class OCBF(CBFForm):
    """The paper's optimizable CBF of Eq. (14e): h(x_{k+1}) >= (1 - gamma_k) h(x_k).

    Args:
        preference: the decay-rate cost Phi(gamma_k) of Eq. (14a):
            ``"conservative"``, Eq. (15a): + W gamma_k^2 (gamma pushed down, safety first);
            ``"aggressive"``, Eq. (15b): - W gamma_k^2 (gamma pushed up);
            ``"target"`` (user-defined), Eq. (15c): W (gamma_k - gamma0)^2.
        weight: W >= 0 (the paper's W_gamma = W I_N).
        gamma0: preferred decay rate in [0, 1], used by ``"target"`` only.
    """

    preference: str = "conservative"
    weight: float = 1e3
    gamma0: float = 0.5
    key: ClassVar[str] = "ocbf"
    variable: ClassVar[str | None] = "gamma"
    variable_bounds: ClassVar[tuple[float, float]] = (0.0, 1.0)

    def __post_init__(self) -> None:
        if self.preference not in _PREFERENCES:
            raise ValueError(
                f"unknown OCBF preference {self.preference!r}; expected one of {_PREFERENCES}"
            )
        object.__setattr__(self, "weight", _check_nonneg("weight", self.weight))
        object.__setattr__(self, "gamma0", _check_unit("gamma0", self.gamma0))

    def variable_guess(self) -> float:
        return {"conservative": 0.0, "aggressive": 1.0, "target": self.gamma0}[self.preference]

    def constraint(self, k, h0, hk, hk1, v):
        return hk1 - (1.0 - v) * hk

    def cost(self, v):
        if self.preference == "conservative":
            return self.weight * v**2
        if self.preference == "aggressive":
            return -self.weight * v**2
        return self.weight * (v - self.gamma0) ** 2

    def decay_coefficient(self, v) -> float:
        return 1.0 - float(v)


@dataclass(frozen=True)
class GOCBF(CBFForm):
    """The paper's general optimizable CBF, Eqs. (18)-(19e): h(x_{k+1}) >= S_k, S_k >= 0.

    Args:
        s0: target safety margin S_0 >= 0 in the units of h (m^2 for Eq. 22); s0 = 0 is MPC-DC.
        weight: W_S >= 0 of the cost W_S (S_k - s0)^2.
    """

    s0: float = 1.0
    weight: float = 1e2
    key: ClassVar[str] = "gocbf"
    variable: ClassVar[str | None] = "S"
    variable_bounds: ClassVar[tuple[float, float]] = (0.0, math.inf)

    def __post_init__(self) -> None:
        object.__setattr__(self, "s0", _check_nonneg("s0", self.s0))
        object.__setattr__(self, "weight", _check_nonneg("weight", self.weight))

    def variable_guess(self) -> float:
        return self.s0

    def constraint(self, k, h0, hk, hk1, v):
        return hk1 - v

    def cost(self, v):
        return self.weight * (v - self.s0) ** 2


@dataclass(frozen=True)
class _Entry:
    factory: Callable[..., CBFForm]
    fixed: dict[str, Any] = field(default_factory=dict)


_REGISTRY: dict[str, _Entry] = {
    "dc": _Entry(DC),
    "dcbf": _Entry(DCBF),
    "cbf": _Entry(DCBF),
    "gcbf": _Entry(GCBF),
    "odcbf": _Entry(ODCBF),
    "ocbf-conservative": _Entry(OCBF, {"preference": "conservative"}),
    "ocbf-aggressive": _Entry(OCBF, {"preference": "aggressive"}),
    "ocbf-target": _Entry(OCBF, {"preference": "target"}),
    "ocbf-user": _Entry(OCBF, {"preference": "target"}),
    "gocbf": _Entry(GOCBF),
}


def available() -> tuple[str, ...]:
    """The names :func:`make` accepts."""
    return tuple(_REGISTRY)


def make(name: str, **kwargs: Any) -> CBFForm:
    """Build a form by name, e.g. ``make("ocbf-conservative", weight=1e3)``.

    Raises:
        ValueError: for an unknown name (the message lists the valid ones) or a bad parameter.
    """
    key = str(name).strip().lower().replace("_", "-")
    if key not in _REGISTRY:
        raise ValueError(f"unknown CBF form {name!r}; valid names: {', '.join(available())}")
    entry = _REGISTRY[key]
    clash = set(entry.fixed) & set(kwargs)
    if clash:
        raise ValueError(f"form {name!r} fixes {sorted(clash)}; do not pass them")
    try:
        return entry.factory(**entry.fixed, **kwargs)
    except TypeError as exc:  # unknown keyword
        raise ValueError(f"bad parameters for form {name!r}: {exc}") from exc


def resolve(form: CBFForm | str, **kwargs: Any) -> CBFForm:
    """A form instance as is, or :func:`make` of a name."""
    if isinstance(form, CBFForm):
        if kwargs:
            raise ValueError("keyword parameters are only accepted with a form name")
        return form
    if isinstance(form, str):
        return make(form, **kwargs)
    raise TypeError(f"form must be a CBFForm or a name, got {type(form).__name__}")
