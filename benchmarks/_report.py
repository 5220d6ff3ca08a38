"""The results file every benchmark writes (not a benchmark itself).

A :class:`Report` collects Markdown (tables, notes) and the benchmark's targets, prints it as it
goes and writes it to ``--out`` (e.g. ``docs/benchmarks/<name>.md``): the command, the machine
(CPU model, cores), the load average and the date once at the top, then the body, then one line
per target, ``target <what>: ratio <r> — met`` or ``— not met``.

Ratios are what the targets are about: every benchmark measures the methods it compares side by
side in one run, interleaved, so that the load of a shared machine hits them alike.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = [
    "Report",
    "add_out_argument",
    "cpu_model",
    "md_table",
    "parallel_capacity",
    "percentile",
    "spin_time",
]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover - not available on this platform
        return "n/a"


def _spin(n: int = 3_000_000) -> None:
    s = 0
    for i in range(n):
        s += i


def spin_time() -> float:
    """Wall time [s] of a bare CPython loop of 3 million ``s += i``: how fast one core of this
    machine runs interpreted code right now (a probe of fixed work, to compare machines and
    runs whose absolute times differ)."""
    t0 = time.perf_counter()
    _spin()
    return time.perf_counter() - t0


def parallel_capacity() -> float:
    """CPU cores this run gets: 2 x (one busy process's time) / (two busy processes' time), on
    a shared machine less than the core count (a batch's threads cannot beat it)."""
    from multiprocessing import Process

    def wall(k: int) -> float:
        procs = [Process(target=_spin) for _ in range(k)]
        t0 = time.perf_counter()
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        return time.perf_counter() - t0

    wall(1)
    return 2 * wall(1) / wall(2)


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile of ``values`` (NaN for none)."""
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else float("nan")


def md_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table."""
    out = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(out)


def add_out_argument(parser: argparse.ArgumentParser, name: str) -> None:
    """``--out PATH`` (default ``docs/benchmarks/<name>.md``; ``-`` prints only)."""
    parser.add_argument(
        "--out",
        default=f"docs/benchmarks/{name}.md",
        help="results file (Markdown); '-' prints only",
    )


class Report:
    """A benchmark's results file.

    Args:
        title: the heading.
        out: the path to write, or ``"-"`` (print only).
        argv: the command line (default ``sys.argv``).
    """

    def __init__(self, title: str, out: str, argv: Sequence[str] | None = None) -> None:
        self.title = title
        self.out = out
        argv = list(sys.argv if argv is None else argv)
        self.command = "python " + " ".join(shlex.quote(a) for a in argv)
        self.started = datetime.datetime.now(datetime.timezone.utc)
        self.load_start = _load()
        self.body: list[str] = []
        self.targets: list[str] = []

    def header(self) -> str:
        lines = [
            f"# {self.title}",
            "",
            f"- command: `{self.command}`",
            f"- machine: {cpu_model()}, {os.cpu_count()} cores; Python {platform.python_version()}",
            f"- load average (1, 5, 15 min): {self.load_start} at the start, {_load()} at the end",
            f"- date: {self.started:%Y-%m-%d %H:%M} UTC",
        ]
        return "\n".join(lines)

    def add(self, text: str) -> None:
        """Append a block of Markdown (printed at once)."""
        self.body.append(text)
        print(text, flush=True)

    def table(self, header: Sequence[str], rows: Sequence[Sequence[object]], note: str = ""):
        """Append a Markdown table (with an optional note under it)."""
        self.add(md_table(header, rows) + (f"\n\n{note}" if note else ""))

    def target(self, what: str, ratio: float, goal: float, *, unit: str = "x", lower=False):
        """Record a target: ``ratio`` against ``goal`` (met when >=, or <= with ``lower``)."""
        met = ratio <= goal if lower else ratio >= goal
        sign = "<=" if lower else ">="
        line = (
            f"target {what} ({sign} {goal:g}{unit}): ratio {ratio:.3g}{unit} — "
            f"{'met' if met else 'not met'}"
        )
        self.targets.append(line)
        print(line, flush=True)
        return met

    def text(self) -> str:
        parts = [self.header(), *self.body]
        if self.targets:
            parts.append("## Targets\n\n" + "\n".join(f"- {t}" for t in self.targets))
        return "\n\n".join(parts) + "\n"

    def write(self) -> Path | None:
        """Write the file (unless ``out`` is ``"-"``); returns its path."""
        if self.out == "-":
            return None
        path = Path(self.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.text())
        print(f"wrote {path}", flush=True)
        return path
