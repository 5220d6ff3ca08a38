"""What every section's summary shares (ocbf_gym.experiments.report): the header's command,
the verdicts table, ``verdicts.json`` and the index paragraph."""

from __future__ import annotations

import re

import numpy as np

from ocbf_gym.experiments import report
from ocbf_gym.experiments.report import Claim

CLAIMS = [
    Claim("Fig. 1", "A grows", "A increasing", "grows", "1 < 2", np.bool_(True)),
    Claim("Fig. 2", "B fails", "B > 0 somewhere", "fails", "B = 0", False),
    Claim("Fig. 3", "C at the end", "C at 30 s", "-", "needs 30 s", None),
]


def test_command_line_is_the_cli_unless_a_library_option_was_given():
    kw = {"quick": True, "jobs": 2}
    assert report.command_line("acc", "m", **kw) == "ocbf-gym reproduce acc --quick --jobs 2"
    assert (
        report.command_line("multi-agent", "m", quick=False, jobs=None, flags={"episodes": 3})
        == "ocbf-gym reproduce multi-agent --episodes 3"
    )
    lib = report.command_line("acc", "pkg.acc", **kw, library={"v0s": (32.0,), "duration": None})
    assert lib == "pkg.acc.run(out_dir, quick=True, jobs=2, v0s=(32.0,))"


def test_header_states_command_and_machine_without_a_date():
    text = "\n".join(report.header("T", "ocbf-gym reproduce acc", jobs=2, wall=12.3))
    assert text.startswith("# T") and "Command: `ocbf-gym reproduce acc`" in text
    assert f"{report.os.cpu_count()} CPUs" in text and "2 worker process(es)" in text
    assert "UTC" not in text and not re.search(r"\d{4}-\d\d-\d\d", text)  # no date


def test_verdicts_table_counts_and_round_trips(tmp_path):
    md = report.claims_markdown(CLAIMS)
    assert "1 of the 2 claims tested by this run hold (1 not tested)." in md
    assert "| Fig. 2 | B fails | B > 0 somewhere | fails | B = 0 | **does not hold** |" in md
    path = report.write_verdicts(tmp_path, CLAIMS)
    assert path.name == report.VERDICTS_FILE
    back = report.read_verdicts(path)
    assert back == CLAIMS and type(back[0].holds) is bool
    assert [c.verdict for c in back] == ["holds", "does not hold", "not tested"]


def test_paragraph_says_what_reproduces_and_what_does_not():
    text = report.verdict_paragraph(CLAIMS)
    assert text.startswith("**1 of 2 tested claims hold.** **Reproduces:** A grows (Fig. 1).")
    assert "**Does not reproduce:** B fails (Fig. 2; ours: B = 0; paper: fails)." in text
    assert "**Not tested by this run:** C at the end (Fig. 3: needs 30 s)." in text


def test_md_table_escapes_pipes():
    assert report.md_table(["a"], [["|x|"]]).splitlines()[-1] == "| \\|x\\| |"
