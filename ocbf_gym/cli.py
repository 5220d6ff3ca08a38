"""The ``ocbf-gym`` command line.

ocbf-gym reproduce [SECTION ...] [--out DIR] [--quick] [--jobs N]
ocbf-gym list
ocbf-gym cache [--clear]
ocbf-gym train ENV --algo ppo --filter gocbf --steps N     (needs the ``rl`` extra)
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import logging
import sys
import time
from pathlib import Path

from .experiments import SECTIONS, available_sections, get_section
from .experiments.report import VERDICTS_FILE, read_verdicts, verdict_paragraph

__all__ = ["UsageError", "build_parser", "main", "nonnegative_int", "positive_int"]

# Extra sub-commands living in their own modules: name -> module with ``add_arguments(parser)``
# and ``run_cli(args) -> int``.  A module that is absent in this install is not offered.
_EXTRA_COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("ocbf_gym.train_command", "train an SB3 agent with or without a safety filter"),
}


class UsageError(SystemExit):
    """A bad command line: exit code 2 (argparse's), ``str`` the one-line message that went to
    stderr, so that a caller of :func:`main` in-process can read it too."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose errors (usage on stderr, then one line) raise UsageError."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        line = f"{self.prog}: error: {message}"
        print(line, file=sys.stderr)
        raise UsageError(line)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0)


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        value = low - 1
    if value < low or str(value) != text.strip().lstrip("+"):
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
    return value


def choice(kind: str, valid: list[str] | tuple[str, ...]):
    """argparse type: one of ``valid``; the error names them all (argparse's ``choices`` does
    the same, but a type also works with ``nargs="*"`` and an empty default)."""

    def check(text: str) -> str:
        if text not in valid:
            raise argparse.ArgumentTypeError(f"unknown {kind} {text!r}; valid: {', '.join(valid)}")
        return text

    check.__name__ = kind  # argparse names the type in some messages
    return check


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record (a redirected or
    captured stderr included), as the logging module's own last-resort handler does."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


@contextlib.contextmanager
def stderr_logging():
    """While a command runs, the ``"ocbf_gym"`` logger's INFO messages (a one-time solver
    compile, a section's progress) go to stderr as plain lines, so that a user sees why the
    first run pauses.  Undone afterwards (``main`` may be called in-process); worker processes
    forked meanwhile inherit it."""
    log = logging.getLogger("ocbf_gym")
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    level = log.level
    log.addHandler(handler)
    if level == logging.NOTSET or level > logging.INFO:
        log.setLevel(logging.INFO)
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(level)


#: ``index.json``: section -> its entry in ``index.md`` (kept across runs into the same folder).
INDEX_DATA = "index.json"


def _index_entry(out: Path, summary: Path | None, wall: float, error: str | None) -> dict:
    entry = {"wall": round(wall, 1), "error": error}
    if summary is not None:
        entry["summary"] = Path(summary).relative_to(out).as_posix()
        verdicts = Path(summary).parent / VERDICTS_FILE
        entry["verdict"] = verdict_paragraph(read_verdicts(verdicts)) if verdicts.exists() else None
    return entry


def _write_index(out: Path, entries: dict[str, dict]) -> Path:
    """``index.md`` (and ``index.json``) with this run's sections and those run into the same
    folder before (a re-run of one section must not drop the others), in SECTIONS order."""
    data_path = out / INDEX_DATA
    kept: dict[str, dict] = {}
    if data_path.exists():
        try:
            kept = json.loads(data_path.read_text())
        except json.JSONDecodeError:  # a broken file is replaced, not a reason to fail
            kept = {}
    kept = {k: v for k, v in kept.items() if k in SECTIONS} | entries
    data_path.write_text(json.dumps(kept, indent=1) + "\n")
    lines = [
        "# ocbf-gym reproduce: the paper's claims, section by section",
        "",
        "Each section's `summary.md` sets our numbers beside the paper's and states which of "
        "its claims hold in that run, with the rule each claim was tested by.",
        "",
    ]
    for name in SECTIONS:
        if name not in kept:
            continue
        e, title = kept[name], SECTIONS[name][1]
        if e.get("error"):
            lines += [f"## {name} ({title})", "", f"**failed** after {e['wall']} s: {e['error']}"]
        else:
            lines += [
                f"## [{name}]({e['summary']}) ({title})",
                "",
                e.get("verdict") or "(no verdicts written)",
                "",
                f"Wall time {e['wall']} s.",
            ]
        lines.append("")
    path = out / "index.md"
    path.write_text("\n".join(lines))
    return path


def _cmd_reproduce(args: argparse.Namespace) -> int:
    names = args.sections or available_sections()
    if args.episodes is not None and "multi-agent" not in names:
        print("warning: --episodes applies to the multi-agent section only", file=sys.stderr)
    for name in names:
        get_section(name)  # a section that is not installed fails before any long run
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    entries, failed = {}, []
    for name in names:
        t0 = time.perf_counter()
        print(f"== {name}: {SECTIONS[name][1]}", flush=True)
        extra = (
            {"episodes": args.episodes}
            if args.episodes is not None and name == "multi-agent"
            else {}
        )
        try:
            summary = get_section(name)(out / name, quick=args.quick, jobs=args.jobs, **extra)
        except Exception as exc:  # report, go on with the other sections, exit non-zero
            dt = time.perf_counter() - t0
            print(f"   FAILED after {dt:.1f} s: {type(exc).__name__}: {exc}", flush=True)
            failed.append(name)
            entries[name] = _index_entry(out, None, dt, " ".join(str(exc).split()))
            continue
        dt = time.perf_counter() - t0
        print(f"   done in {dt:.1f} s -> {summary}", flush=True)
        entries[name] = _index_entry(out, summary, dt, None)
    print(f"index: {_write_index(out, entries)}")
    if failed:
        print(f"failed sections: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    import gymnasium as gym

    from . import envs, forms
    from .mpc import BACKENDS, DEFAULT_BACKEND

    print("environments (gym.make):")
    for env_id in envs.ENV_IDS:
        print(f"  {env_id}" + ("" if env_id in gym.registry else "  (not registered)"))
    print("PettingZoo: ocbf_gym.envs.unicycle_swarm_v0.parallel_env()")
    print("forms: " + ", ".join(forms.available()))
    print("MPC backends: " + ", ".join(BACKENDS) + f" (default {DEFAULT_BACKEND})")
    print("sections: " + ", ".join(available_sections()))
    return 0


def _cmd_cache(args: argparse.Namespace) -> int:
    from . import backends

    if args.clear:
        removed = backends.clear_cache()
        print(f"removed {removed} compiled solver(s)")
    folder, n, size = backends.cache_info()
    limit = backends.cache_limit_bytes() / 1e6
    print(f"{folder}: {n} compiled solver(s), {size / 1e6:.1f} MB (limit {limit:g} MB)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ocbf-gym",
        description="Optimizable CBF environments and MPC: reproduce the paper's experiments, "
        "list what is installed, train agents with a safety filter.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="reproduce the paper's figures and tables")
    rep.add_argument(
        "sections",
        nargs="*",
        type=choice("section", list(SECTIONS)),
        help=f"sections to run (default: all available): {', '.join(SECTIONS)}",
    )
    rep.add_argument("--out", default="results", help="output directory (default: results)")
    rep.add_argument("--quick", action="store_true", help="a small, fast version of each run")
    rep.add_argument(
        "--jobs", type=positive_int, default=None, help="worker processes (default: cores)"
    )
    rep.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        help="episodes per method and crowd size (multi-agent; default 100, 5 with --quick)",
    )
    rep.set_defaults(func=_cmd_reproduce)
    lst = sub.add_parser("list", help="list environments, forms and sections")
    lst.set_defaults(func=_cmd_list)
    cache = sub.add_parser(
        "cache", help="show (or --clear) the cache of compiled solvers (sqp-qrqp-c)"
    )
    cache.add_argument("--clear", action="store_true", help="delete the compiled solvers")
    cache.set_defaults(func=_cmd_cache)
    for name, (module, helptext) in _EXTRA_COMMANDS.items():
        if importlib.util.find_spec(module) is None:
            continue
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=helptext)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run_cli, check=getattr(mod, "check_args", None), parser=p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``ocbf-gym``; a bad argument is a one-line argparse error (exit code 2) before
    anything is written."""
    args = build_parser().parse_args(argv)
    check = getattr(args, "check", None)
    if check is not None:
        try:
            check(args)  # what one argument's type cannot see: JSON, a form's parameters
        except ValueError as exc:
            args.parser.error(str(exc))
    with stderr_logging():
        return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
