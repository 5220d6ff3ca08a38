"""The README's Python examples run as written (sizes cut down where a block is an experiment).

Each block runs in the namespace of the blocks before it in the same README section, as a
reader would type them.  A cut-down block names the text it replaces: when the README changes,
the test fails and says which replacement no longer applies.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"

#: first line of a block -> replacements (old, new) that make it fast; each ``old`` must occur
CUTS: dict[str, list[tuple[str, str]]] = {
    "from ocbf_gym.feasibility": [
        (
            "np.linspace(-2, 0, 11), np.linspace(0, 2, 11), np.linspace(0, 2, 11)",
            "np.linspace(-2, 0, 3), np.linspace(0, 2, 3), np.linspace(0, 2, 2)",
        ),
        ("jobs=2", "jobs=1"),
    ],
    "from ocbf_gym.evaluation": [
        ("seeds=range(20)", "seeds=range(1)"),
        ('grid={"n_agents": [20, 50]}', 'grid={"n_agents": [4]}'),
        ("seeds=range(100)", "seeds=range(1)"),
        ('executor="process", jobs=2', 'executor="serial"'),
    ],
    "from stable_baselines3": [
        ("SubprocVecEnv([fn, fn])", "DummyVecEnv([fn])"),
        (
            "from stable_baselines3.common.vec_env import SubprocVecEnv",
            "from stable_baselines3.common.vec_env import DummyVecEnv",
        ),
        ("model.learn(20_000, callback=cb)", "model.learn(64, callback=cb)"),
        ('PPO("MlpPolicy",', 'PPO("MlpPolicy", n_steps=32, batch_size=32, device="cpu", env='),
    ],
}


def _sections() -> list[list[str]]:
    """The Python blocks of the README, grouped by ``## `` section."""
    groups: list[list[str]] = []
    for part in re.split(r"^## ", README.read_text(), flags=re.M):
        blocks = re.findall(r"```python\n(.*?)```", part, re.S)
        if blocks:
            groups.append(blocks)
    return groups


def _cut(block: str) -> str:
    for key, cuts in CUTS.items():
        if any(line.startswith(key) for line in block.splitlines()):
            for old, new in cuts:
                assert old in block, f"README block changed: {old!r} is no longer in it"
                block = block.replace(old, new)
    return block


SECTIONS = _sections()


def test_readme_has_the_examples():
    blocks = [b for g in SECTIONS for b in g]
    assert len(blocks) >= 8
    for key in CUTS:  # every cut-down block is still there
        assert any(key in b for b in blocks), f"no README block with {key!r} any more"


@pytest.mark.parametrize("index", range(len(SECTIONS)))
def test_readme_section_examples_run(index, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)  # blocks may write files (results.jsonl)
    namespace: dict = {"__name__": "__readme__"}
    for block in SECTIONS[index]:
        if block.lstrip().startswith("from stable_baselines3"):
            pytest.importorskip("stable_baselines3")
        exec(compile(_cut(block), f"README section {index}", "exec"), namespace)


def test_custom_env_example_filters_remove_the_violations(capsys):
    """examples/custom_env.py: a user's env with control_spec(); both filters keep it safe."""
    import runpy

    example = README.parent / "examples" / "custom_env.py"
    runpy.run_path(str(example), run_name="__main__")
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("| ") and not line.startswith("| filter")
    }
    # columns: success, violations/episode, interventions/episode, min h, steps
    assert float(rows["no filter"][1]) > 0
    assert float(rows["CBF-QP (DCBF, N=1)"][1]) == 0 and float(rows["GOCBF (N=8)"][1]) == 0
    assert float(rows["GOCBF (N=8)"][2]) < float(rows["CBF-QP (DCBF, N=1)"][2])  # less intrusive
