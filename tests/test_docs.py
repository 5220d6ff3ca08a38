"""The README's and the docs' examples run verbatim, each block on its own, and print what they
show; every module of the package has a place in the API reference; the custom-env example
keeps its promise."""

from __future__ import annotations

import contextlib
import importlib
import io
import pkgutil
import re
from pathlib import Path

import pytest

import ocbf_gym

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _blocks() -> list[tuple[str, str]]:
    """(label, code) of every ```python block of the README and the docs pages."""
    out = []
    for page in PAGES:
        for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), re.S)):
            out.append((f"{page.relative_to(ROOT)}[{i}]", code))
    return out


BLOCKS = _blocks()


def test_the_readme_has_examples():
    assert sum(label.startswith("README.md") for label, _ in BLOCKS) >= 3


@pytest.mark.parametrize("code", [c for _, c in BLOCKS], ids=[label for label, _ in BLOCKS])
def test_an_example_runs_alone_and_prints(code, tmp_path, monkeypatch):
    """Copied alone into a fresh interpreter namespace, the block runs and prints something."""
    monkeypatch.chdir(tmp_path)  # blocks may write files
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "<example>", "exec"), {"__name__": "__main__"})
    assert out.getvalue().strip(), "the example prints nothing"


#: Modules that are machinery, not API: argument checks, the command line (documented by
#: ``ocbf-gym --help`` and the getting-started page), and the executors' back ends.
INTERNAL = {
    "ocbf_gym.checks",
    "ocbf_gym.cli",
    "ocbf_gym.train_command",
    "ocbf_gym.executors.pool",
    "ocbf_gym.executors.ray_cluster",
}


def test_every_module_is_in_the_api_reference():
    documented = set()
    for rst in (ROOT / "docs" / "api").glob("*.rst"):
        documented |= set(re.findall(r"\.\. ocbf-module:: (\S+)", rst.read_text()))
    missing = []
    for mod in pkgutil.walk_packages(ocbf_gym.__path__, "ocbf_gym."):
        name = mod.name
        if any(part.startswith("_") for part in name.split(".")) or name.endswith("__main__"):
            continue
        top = name.split(".")[1]
        if top == "experiments":  # documented as one package
            continue
        if name not in documented and name not in INTERNAL:
            missing.append(name)
    assert not missing, f"modules without an API page entry: {missing}"


def test_custom_env_example_filters_remove_the_violations(capsys):
    """examples/custom_env.py: a user's env with control_spec(); both filters keep it safe."""
    import runpy

    runpy.run_path(str(ROOT / "examples" / "custom_env.py"), run_name="__main__")
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("| ") and not line.startswith("| filter")
    }
    # columns: success, violations/episode, interventions/episode, min h, steps
    assert float(rows["no filter"][1]) > 0
    assert float(rows["CBF-QP (DCBF, N=1)"][1]) == 0 and float(rows["GOCBF (N=8)"][1]) == 0
    assert float(rows["GOCBF (N=8)"][2]) < float(rows["CBF-QP (DCBF, N=1)"][2])  # less intrusive


def test_the_package_imports_every_module():
    for mod in pkgutil.walk_packages(ocbf_gym.__path__, "ocbf_gym."):
        if "experiments" in mod.name or mod.name.endswith("__main__"):
            continue
        importlib.import_module(mod.name)
