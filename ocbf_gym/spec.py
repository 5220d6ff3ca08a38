"""``ControlSpec``: everything a controller or a safety filter needs to know about a task.

An environment's ``control_spec()`` returns one.  It holds the very objects the environment
simulates with (system, barrier), the nominal cost, how to read the controller's inputs off an
observation, and a backup action for when a solve fails.  Controllers and filters are built from
it, never from constants copied out of an environment.
"""

from __future__ import annotations

import dataclasses
import functools
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from .barriers import Barrier
from .checks import check_int
from .systems import System

__all__ = [
    "BackupPolicy",
    "Brake",
    "ControlSpec",
    "MPCInputs",
    "ObservationDecoder",
    "QuadraticCost",
    "SliceDecoder",
    "check_same_task",
    "spec_of",
    "spec_signature",
]


@dataclass(frozen=True)
class QuadraticCost:
    """Tracking cost of Eq. (23), with the goal x_ref in place of the origin.

    sum_{k=0}^{N-1} (x_k - x_ref)' Q (x_k - x_ref) + u_k' R u_k  +  (x_N - x_ref)' P (x_N - x_ref)

    Args:
        Q: (n_x, n_x) stage state weight.
        R: (n_u, n_u) input weight.
        P: (n_x, n_x) terminal weight.
    """

    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray

    def __post_init__(self) -> None:
        for name in ("Q", "R", "P"):
            mat = np.atleast_2d(np.asarray(getattr(self, name), dtype=float))
            if mat.shape[0] != mat.shape[1] or not np.all(np.isfinite(mat)):
                raise ValueError(f"{name} must be a finite square matrix, got shape {mat.shape}")
            if not np.allclose(mat, mat.T):
                raise ValueError(f"{name} must be symmetric")
            if np.linalg.eigvalsh(mat).min() < -1e-12:
                raise ValueError(f"{name} must be positive semi-definite")
            object.__setattr__(self, name, mat)
        if self.Q.shape != self.P.shape:
            raise ValueError(f"Q {self.Q.shape} and P {self.P.shape} must have the same shape")


@dataclass(frozen=True)
class MPCInputs:
    """Numeric inputs of one MPC solve, read off an observation.

    Attributes:
        x0: measured state, (n_x,).
        x_ref: goal state of the tracking cost, (n_x,).
        barrier_params: (n_barriers, N+1, n_params): the barrier parameters at every step of
            the horizon (a static obstacle repeats; a moving one is its prediction).
    """

    x0: np.ndarray
    x_ref: np.ndarray
    barrier_params: np.ndarray


class ObservationDecoder(ABC):
    """Reads the MPC's inputs off an environment observation."""

    @abstractmethod
    def decode(self, obs: np.ndarray, horizon: int) -> MPCInputs:
        """``obs`` (obs_dim,) -> :class:`MPCInputs` for a horizon of N = ``horizon``."""


@dataclass(frozen=True)
class SliceDecoder(ObservationDecoder):
    """Decoder for observations laid out as [state, reference, barrier params (flattened)].

    Static barrier parameters are repeated over the horizon.

    Args:
        n_x: state size; the state is ``obs[:n_x]``.
        reference_indices: which state entries the reference block sets, in order; the
            others are 0 in x_ref (e.g. (0, 1) for a position goal with zero velocity).
        n_barriers, n_params: size of the barrier block that follows.
    """

    n_x: int
    reference_indices: tuple[int, ...]
    n_barriers: int
    n_params: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_x", check_int("n_x", self.n_x, 1))
        object.__setattr__(self, "n_barriers", check_int("n_barriers", self.n_barriers, 0))
        object.__setattr__(self, "n_params", check_int("n_params", self.n_params, 0))
        try:
            idx = tuple(check_int("reference index", i, 0) for i in self.reference_indices)
        except (TypeError, ValueError):
            idx = None
        if idx is None or any(i >= self.n_x for i in idx) or len(set(idx)) != len(idx):
            raise ValueError(
                f"reference_indices must be distinct state indices in [0, {self.n_x}), got "
                f"{self.reference_indices!r}"
            )
        object.__setattr__(self, "reference_indices", idx)

    @functools.cached_property
    def _ref_index(self) -> np.ndarray:
        return np.asarray(self.reference_indices, dtype=np.intp)

    @property
    def size(self) -> int:
        """The observation's length: state, reference entries, barrier parameters."""
        return self.n_x + len(self.reference_indices) + self.n_barriers * self.n_params

    def decode(self, obs: np.ndarray, horizon: int) -> MPCInputs:
        obs = np.asarray(obs, dtype=float).ravel()
        n_ref = len(self.reference_indices)
        if obs.shape != (self.size,):
            raise ValueError(f"observation of shape {obs.shape}, expected ({self.size},)")
        x0 = obs[: self.n_x].copy()
        x_ref = np.zeros(self.n_x)
        x_ref[self._ref_index] = obs[self.n_x : self.n_x + n_ref]
        params = obs[self.n_x + n_ref :].reshape(self.n_barriers, 1, self.n_params)
        return MPCInputs(x0, x_ref, np.repeat(params, horizon + 1, axis=1))


class BackupPolicy(ABC):
    """Action applied when the MPC has no safe plan (see ``MPCController``'s ``fallback``)."""

    @abstractmethod
    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Backup input for state ``x`` (n_x,), within the input bounds."""


@dataclass(frozen=True)
class Brake(BackupPolicy):
    """Decelerate as hard as the bounds allow: u = clip(-v / dt) on the velocity entries.

    Args:
        system: the system (its dt and input bounds are used).
        velocity_indices: state entry of the velocity each input drives, one per input.
    """

    system: System
    velocity_indices: Sequence[int] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        idx = tuple(self.velocity_indices)
        n_u, n_x = self.system.n_u, self.system.n_x
        if len(idx) != n_u or any(
            isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n_x
            for i in idx
        ):
            raise ValueError(
                f"velocity_indices must give one state index in [0, {n_x}) per input "
                f"({n_u} inputs), got {self.velocity_indices!r}"
            )
        if len(set(idx)) != len(idx):
            raise ValueError(f"velocity_indices must be distinct, got {self.velocity_indices!r}")
        object.__setattr__(self, "velocity_indices", tuple(int(i) for i in idx))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        v = np.asarray(x, dtype=float)[list(self.velocity_indices)]
        return self.system.clip_input(-v / self.system.dt)


@dataclass(frozen=True)
class ControlSpec:
    """What a controller needs: model, barriers, nominal cost, observation layout, backup.

    Attributes:
        system: dynamics and bounds (the environment simulates with the same object).
        barrier: the barrier function h(x; p) of one instance.
        n_barriers: number of instances (obstacles); the MPC is compiled for this many.
        cost: nominal tracking cost (Eq. 23).
        decoder: reads :class:`MPCInputs` off an observation.
        backup: backup action for failed solves, or None.
        name: label of the task.
        certificate: the terminal ingredient that makes a safety filter recursively feasible
            on this task (:mod:`ocbf_gym.certificates`), a tuple of them (the modes of a set
            that is a union), or None (the filter then cannot be certified).
        shield: an evasive look-ahead check for a task that cannot be certified
            (:class:`~ocbf_gym.controllers.shield.PredictiveShield`, obstacles whose motion
            the decoder predicts), or None.
    """

    system: System
    barrier: Barrier
    n_barriers: int
    cost: QuadraticCost
    decoder: ObservationDecoder
    backup: BackupPolicy | None = None
    name: str = ""
    certificate: Any = None
    shield: Any = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_barriers", check_int("n_barriers", self.n_barriers, 0))
        for name, kind in (("system", System), ("barrier", Barrier), ("cost", QuadraticCost)):
            if not isinstance(getattr(self, name), kind):
                raise TypeError(
                    f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}"
                )
        if not callable(getattr(self.decoder, "decode", None)):
            raise TypeError(
                "decoder must have a decode(obs, horizon) method (e.g. a SliceDecoder), got "
                f"{type(self.decoder).__name__}"
            )
        if self.backup is not None and not callable(self.backup):
            raise TypeError(f"backup must be callable or None, got {type(self.backup).__name__}")
        from .certificates import TerminalIngredient

        if self.shield is not None:
            from .controllers.shield import PredictiveShield

            if not isinstance(self.shield, PredictiveShield):
                raise TypeError(
                    f"shield must be a PredictiveShield or None, got {type(self.shield).__name__}"
                )
            self.shield.check_spec(self)
        cert = self.certificate
        if isinstance(cert, list):
            cert = tuple(cert)
            object.__setattr__(self, "certificate", cert)
        modes = cert if isinstance(cert, tuple) else (cert,)
        if cert is not None and (
            not modes or not all(isinstance(m, TerminalIngredient) for m in modes)
        ):
            raise TypeError(
                "certificate must be a TerminalIngredient (ocbf_gym.certificates), a non-empty "
                f"tuple of them (the modes of a union), or None, got {cert!r}"
            )
        self._check_barrier()
        if isinstance(self.decoder, SliceDecoder):
            self._check_slice_decoder(self.decoder)
        if self.cost.Q.shape != (self.system.n_x, self.system.n_x):
            raise ValueError(
                f"cost.Q has shape {self.cost.Q.shape}, expected "
                f"({self.system.n_x}, {self.system.n_x})"
            )
        if self.cost.R.shape != (self.system.n_u, self.system.n_u):
            raise ValueError(
                f"cost.R has shape {self.cost.R.shape}, expected "
                f"({self.system.n_u}, {self.system.n_u})"
            )

    def _check_barrier(self) -> None:
        """The barrier must be a scalar expression of (x, p) of this system's sizes."""
        n_x, n_p = self.system.n_x, self.barrier.n_params
        try:
            h = self.barrier.expr(ca.SX.sym("x", n_x), ca.SX.sym("p", n_p))
        except Exception as exc:  # e.g. a state index beyond n_x
            raise ValueError(
                f"barrier {type(self.barrier).__name__} cannot be evaluated on the system's "
                f"{n_x} states and its {n_p} parameters: {exc}"
            ) from exc
        if not hasattr(h, "shape") or tuple(h.shape) not in ((1, 1), (1,), ()):
            name = type(self.barrier).__name__
            raise ValueError(f"barrier {name} must give a scalar h, got {h!r}")

    def _check_slice_decoder(self, d: SliceDecoder) -> None:
        want = (self.system.n_x, self.n_barriers, self.barrier.n_params)
        got = (d.n_x, d.n_barriers, d.n_params)
        if got != want:
            raise ValueError(
                f"decoder (n_x, n_barriers, n_params) = {got} does not match the spec's {want}"
            )


# ---------------------------------------------------------------------- looking specs up
def spec_of(env: Any) -> ControlSpec:
    """The ``ControlSpec`` of an environment (looked up through wrappers).

    Raises:
        TypeError: if the environment does not provide ``control_spec()``.
    """
    base = getattr(env, "unwrapped", env)
    fn = getattr(base, "control_spec", None)
    if not callable(fn):
        raise TypeError(
            f"{type(base).__name__} has no control_spec() method; an MPC controller or "
            "safety filter needs one (see ocbf_gym.spec.ControlSpec and the docs page "
            "'Your own environment')"
        )
    spec = fn()
    if not isinstance(spec, ControlSpec):
        raise TypeError(f"control_spec() returned {type(spec).__name__}, expected ControlSpec")
    return spec


def _plain_fields(obj: Any) -> tuple:
    """(name, value) of an object's plain numeric/string attributes (arrays as tuples)."""
    out = []
    for k, v in sorted(vars(obj).items()):
        if isinstance(v, (bool, int, float, str, np.integer, np.floating)):
            out.append((k, v if isinstance(v, str) else float(v)))
        elif isinstance(v, (tuple, list, np.ndarray)):
            try:
                arr = np.asarray(v)
            except ValueError:  # ragged nesting: not a plain numeric parameter
                continue
            if arr.dtype.kind in "biuf":
                out.append((k, tuple(arr.ravel().tolist())))
    return tuple(out)


def spec_signature(spec: ControlSpec) -> tuple:
    """What a controller's spec and an env's must share for the controller to be valid there:
    the system (type and plain parameters: dt, bounds, ...), the barrier (type and plain
    parameters), the number of barriers and the decoder (type and, for a dataclass decoder,
    its fields, e.g. the crowd's d_safe).  The cost is left out (a controller may track with
    its own)."""
    dec = spec.decoder
    dec_fields = dataclasses.astuple(dec) if dataclasses.is_dataclass(dec) else ()
    return (
        (type(spec.system).__name__, _plain_fields(spec.system)),
        (type(spec.barrier).__name__, _plain_fields(spec.barrier)),
        spec.n_barriers,
        (type(dec).__name__, repr(dec_fields)),
    )


def check_same_task(policy: Any, env: Any) -> None:
    """``ValueError`` if ``policy`` (anything with a ``spec``) was built for another task than
    ``env``'s ``control_spec()``: its model, barrier or observation layout would not be the
    env's, and nothing else would notice (two crowds of different agent radii share the
    observation size)."""
    spec = getattr(policy, "spec", None)
    if not isinstance(spec, ControlSpec):
        return
    try:
        env_spec = spec_of(env)
    except TypeError:
        return  # an env without control_spec(): nothing to compare
    mine, theirs = spec_signature(spec), spec_signature(env_spec)
    if mine != theirs:
        parts = ("system", "barrier", "number of barriers", "decoder")
        diff = [n for n, a, b in zip(parts, mine, theirs, strict=True) if a != b]
        raise ValueError(
            f"the policy's control spec does not match the env's ({', '.join(diff)} differ): "
            "build the controller from this env (MPCController.from_env(env, ...))"
        )
