"""``"fatrop"``: FATROP, a structure-exploiting interior-point NLP solver (iterations capped)."""

from __future__ import annotations

import casadi as ca

from .base import Backend, OCPStructure, merge_options

__all__ = ["BACKEND"]


def _make(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    opts = {
        "print_time": False,
        "expand": True,
        "structure_detection": "manual",
        **structure.options(),
        "fatrop": {"print_level": 0, "max_iter": 50, "tol": 1e-8},
    }
    return ca.nlpsol("mpc_fatrop", "fatrop", nlp, merge_options(opts, options))


BACKEND = Backend(
    name="fatrop",
    description="FATROP structure-exploiting interior-point NLP solver",
    make=_make,
)
