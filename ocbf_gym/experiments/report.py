"""What every section's ``summary.md`` shares: its header, Markdown tables and the verdicts.

A :class:`Claim` is one statement of the paper, the paper's numbers for it, ours, and whether it
holds in this run.  Each section computes its claims from its own data (never from constants
read off an earlier run) and writes them twice: as the "Verdicts" table of ``summary.md`` and as
``verdicts.json`` beside it, from which ``ocbf-gym reproduce`` writes the one-paragraph verdict
of the section in ``index.md``.

The header of a summary names the command that produced it and the machine once, so that a
reader can re-run it; it carries no date or load: the numbers depend on the set-up, not on when
they were produced (the solve times excepted, which is why the CPU count is there).
"""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "VERDICTS_FILE",
    "Claim",
    "claims_markdown",
    "command_line",
    "header",
    "machine",
    "md_table",
    "read_verdicts",
    "verdict_paragraph",
    "write_verdicts",
]

#: The file beside each ``summary.md`` holding the section's claims.
VERDICTS_FILE = "verdicts.json"

HOLDS, FAILS, UNTESTED = "holds", "does not hold", "not tested"


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and its verdict in this run.

    Attributes:
        source: where the paper makes it (``"Fig. 1a"``, ``"Table 2"``).
        statement: the claim, close to the paper's words.
        rule: how this run tests it (what is computed, what would make it fail).
        paper: the paper's numbers for it (``"-"`` where it gives none).
        ours: this run's numbers for it.
        holds: True / False, or None when this run cannot test it (``ours`` says why, e.g. a
            ``--quick`` run shorter than the claim needs).
    """

    source: str
    statement: str
    rule: str
    paper: str
    ours: str
    holds: bool | None

    def __post_init__(self) -> None:  # numpy's bool_ -> bool, so that the claim is JSON
        if self.holds is not None:
            object.__setattr__(self, "holds", bool(self.holds))

    @property
    def verdict(self) -> str:
        """``"holds"``, ``"does not hold"`` or ``"not tested"``."""
        return UNTESTED if self.holds is None else HOLDS if self.holds else FAILS


def machine() -> str:
    """The machine in one phrase: CPU count, architecture, Python."""
    return f"{os.cpu_count()} CPUs ({platform.machine()}), Python {platform.python_version()}"


def command_line(
    section: str,
    module: str,
    *,
    quick: bool,
    jobs: int | None,
    flags: Mapping[str, Any] | None = None,
    library: Mapping[str, Any] | None = None,
) -> str:
    """The command that reproduces a run of ``section``.

    Args:
        section: the name ``ocbf-gym reproduce`` knows it by.
        module: the section's module (for the Python call).
        quick, jobs: the common options.
        flags: further options that ``ocbf-gym reproduce`` has a flag for (``--episodes``);
            None values are left out.
        library: options only the Python function takes (crowd sizes, durations ...); None
            values are left out.  With any of them the Python call is returned instead, with
            ``out_dir`` standing for the output directory.
    """
    flags = {k: v for k, v in (flags or {}).items() if v is not None}
    library = {k: v for k, v in (library or {}).items() if v is not None}
    if library:
        kw = {"quick": quick, "jobs": jobs, **flags, **library}
        args = ", ".join(f"{k}={v!r}" for k, v in kw.items() if v not in (None, False))
        return f"{module}.run(out_dir{', ' if args else ''}{args})"
    parts = ["ocbf-gym reproduce", section]
    if quick:
        parts.append("--quick")
    if jobs is not None:
        parts.append(f"--jobs {jobs}")
    parts += [f"--{k.replace('_', '-')} {v}" for k, v in flags.items()]
    return " ".join(parts)


def header(title: str, command: str, *, jobs: int | None, wall: float) -> list[str]:
    """The first lines of a ``summary.md``: title, command, machine, workers, wall time."""
    workers = f"{os.cpu_count()} worker processes (every core)" if jobs is None else (
        f"{jobs} worker process(es)")  # fmt: skip
    return [
        f"# {title}",
        "",
        f"Command: `{command}`.  Machine: {machine()}; {workers}; wall time {wall:.0f} s.",
        "",
    ]


def _cell(value: Any) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


def md_table(head: Sequence[Any], rows: Iterable[Sequence[Any]]) -> str:
    """A Markdown table (cells converted with ``str``, ``|`` escaped)."""
    out = ["| " + " | ".join(map(_cell, head)) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(map(_cell, r)) + " |" for r in rows]
    return "\n".join(out)


def claims_markdown(claims: Sequence[Claim]) -> str:
    """The "Verdicts" section of a summary: a count, then one row per claim."""
    n_hold = sum(c.holds is True for c in claims)
    n_test = sum(c.holds is not None for c in claims)
    rows = [[c.source, c.statement, c.rule, c.paper, c.ours, f"**{c.verdict}**"] for c in claims]
    return "\n".join(
        [
            "## Verdicts",
            "",
            f"{n_hold} of the {n_test} claims tested by this run hold"
            + (f" ({len(claims) - n_test} not tested)." if n_test < len(claims) else "."),
            "",
            md_table(["source", "paper's claim", "test", "paper", "ours", "verdict"], rows),
            "",
        ]
    )


def write_verdicts(out_dir: Path, claims: Sequence[Claim]) -> Path:
    """Write ``verdicts.json`` under ``out_dir``; returns its path."""
    path = Path(out_dir) / VERDICTS_FILE
    path.write_text(json.dumps([asdict(c) for c in claims], indent=1) + "\n")
    return path


def read_verdicts(path: Path) -> list[Claim]:
    """The claims of a ``verdicts.json``."""
    return [Claim(**c) for c in json.loads(Path(path).read_text())]


def verdict_paragraph(claims: Sequence[Claim]) -> str:
    """One paragraph: how many claims hold, which reproduce, which do not (with numbers)."""
    hold = [c for c in claims if c.holds is True]
    fail = [c for c in claims if c.holds is False]
    untested = [c for c in claims if c.holds is None]
    parts = [f"**{len(hold)} of {len(hold) + len(fail)} tested claims hold.**"]
    if hold:
        parts.append(
            "**Reproduces:** " + "; ".join(f"{c.statement} ({c.source})" for c in hold) + "."
        )
    if fail:
        parts.append("**Does not reproduce:** " + "; ".join(map(_failure, fail)) + ".")
    if untested:
        parts.append(
            "**Not tested by this run:** "
            + "; ".join(f"{c.statement} ({c.source}: {c.ours})" for c in untested)
            + "."
        )
    return " ".join(parts)


def _failure(c: Claim) -> str:
    """A claim that does not hold, with our numbers and the paper's where it gives some."""
    paper = "" if c.paper in ("-", "qualitative") else f"; paper: {c.paper}"
    return f"{c.statement} ({c.source}; ours: {c.ours}{paper})"
