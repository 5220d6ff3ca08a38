"""The benchmarks' naive baseline (``benchmarks/baseline.py``): it validates its inputs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ocbf_gym.envs.triple_integrator import TripleIntegratorEnv

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from baseline import OptiBaseline


@pytest.fixture(scope="module")
def spec():
    return TripleIntegratorEnv().control_spec()


@pytest.mark.parametrize("horizon", [float("inf"), float("nan"), None, True, 0, 2.5, "8"])
def test_opti_baseline_bad_horizon_raises(spec, horizon):
    with pytest.raises(ValueError, match="horizon"):
        OptiBaseline(spec, horizon=horizon)


@pytest.mark.parametrize("bad", [None, "triple", TripleIntegratorEnv()])
def test_opti_baseline_needs_a_spec(bad):
    with pytest.raises(TypeError, match="ControlSpec"):
        OptiBaseline(bad, horizon=2)


@pytest.mark.parametrize("entry", [0, 3])
def test_opti_baseline_nan_observation_raises(spec, entry):
    base = OptiBaseline(spec, horizon=2)
    obs, _ = TripleIntegratorEnv().reset(seed=0)
    obs = np.array(obs, dtype=float)  # [x (3), reference (3)]
    obs[entry] = np.nan
    with pytest.raises(ValueError, match="finite"):
        base.act(obs)
    with pytest.raises(ValueError, match="finite"):
        base.predict(obs)
    assert np.all(np.isfinite(base.act(np.nan_to_num(obs))))
