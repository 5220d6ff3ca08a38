"""info["safety"]'s deep copy (SafetyInfo) is copy.deepcopy's result, only cheaper."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym.controllers.safety_info import SafetyInfo
from ocbf_gym.wrappers import SafetyFilter


def _same(a, b) -> bool:
    """Equal structure and values, arrays compared by value and dtype."""
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return type(a) is type(b) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and a == b


def _arrays(x):
    if isinstance(x, np.ndarray):
        yield x
    elif isinstance(x, dict):
        for k, v in x.items():
            yield from _arrays(k)
            yield from _arrays(v)
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _arrays(v)


def _filtered_info() -> SafetyInfo:
    env = SafetyFilter(gym.make("ocbf_gym/DoubleIntegrator-v0"), horizon=1, certified=False)
    env.reset(seed=0)
    info = env.step(np.array([1.0, -1.0]))[4]["safety"]
    env.close()
    return info


def test_a_filtered_step_reports_a_safety_info_dict():
    info = _filtered_info()
    assert type(info) is SafetyInfo and isinstance(info, dict)
    assert {"proposed", "applied", "intervened", "h", "h0", "certified"} <= set(info)


def test_deepcopy_is_the_generic_deepcopy_and_shares_no_array():
    info = _filtered_info()
    shared = np.arange(3.0)
    info.update(
        user_list=[1, {"a": np.ones(2)}],  # a value a user stored: the generic walk copies it
        same_twice=shared,
        again=shared,
        scalar=np.float64(2.5),
        obj=np.array([None, 1], dtype=object),
    )
    info[(1, 2)] = "a tuple key"
    got = copy.deepcopy(info)
    want = SafetyInfo(copy.deepcopy(dict(info)))
    assert type(got) is SafetyInfo and _same(got, want)
    original = {id(a) for a in _arrays(info)}
    assert not original & {id(a) for a in _arrays(got)}
    assert got["same_twice"] is got["again"]  # one array twice stays one, as deepcopy keeps it
    got["user_list"][1]["a"][0] = 7.0
    got["h"][...] = -1.0
    assert info["user_list"][1]["a"][0] == 1.0 and not np.any(info["h"] == -1.0)


def test_deepcopy_inside_a_list_keeps_the_memo():
    """DummyVecEnv deep-copies its list of infos: one info twice in it stays one object."""
    info = _filtered_info()
    a, b = copy.deepcopy([info, info])
    assert a is b and a is not info and _same(a, info)


def test_pickle_round_trip_keeps_the_type():
    info = _filtered_info()
    back = pickle.loads(pickle.dumps(info))
    assert type(back) is SafetyInfo and _same(back, info)
