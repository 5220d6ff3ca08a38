"""The ``ocbf-gym`` command line: list, reproduce (a real quick section), the index of verdicts,
failure reporting, argument errors and the progress lines on stderr."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ocbf_gym import cli, experiments
from ocbf_gym.experiments.report import Claim, write_verdicts

WORKTREE = Path(__file__).resolve().parents[1]


def test_list_names_envs_forms_and_sections(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    assert "ocbf_gym/DoubleIntegrator-v0" in out and "gocbf" in out and "multi-agent" in out


def _usage_error(argv, capsys) -> str:
    """The one error line of an argparse usage error of ``argv`` (exit code 2)."""
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("usage: ocbf-gym") and "Traceback" not in "".join(err)
    return err[-1]


def test_reproduce_rejects_an_unknown_section_before_running(tmp_path, capsys):
    out = tmp_path / "out"
    line = _usage_error(["reproduce", "double-integrator", "bogus", "--out", str(out)], capsys)
    assert "unknown section 'bogus'; valid: " + ", ".join(experiments.SECTIONS) in line
    assert not out.exists()  # nothing ran, nothing written


@pytest.mark.parametrize(
    "args, expected",
    [
        (["nope"], "unknown environment 'nope'; valid: ocbf_gym/DoubleIntegrator-v0"),
        (["ocbf_gym/DoubleIntegrator-v0", "--filter", "bogus"], "unknown CBF form 'bogus'; valid:"),
        (["ocbf_gym/DoubleIntegrator-v0", "--algo", "dqn"], "invalid choice: 'dqn' (choose from"),
        (["ocbf_gym/DoubleIntegrator-v0", "--backend", "x"], "invalid choice: 'x' (choose from"),
        (["ocbf_gym/DoubleIntegrator-v0", "--horizon", "0"], "expected an integer >= 1"),
        (["ocbf_gym/DoubleIntegrator-v0", "--form-kwargs", "{x"], "--form-kwargs is not valid"),
        (["ocbf_gym/DoubleIntegrator-v0", "--form-kwargs", '{"bogus": 1}'], "bad parameters"),
        (["ocbf_gym/DoubleIntegrator-v0", "--filter", "none", "--backend", "ipopt"],
         "--backend given with --filter none"),
    ],
)  # fmt: skip
def test_train_argument_errors_name_the_valid_choices_and_write_nothing(
    tmp_path, capsys, args, expected
):
    out = tmp_path / "run"
    line = _usage_error(["train", *args, "--out", str(out)], capsys)
    assert line.startswith("ocbf-gym train: error: ") and expected in line
    if "--filter" in args and "bogus" in args:
        from ocbf_gym import forms

        assert ", ".join(forms.available()) in line
    assert not out.exists()


def test_a_usage_error_in_a_fresh_process_is_one_line_and_exit_code_2(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(WORKTREE)}
    argv = ["reproduce", "nonsense", "--out", str(tmp_path / "o")]
    proc = subprocess.run(
        [sys.executable, "-m", "ocbf_gym.cli", *argv],
        capture_output=True, text=True, env=env, cwd=tmp_path, check=False,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert "unknown section 'nonsense'; valid: double-integrator" in lines[-1]
    assert "Traceback" not in proc.stderr and not (tmp_path / "o").exists()


def test_the_package_logger_reaches_stderr_as_plain_lines(tmp_path, monkeypatch, capsys):
    """The one-time solver compile is logged at INFO on "ocbf_gym"; the CLI shows it while a
    command runs, and leaves the logger as it found it."""

    def fake(out_dir, **kwargs):
        logging.getLogger("ocbf_gym.backends").info("compiling %s (once per machine)", "mpc_x")
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.md").write_text("x")
        return out_dir / "summary.md"

    monkeypatch.setattr(cli, "get_section", lambda name: fake)
    level = logging.getLogger("ocbf_gym").level
    assert cli.main(["reproduce", "acc", "--out", str(tmp_path)]) == 0
    assert "compiling mpc_x (once per machine)\n" in capsys.readouterr().err.splitlines(True)
    logging.getLogger("ocbf_gym").info("after")
    assert capsys.readouterr().err == ""
    assert logging.getLogger("ocbf_gym").level == level


def test_reproduce_quick_section_writes_summary_and_index(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    assert cli.main(["reproduce", "double-integrator", "--quick", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "double-integrator" / "summary.md").exists()
    index = (tmp_path / "index.md").read_text()
    assert "## [double-integrator](double-integrator/summary.md)" in index
    assert "tested claims hold.**" in index  # the section's verdict paragraph
    summary = (tmp_path / "double-integrator" / "summary.md").read_text()
    assert "Command: `ocbf-gym reproduce double-integrator --quick`" in summary
    assert "## Verdicts" in summary
    assert "done in" in capsys.readouterr().out


def test_the_index_gathers_each_sections_verdicts(tmp_path, monkeypatch):
    def fake(out_dir, **kwargs):
        out_dir.mkdir(parents=True, exist_ok=True)
        write_verdicts(
            out_dir,
            [
                Claim("Fig. 1", "A grows", "A increasing", "grows", "1 < 2", True),
                Claim("Fig. 2", "B fails", "B > 0 somewhere", "fails", "B = 0", False),
                Claim("Fig. 3", "C at the end", "C at 30 s", "-", "needs 30 s", None),
            ],
        )
        (out_dir / "summary.md").write_text("x")
        return out_dir / "summary.md"

    monkeypatch.setattr(cli, "get_section", lambda name: fake)
    assert cli.main(["reproduce", "acc", "--out", str(tmp_path)]) == 0
    index = (tmp_path / "index.md").read_text()
    assert "**1 of 2 tested claims hold.**" in index
    assert "**Reproduces:** A grows (Fig. 1)." in index
    assert "**Does not reproduce:** B fails (Fig. 2; ours: B = 0; paper: fails)." in index
    assert "**Not tested by this run:** C at the end (Fig. 3: needs 30 s)." in index


def test_a_failing_section_is_reported_and_the_others_still_run(tmp_path, monkeypatch, capsys):
    def broken(out_dir, **kwargs):
        raise RuntimeError("all 4 episodes errored")

    real = experiments.get_section

    def get_section(name):
        return broken if name == "acc" else real(name)

    monkeypatch.setattr(cli, "get_section", get_section)
    pytest.importorskip("matplotlib")
    code = cli.main(["reproduce", "acc", "double-integrator", "--quick", "--out", str(tmp_path)])
    assert code == 1
    captured = capsys.readouterr()
    assert "FAILED" in captured.out and "all 4 episodes errored" in captured.out
    assert "failed sections: acc" in captured.err
    index = (tmp_path / "index.md").read_text()
    assert "## acc" in index and "**failed**" in index and "all 4 episodes errored" in index
    assert (tmp_path / "double-integrator" / "summary.md").exists()


def test_reproduce_passes_episodes_through(tmp_path, monkeypatch, capsys):
    seen = {}

    def fake(out_dir, **kwargs):
        seen.update(kwargs)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.md").write_text("x")
        return out_dir / "summary.md"

    monkeypatch.setattr(cli, "get_section", lambda name: fake)
    cli.main(["reproduce", "multi-agent", "--episodes", "1", "--out", str(tmp_path)])
    assert seen["episodes"] == 1
    # a count below 1 (0 too, not read as "unset") is an argparse error
    for flag, bad in (("--episodes", "0"), ("--episodes", "-3"), ("--jobs", "0"), ("--jobs", "x")):
        with pytest.raises(SystemExit):
            cli.main(["reproduce", "multi-agent", flag, bad, "--out", str(tmp_path)])
        err = capsys.readouterr().err
        assert flag in err and "expected an integer >= 1" in err


def test_cache_command_shows_and_clears_the_compiled_solvers(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path))
    folder = tmp_path / "codegen"
    folder.mkdir()
    (folder / "mpc_sqp_0123.so").write_bytes(b"x" * 2000)
    assert cli.main(["cache"]) == 0
    assert "1 compiled solver(s), 0.0 MB (limit 256 MB)" in capsys.readouterr().out
    assert cli.main(["cache", "--clear"]) == 0
    out = capsys.readouterr().out
    assert "removed 1 compiled solver(s)" in out and "0 compiled solver(s)" in out
    assert not any(folder.glob("*.so"))


def test_rerunning_one_section_keeps_the_others_in_the_index(tmp_path, monkeypatch, capsys):
    """index.md keeps the sections run into the same folder before, in the sections' order."""

    def fake(out_dir, **kwargs):
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.md").write_text("x")
        return out_dir / "summary.md"

    monkeypatch.setattr(cli, "get_section", lambda name: fake)
    first, second = list(experiments.SECTIONS)[:2]
    assert cli.main(["reproduce", first, "--out", str(tmp_path)]) == 0
    assert cli.main(["reproduce", second, "--out", str(tmp_path), "--episodes", "2"]) == 0
    index = (tmp_path / "index.md").read_text()
    assert f"[{first}]" in index and f"[{second}]" in index
    assert index.index(f"[{first}]") < index.index(f"[{second}]")  # sections' order
    if second != "multi-agent":
        assert "--episodes applies to the multi-agent section only" in capsys.readouterr().err
