"""Argument checks of the experiment sections (before anything runs or is written)."""

from __future__ import annotations

import pytest

from ocbf_gym.experiments import adaptive_cruise as acc


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"jobs": 0}, "jobs"),
        ({"jobs": -1}, "jobs"),  # a negative count is an error, not "one worker"
        ({"v0s": []}, "v0s"),  # an empty list is an error, not "the default speeds"
        ({"controllers": []}, "controllers"),
        ({"duration": 0.0}, "duration"),
        ({"duration": -1.0}, "duration"),
    ],
)
def test_acc_run_rejects_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        acc.run(tmp_path / "acc", **{"controllers": ["cbf"], "v0s": [26.0], **kwargs})
    assert not (tmp_path / "acc").exists()
