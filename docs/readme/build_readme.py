"""Assemble README.md from the fragments in this folder: python docs/readme/build_readme.py"""

from pathlib import Path

ORDER = [
    "head",
    "foundation",
    "feasibility",
    "acc",
    "multi_agent",
    "safe_rl",
    "speed",
    "architecture",
    "development",
]

here = Path(__file__).parent
parts = [(here / f"{n}.md").read_text().strip() for n in ORDER if (here / f"{n}.md").exists()]
(here.parent.parent / "README.md").write_text("\n\n".join(parts) + "\n")
