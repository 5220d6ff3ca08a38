"""The ``ocbf-gym`` command line.

ocbf-gym reproduce [SECTION ...] [--out DIR] [--quick] [--jobs N]
ocbf-gym list
ocbf-gym cache [--clear]
ocbf-gym train ENV --algo ppo --filter gocbf --steps N     (needs the ``rl`` extra)
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import sys
import time
from pathlib import Path

from .experiments import SECTIONS, available_sections, get_section

__all__ = ["main"]

# Extra sub-commands living in their own modules: name -> module with ``add_arguments(parser)``
# and ``run_cli(args) -> int``.  A module that is absent in this install is not offered.
_EXTRA_COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("ocbf_gym.training", "train an SB3 agent with or without a safety filter"),
}


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1 or str(value) != text.strip().lstrip("+"):
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _write_index(path: Path, names: list[str], entries: list[str]) -> None:
    """``index.md`` with this run's entries, keeping those of sections run into the same folder
    before (a re-run of one section must not drop the others' links); SECTIONS order."""
    kept: dict[str, str] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            m = re.match(r"- \[?([\w-]+)\]?", line)
            if m and m.group(1) in SECTIONS and m.group(1) not in names:
                kept[m.group(1)] = line
    kept.update(zip(names, entries, strict=True))
    lines = [kept[n] for n in SECTIONS if n in kept]
    path.write_text("# ocbf-gym reproduce\n\n" + "\n".join(lines) + "\n")


def _cmd_reproduce(args: argparse.Namespace) -> int:
    names = args.sections or available_sections()
    if args.episodes is not None and "multi-agent" not in names:
        print("warning: --episodes applies to the multi-agent section only", file=sys.stderr)
    for name in names:
        get_section(name)  # fail fast on a bad name, before any long run
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    index, failed = [], []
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
            one_line = " ".join(str(exc).split())
            index.append(f"- {name} ({SECTIONS[name][1]}): **failed**: {one_line}")
            continue
        dt = time.perf_counter() - t0
        print(f"   done in {dt:.1f} s -> {summary}", flush=True)
        index.append(
            f"- [{name}]({Path(summary).relative_to(out)}) ({SECTIONS[name][1]}), {dt:.1f} s"
        )
    _write_index(out / "index.md", names, index)
    print(f"index: {out / 'index.md'}")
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
    parser = argparse.ArgumentParser(
        prog="ocbf-gym",
        description="Optimizable CBF environments and MPC: reproduce the paper's experiments, "
        "list what is installed, train agents with a safety filter.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="reproduce the paper's figures and tables")
    rep.add_argument(
        "sections",
        nargs="*",
        help=f"sections to run (default: all available): {', '.join(SECTIONS)}",
    )
    rep.add_argument("--out", default="results", help="output directory (default: results)")
    rep.add_argument("--quick", action="store_true", help="a small, fast version of each run")
    rep.add_argument(
        "--jobs", type=_positive_int, default=None, help="worker processes (default: cores)"
    )
    rep.add_argument(
        "--episodes",
        type=_positive_int,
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
        p.set_defaults(func=mod.run_cli)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
