"""``"ipopt"``: the reference backend, IPOPT through CasADi's ``nlpsol``.

Every fast backend falls back to it when its answer, and its rescues' (if any), are
rejected.  Tolerance 1e-8 (the closed loops of the fast backends must match it to 1e-4), up to
500 iterations, silent.
"""

from __future__ import annotations

from typing import Any

import casadi as ca

from .base import Backend, OCPStructure, merge_options

__all__ = ["BACKEND", "IPOPT_DEFAULTS"]

IPOPT_DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
}


def _make(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    return ca.nlpsol("mpc", "ipopt", nlp, merge_options(IPOPT_DEFAULTS, options))


BACKEND = Backend(
    name="ipopt",
    description="IPOPT interior point (reference; fallback of every fast backend)",
    make=_make,
    reference=True,
)
