"""The paper's experiments, one module per section, each run by ``ocbf-gym reproduce NAME``.

Every section module exposes ``run(out_dir: Path, *, quick: bool = False, jobs: int | None =
None) -> Path`` which writes its data, figures, a ``summary.md`` and a ``verdicts.json`` under
``out_dir`` and returns the summary's path.  ``quick`` is a small version for smoke tests;
``jobs`` bounds the worker processes (default: every core).  The summary opens with the
verdicts: each claim the paper makes in that section, the rule it is tested by, the paper's
numbers and ours, and whether it holds in this run (:mod:`ocbf_gym.experiments.report`);
``ocbf-gym reproduce`` gathers them into ``index.md``.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from pathlib import Path

__all__ = ["SECTIONS", "available_sections", "get_section"]

#: section name -> (module, what it reproduces)
SECTIONS: dict[str, tuple[str, str]] = {
    "double-integrator": (
        "ocbf_gym.experiments.double_integrator",
        "Sec. 5.1: double integrator, Figs. 1-6",
    ),
    "feasibility": ("ocbf_gym.experiments.feasibility", "Sec. 5.2 (1): triple integrator, Fig. 7"),
    "acc": (
        "ocbf_gym.experiments.adaptive_cruise",
        "Sec. 5.2 (2): adaptive cruise control, Fig. 8",
    ),
    "multi-agent": (
        "ocbf_gym.experiments.multi_agent",
        "Sec. 5.3: unicycle crowd, Tables 1-3, Figs. 9-10",
    ),
}


def available_sections() -> list[str]:
    """Sections whose module exists in this install, in the paper's order."""
    return [name for name, (mod, _) in SECTIONS.items() if importlib.util.find_spec(mod)]


def get_section(name: str) -> Callable[..., Path]:
    """The ``run`` function of a section, or ``ValueError`` listing the valid names."""
    if name not in SECTIONS:
        raise ValueError(f"unknown section {name!r}; valid: {', '.join(available_sections())}")
    module = SECTIONS[name][0]
    if importlib.util.find_spec(module) is None:
        raise ValueError(f"section {name!r} is not implemented yet ({module} is missing)")
    return importlib.import_module(module).run
