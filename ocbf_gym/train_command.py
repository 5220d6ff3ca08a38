"""``ocbf-gym train``: its arguments, the checks no single argument can make, and the run.

Every bad argument is found before anything runs or is written, and ``ocbf-gym`` reports it as
a one-line argparse error naming what is valid (exit code 2): an unknown environment, form,
algorithm or backend through the arguments' types, bad JSON or form parameters through
:func:`check_args`.  Training itself is :func:`ocbf_gym.training.train`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from . import forms
from .training import ALGOS

__all__ = ["add_arguments", "check_args", "run_cli"]

_NO_FILTER = ("none", "off")


def _filter_type(text: str) -> str | None:
    """argparse type of ``--filter``: a form name (normalized as :func:`forms.make` does) or
    ``none``/``off`` (None)."""
    key = text.strip().lower().replace("_", "-")
    if key in _NO_FILTER:
        return None
    if key not in forms.available():
        raise argparse.ArgumentTypeError(
            f"unknown CBF form {text!r}; valid: {', '.join(forms.available())}, none"
        )
    return key


def _env_type(text: str) -> str:
    """argparse type of ``ENV``: a registered Gymnasium id."""
    import gymnasium as gym

    from .envs import ENV_IDS

    if text not in gym.registry:
        raise argparse.ArgumentTypeError(
            f"unknown environment {text!r}; valid: {', '.join(ENV_IDS)} "
            "(or any other id registered with gymnasium)"
        )
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``ocbf-gym train``."""
    from .cli import nonnegative_int, positive_int
    from .mpc import BACKENDS

    parser.add_argument(
        "env", type=_env_type, help="Gymnasium id, e.g. ocbf_gym/DoubleIntegrator-v0"
    )
    parser.add_argument("--algo", default="ppo", choices=ALGOS)
    parser.add_argument(
        "--filter",
        default="gocbf",
        type=_filter_type,
        help=f"CBF form of the safety filter ({', '.join(forms.available())}), or 'none' "
        "(default gocbf)",
    )
    parser.add_argument(
        "--form-kwargs",
        default="{}",
        help='filter form parameters as JSON, e.g. \'{"s0": 0.05, "weight": 1e4}\' for gocbf',
    )
    parser.add_argument(
        "--horizon", type=positive_int, default=8, help="filter horizon N (default 8)"
    )
    parser.add_argument(
        "--backend",
        default=None,
        choices=list(BACKENDS),
        help="filter MPC backend (default: MPC's)",
    )
    parser.add_argument("--steps", type=positive_int, default=20_000, help="training steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=positive_int, default=1)
    parser.add_argument("--subproc", action="store_true", help="use SubprocVecEnv")
    parser.add_argument(
        "--env-kwargs",
        default="{}",
        help="gym.make keyword arguments as JSON, e.g. '{\"start_noise\": 0.5}'",
    )
    parser.add_argument("--eval-episodes", type=nonnegative_int, default=20)
    parser.add_argument("--out", default=None, help="directory for result.json and the model")
    parser.add_argument("--tensorboard", default=None, help="TensorBoard log directory")


def _json_arg(option: str, value: str | dict) -> dict[str, Any]:
    """The JSON object given to ``option``; ``ValueError`` naming it."""
    if isinstance(value, dict):  # already parsed by check_args
        return value
    try:
        out = json.loads(value)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{option} is not valid JSON ({exc}): {value!r}") from exc
    if not isinstance(out, dict):
        raise ValueError(f"{option} must be a JSON object, got {value!r}")
    return out


def check_args(args: argparse.Namespace) -> None:
    """What no single argument's type can check, before anything runs or is written: the JSON
    options, and the form's parameters against the form.  Parses the JSON in place.

    Raises:
        ValueError: naming the option and what is expected (``ocbf-gym`` turns it into an
            argparse error).
    """
    args.form_kwargs = _json_arg("--form-kwargs", args.form_kwargs)
    args.env_kwargs = _json_arg("--env-kwargs", args.env_kwargs)
    if args.filter is None:
        given = [
            o for o, v in (("--form-kwargs", args.form_kwargs), ("--backend", args.backend)) if v
        ]
        if given:
            raise ValueError(f"{' and '.join(given)} given with --filter none")
        return
    try:
        forms.make(args.filter, **args.form_kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--form-kwargs: {exc}") from exc


def run_cli(args: argparse.Namespace) -> int:
    """Run ``ocbf-gym train``; prints a summary, writes ``result.json`` under ``--out``."""
    import ocbf_gym  # noqa: F401  (registers the environments)

    from .training import train

    check_args(args)  # before anything is written
    form = args.filter
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    print(
        f"training {args.algo} on {args.env} for {args.steps} steps, filter: "
        f"{form or 'none'}" + (f" (N = {args.horizon})" if form else ""),
        flush=True,
    )
    res = train(
        args.env,
        algo=args.algo,
        form=form,
        horizon=args.horizon,
        backend=args.backend,
        form_kwargs=args.form_kwargs,
        steps=args.steps,
        seed=args.seed,
        n_envs=args.n_envs,
        vec_env="subproc" if args.subproc else "dummy",
        env_kwargs=args.env_kwargs,
        eval_episodes=args.eval_episodes,
        tensorboard_log=args.tensorboard,
        save_path=out / "model.zip" if out else None,
    )
    for key, value in res.summary().items():
        print(f"  {key}: {value}")
    if out is not None:
        (out / "result.json").write_text(res.to_json())
        print(f"wrote {out / 'result.json'}")
    return 0
