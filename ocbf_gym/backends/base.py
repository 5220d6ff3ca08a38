"""What a solver backend is: a :class:`Backend` description, the NLP's stage structure, checks.

A backend turns the MPC's NLP (CasADi SX expressions ``{"x", "p", "f", "g"}``) into a CasADi
solver ``Function`` with the inputs and outputs of ``nlpsol``.  It declares what it is through
its capabilities, so that the MPC never tests backend names:

=====================  ======================================================================
capability             what the MPC does with it
=====================  ======================================================================
``reference``          the backend every fast one falls back to (IPOPT)
``sqp``                an SQP with an exact Hessian: a concave cost term is convexified
                       (``convexify_strategy="eigen-clip"``)
``objective_scaling``  the backend minimises s J instead of J (see
                       :meth:`ocbf_gym.mpc.transcription.Transcription.objective_scale`);
                       ``scale_options`` adapts its tolerances to s
``generated``          the solver runs as generated C code, compiled once per machine and
                       cached (:mod:`ocbf_gym.backends.codegen`); ``source_transform``
                       rewrites the source before it is compiled, ``compile_flags`` are the
                       headers and libraries it needs
``quiet_build``        building the solver prints a banner, which is kept off stdout
``stats``              the solver keeps ``nlpsol`` statistics (status, iterations); without
                       them its return code decides success
``dual_warm_start``    the solver starts from the given multipliers: a rejected warm-started
                       answer is retried from zero multipliers (pointless for a solver that
                       ignores them, e.g. an interior-point method)
``free_start``         with linear dynamics, the solve starts from the problem's free optimum
                       where that point is not the answer (:mod:`~ocbf_gym.mpc.free_optimum`:
                       the proposal applied, the plan coasting), not from the shifted plan:
                       an interior point, which ignores multipliers, pays for a start on the
                       last answer's active bounds with iterations (with nonlinear dynamics,
                       the unicycle swarm's, it left more steps to IPOPT)
``crossover``          the fast backend that continues from this one's rejected answer (its
                       point and the multipliers of its active bounds) before the reference
                       answers: an active-set SQP finishes what an interior point left a
                       little short of the MPC's KKT test; ``crossover_options`` are its
                       options there, ``crossover_kkt`` how close to a KKT point (feasible,
                       relative KKT error) the answer must be for it to start;
                       ``crossover_linear`` the one on problems with linear dynamics
``second``             a second fast backend, solved from the guess where this one's answer
                       is rejected, in place of the retry from zero multipliers (the
                       crossover then starts from its answer)
``rescue``             the backends that solve the problem from the guess, in turn, when the
                       fast chain's answers are rejected, before the reference: robust where
                       the interior-point methods stall (:mod:`~ocbf_gym.backends.sqp`)
``feasible_only``      a rescue run only on a problem known to be feasible (one of the
                       rejected answers was)
``converged``          the solver statuses whose point goes to the MPC's check
``dispatch``           not a solver but a rule: names the backend for a given problem
                       (:mod:`ocbf_gym.backends.auto`); the MPC builds that one instead
=====================  ======================================================================
"""

from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca

__all__ = [
    "IPOPT_OK",
    "Backend",
    "OCPStructure",
    "check_options",
    "merge_options",
]

#: IPOPT return statuses that count as converged.
IPOPT_OK = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})


@dataclass(frozen=True)
class OCPStructure:
    """Stage structure of the NLP, in the convention of CasADi's HPIPM/FATROP interfaces.

    Attributes:
        N: number of stages.
        nx: states per stage, length N+1 (0 at stage 0: x_0 is a parameter).
        nu: "controls" (u_k, v_k, e_k) per stage, length N+1 (0 at stage N).
        ng: non-gap constraint rows per stage, length N+1.
    """

    N: int
    nx: tuple[int, ...]
    nu: tuple[int, ...]
    ng: tuple[int, ...]

    def options(self) -> dict[str, Any]:
        return {"N": self.N, "nx": list(self.nx), "nu": list(self.nu), "ng": list(self.ng)}


#: Signature of a backend's solver factory: (nlp, structure, options) -> nlpsol-like Function.
SolverFactory = Callable[[dict, OCPStructure, dict], ca.Function]


@dataclass(frozen=True)
class Backend:
    """A solver backend: its name, what it is, and how to build its solver.

    Attributes:
        name: the registry name (``MPCSettings(backend=...)``).
        description: one line for ``ocbf-gym list`` and the docs.
        make: builds the (interpreted) solver from the NLP, its structure and the user's
            options (merged over the backend's defaults by ``make`` itself).
        reference: the reference backend (IPOPT), the fallback of the fast ones.
        sqp: an SQP with an exact Hessian (see the module docstring).
        objective_scaling: minimises s J instead of J.
        scale_options: ``(options, s) -> options`` adapting tolerances to the scaled
            objective (used with ``objective_scaling``).
        generated: runs as compiled generated C code.
        source_transform: ``(text, n_w, n_g, options, changes) -> text``, a rewrite of the
            generated source (``generated`` only; ``changes`` from
            :attr:`ocbf_gym.mpc.MPCSettings.codegen_changes`).
        quiet_build: building the solver prints to stdout; the build is silenced.
        compile_flags: extra compiler and linker flags of the generated code (``generated``
            only), e.g. the include and library paths of a solver shipped with CasADi.
        stats: the interpreted solver keeps ``nlpsol`` statistics (a QP wrapped as an
            ``nlpsol``-shaped function does not; its return code then decides success).
        dual_warm_start: the solver uses the initial multipliers it is given.
        free_start: with linear dynamics, the solve starts from the free optimum where that
            is not the answer (see the module docstring).
        crossover: name of the fast backend to continue from a rejected answer (None: none).
        crossover_options: that backend's options as a crossover (over its defaults), as
            (name, value) pairs.
        crossover_kkt: the crossover starts only from a rejected answer that is feasible
            with a relative KKT error at most this (the point close to a KKT point that its
            few Newton steps need; ``inf``: from any rejected answer).
        crossover_linear: the crossover on a problem with linear dynamics
            (:func:`~ocbf_gym.backends.auto.linear_dynamics`; None: ``crossover`` there too).
        second: name of a fast backend solved from the guess where this one's answer is
            rejected, in place of the retry from zero multipliers (None: the retry); the
            crossover then starts from the second's answer.
        rescue: names of the backends that solve the problem from the guess, in turn, after
            the fast chain's answers were rejected, before the reference (empty: none).
        feasible_only: as a rescue, run only when a rejected answer was feasible (a solver
            that is slow to give up on an infeasible problem).
        converged: the statuses (with ``stats``) that count as the solver's success; the MPC's
            check then decides.
        dispatch: ``(nlp, structure) -> name`` of the backend that solves this problem; a
            backend with ``dispatch`` only names others (``make`` is never called).
    """

    name: str
    description: str
    make: SolverFactory
    reference: bool = False
    sqp: bool = False
    objective_scaling: bool = False
    scale_options: Callable[[dict, float], dict] | None = None
    generated: bool = False
    source_transform: Callable[..., str] | None = None
    quiet_build: bool = False
    compile_flags: tuple[str, ...] = ()
    stats: bool = True
    dual_warm_start: bool = True
    free_start: bool = False
    crossover: str | None = None
    crossover_options: tuple[tuple[str, Any], ...] = ()
    crossover_kkt: float = math.inf
    crossover_linear: str | None = None
    second: str | None = None
    rescue: tuple[str, ...] = ()
    converged: frozenset[str] = IPOPT_OK
    feasible_only: bool = False
    dispatch: Callable[[dict, OCPStructure], str] | None = None

    def build(self, nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
        """The interpreted solver ``Function`` (its banner, if any, kept off stdout).

        Raises:
            RuntimeError: when CasADi cannot build it (an unknown option, a structure that
                does not fit).
        """
        with self.quiet():
            return self.make(nlp, structure, options)

    def quiet(self) -> contextlib.AbstractContextManager:
        """The context to build or instantiate this backend's solvers in (stdout silenced for
        a backend that prints a banner, e.g. when its first memory block is allocated)."""
        if not self.quiet_build:
            return contextlib.nullcontext()
        from .quiet import quiet_stdout

        return quiet_stdout()


def merge_options(base: Mapping[str, Any], extra: Mapping[str, Any] | None) -> dict[str, Any]:
    """``base`` updated by ``extra``, merging nested dicts one level deep."""
    out = dict(base)
    for key, val in (extra or {}).items():
        if isinstance(val, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = {**out[key], **val}
        else:
            out[key] = val
    return out


#: Solver options whose value must be an integer >= 1 (an iteration cap of 0 or below is
#: accepted by CasADi and makes every solve fail, silently falling back).
_INTEGER_OPTIONS = ("max_iter", "ipopt.max_iter", "max_iter_ls", "iter_max")
#: Solver options whose value must be a finite number > 0 (tolerances, step sizes).
_POSITIVE_OPTIONS = (
    "tol_pr",
    "tol_du",
    "min_step_size",
    "ipopt.tol",
    "ipopt.constr_viol_tol",
    "ipopt.dual_inf_tol",
    "ipopt.compl_inf_tol",
    "ipopt.acceptable_tol",
    "constr_viol_tol",
    "tol",
)


def check_options(options: Any, where: str = "solver_options") -> dict[str, Any]:
    """``options`` as a dict of solver options, with the iteration caps and tolerances checked.

    Nested dicts (``qpsol_options``, ``fatrop``, ``hpipm``) are checked too.  Unknown option
    names are left to CasADi, which refuses them when the solver is built.

    Raises:
        TypeError: if ``options`` (or a nested value that must be) is not a mapping with
            string keys.
        ValueError: for an iteration cap that is not an integer >= 1 or a tolerance that is
            not a finite number > 0, naming the option and the value.
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise TypeError(f"{where} must be a dict of solver options, got {options!r}")
    out: dict[str, Any] = {}
    for key, val in options.items():
        if not isinstance(key, str):
            raise TypeError(f"{where} keys must be option names (str), got {key!r}")
        name = f"{where}[{key!r}]"
        short = key.rsplit(".", 1)[-1] if key.startswith("ipopt.") else key
        if key in _INTEGER_OPTIONS or short in _INTEGER_OPTIONS:
            ok = isinstance(val, numbers.Integral) and not isinstance(val, bool) and int(val) >= 1
            if not ok:
                raise ValueError(f"{name} must be an integer >= 1, got {val!r}")
        elif key in _POSITIVE_OPTIONS:
            ok = (
                isinstance(val, numbers.Real)
                and not isinstance(val, bool)
                and math.isfinite(val)
                and val > 0
            )
            if not ok:
                raise ValueError(f"{name} must be a finite number > 0, got {val!r}")
        if isinstance(val, Mapping):
            val = check_options(val, name)
        out[key] = val
    return out
