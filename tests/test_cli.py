"""The ``ocbf-gym`` command line: list, reproduce (a real quick section), failure reporting."""

from __future__ import annotations

import pytest

from ocbf_gym import cli, experiments


def test_list_names_envs_forms_and_sections(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    assert "ocbf_gym/DoubleIntegrator-v0" in out and "gocbf" in out and "multi-agent" in out


def test_reproduce_rejects_an_unknown_section_before_running(tmp_path):
    with pytest.raises(ValueError, match="unknown section 'bogus'"):
        cli.main(["reproduce", "double-integrator", "bogus", "--out", str(tmp_path)])
    assert not (tmp_path / "double-integrator").exists()  # nothing ran


def test_reproduce_quick_section_writes_summary_and_index(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    assert cli.main(["reproduce", "double-integrator", "--quick", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "double-integrator" / "summary.md").exists()
    index = (tmp_path / "index.md").read_text()
    assert "[double-integrator](double-integrator/summary.md)" in index
    assert "done in" in capsys.readouterr().out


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
    assert "acc" in index and "**failed**" in index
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
    # 0 was once dropped (falsy) and the default 100 ran; a bad count is an argparse error now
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
    """Found in review: index.md was rewritten with the current call's sections only."""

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
