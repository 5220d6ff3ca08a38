"""The SQP backends: CasADi's ``sqpmethod`` (exact Hessian, l1-merit line search) around a QP
solver.

=================  ===========================================================================
backend            QP solver
=================  ===========================================================================
``"sqp-qrqp-c"``   qrqp (active set), the SQP as generated C code with the changes of
                   :mod:`ocbf_gym.backends.sqp_source`, compiled once per machine (the
                   default ``"auto"``'s choice for linear dynamics)
``"sqp-qrqp"``     qrqp, interpreted
``"sqp-hpipm"``    HPIPM (structure-exploiting interior point)
``"sqp-qpoases"``  qpOASES (dense active set)
=================  ===========================================================================

Defaults: residual tolerances 1e-8 (IPOPT's ``tol``; the closed loops must match IPOPT's to
1e-4) and caps on the SQP (10) and qrqp (25) iterations, so that a solve that is going to fail
fails fast and falls back.  All handle nonlinear dynamics (the SQP linearises them at every
iteration).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca

from . import sqp_source
from .base import Backend, OCPStructure, merge_options

__all__ = ["QRQP", "QRQP_C", "SQP_DEFAULTS", "TOL_DU_FLOOR"]

_QUIET_SQP: dict[str, Any] = {
    "print_time": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": False,
}

#: Defaults of every SQP backend.
SQP_DEFAULTS: dict[str, Any] = {
    "hessian_approximation": "exact",
    "tol_pr": 1e-8,
    "tol_du": 1e-8,
    "max_iter": 10,
    "min_step_size": 1e-12,
}

#: Smallest dual tolerance the scaled SQP is asked for (in the scaled objective's units).
TOL_DU_FLOOR = 1e-12


def _sqp(qpsol: str, qp_options: dict, options: dict, name: str = "mpc_sqp") -> dict:
    base = {**_QUIET_SQP, **SQP_DEFAULTS, "qpsol": qpsol, "qpsol_options": qp_options}
    return merge_options(base, options)


def _make_qrqp(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    qp = {"print_iter": False, "print_header": False, "error_on_fail": False, "max_iter": 25}
    return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _sqp("qrqp", qp, options))


def _make_hpipm(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    # "balance" with 30 iterations and 1e-9 residuals: the middle of HPIPM's modes ("speed"
    # stops short of the 1e-8 the MPC checks, "robust" spends iterations it does not need)
    hp = {"mode": "balance", "iter_max": 30}
    hp.update({k: 1e-9 for k in ("res_g_max", "res_b_max", "res_d_max", "res_m_max")})
    qp = {**structure.options(), "hpipm": hp, "error_on_fail": False}
    return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _sqp("hpipm", qp, options))


def _make_qpoases(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    qp = {"printLevel": "none", "sparse": False, "error_on_fail": False}
    return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _sqp("qpoases", qp, options))


def scale_tolerances(options: dict, scale: float) -> dict:
    """The options of an SQP minimising ``scale * J``: the dual tolerance scales with J, so the
    answer is as accurate in J's units as unscaled, down to :data:`TOL_DU_FLOOR` in scaled
    units (double precision cannot reach 1e-18 on a huge cost)."""
    out = dict(options)
    tol_du = out.get("tol_du", SQP_DEFAULTS["tol_du"])
    if isinstance(tol_du, (int, float)) and not isinstance(tol_du, bool):
        out["tol_du"] = max(tol_du * scale, min(tol_du, TOL_DU_FLOOR))
    return out


def _patch(text: str, n_w: int, n_g: int, options: Mapping[str, Any], changes) -> str:
    wanted = tuple(changes)
    if options.get("hessian_approximation", "exact") != "exact":
        wanted = tuple(c for c in wanted if c != "first_hessian")  # no exact Hessian to change
    return sqp_source.patch_sqp_source(text, n_w, n_g, wanted)


# qrqp decides with absolute thresholds, so these two minimise the objective scaled to unit
# curvature; with qpOASES the scaled SQP took other local minima, HPIPM does not need it.
QRQP_C = Backend(
    name="sqp-qrqp-c",
    description="sqpmethod + qrqp, generated C code with the changes of sqp_source, cc -O2",
    make=_make_qrqp,
    sqp=True,
    objective_scaling=True,
    scale_options=scale_tolerances,
    generated=True,
    source_transform=_patch,
)
QRQP = Backend(
    name="sqp-qrqp",
    description="sqpmethod + qrqp active-set QP, interpreted",
    make=_make_qrqp,
    sqp=True,
    objective_scaling=True,
    scale_options=scale_tolerances,
)
HPIPM = Backend(
    name="sqp-hpipm",
    description="sqpmethod + HPIPM structure-exploiting interior-point QP",
    make=_make_hpipm,
    sqp=True,
)
QPOASES = Backend(
    name="sqp-qpoases",
    description="sqpmethod + qpOASES active-set QP",
    make=_make_qpoases,
    sqp=True,
    quiet_build=True,
)
