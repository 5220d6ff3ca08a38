"""The compiled-solver cache and generated code (ocbf_gym.backends.cache / .codegen).

Contracts under test: a damaged library is never handed to the dynamic loader (which would kill
the process with SIGBUS/SIGILL/SIGSEGV), it is compiled again; two processes that need the same
library compile it once; a generated solver is compiled before the first solve, so the answers
are the same bit for bit whatever the cache held; a companion function that disagrees with its
original is refused.  The damaged-cache cases run in a child process, so that a regression
shows as a failed test, not as a crashed test run.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import warnings

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.backends import cache, codegen

pytestmark = pytest.mark.skipif(codegen.find_compiler() is None, reason="no C compiler")

# a small problem (one step of the CBF-QP filter on the double integrator) compiles in < 1 s
CHILD = textwrap.dedent(
    """
    import logging, sys
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    import gymnasium as gym, numpy as np, ocbf_gym
    from ocbf_gym.wrappers import SafetyFilter
    env = SafetyFilter(gym.make("ocbf_gym/DoubleIntegrator-v0"), form="dcbf", horizon=1)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ , info = env.step(np.array([1.0, 1.0]))
        assert info["safety"]["success"], info["safety"]["status"]
    print(env.controller.mpc.backend_impl, repr(float(obs[0])))
    """
)


def _child(tmp_path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OCBF_GYM_CACHE": str(tmp_path)}
    return subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=600
    )


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    """A cache holding the child's libraries, and the child's answer."""
    tmp = tmp_path_factory.mktemp("cache")
    run = _child(tmp)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[0] == "generated"
    return tmp, run.stdout


def _damage(path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 3]
    elif how == "flipped":
        rng = np.random.default_rng(0)
        for i in rng.choice(len(data), 200, replace=False):
            data[i] ^= 0xFF
    elif how == "zeroed":
        start = len(data) // 2
        data[start : start + 4096] = bytes(4096)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncated", "flipped", "zeroed", "no manifest"])
def test_a_damaged_library_is_compiled_again_not_loaded(compiled, tmp_path, how):
    src, answer = compiled
    (tmp_path / "codegen").mkdir()
    for f in (src / "codegen").iterdir():
        if not f.name.startswith("."):
            (tmp_path / "codegen" / f.name).write_bytes(f.read_bytes())
    libs = sorted((tmp_path / "codegen").glob("*.so"))
    for lib in libs:
        if how == "no manifest":
            cache.manifest(lib).unlink()
        else:
            _damage(lib, how)
        assert not cache.is_intact(lib)
    run = _child(tmp_path)
    assert run.returncode == 0, f"child died ({run.returncode}): {run.stderr[-2000:]}"
    assert run.stdout == answer  # the same implementation, the same bits
    assert run.stderr.count("compiling") == len(libs)
    assert all(cache.is_intact(lib) for lib in libs)


def test_an_intact_cache_is_loaded_without_compiling(compiled):
    tmp, answer = compiled
    run = _child(tmp)
    assert run.returncode == 0 and run.stdout == answer
    assert "compiling" not in run.stderr


def test_two_processes_compile_one_library_once(tmp_path):
    env = {**os.environ, "OCBF_GYM_CACHE": str(tmp_path)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", CHILD],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-1000:] for o in outs]
    assert outs[0][0] == outs[1][0] and outs[0][0].split()[0] == "generated"
    n_libs = len(list((tmp_path / "codegen").glob("*.so")))
    assert sum(o[1].count("compiling") for o in outs) == n_libs


def _closed_loop(steps: int = 25) -> np.ndarray:
    env = gym.make("ocbf_gym/DoubleIntegrator-v0", start_noise=1.0)
    ctrl = MPCController.from_env(env, horizon=8, form=forms.GOCBF(1.0, 1e2))
    assert ctrl.mpc.backend_impl == "generated"
    obs, _ = env.reset(seed=56)
    states = [obs]
    for _ in range(steps):
        obs, *_ = env.step(ctrl.predict(obs)[0])
        states.append(obs)
    return np.array(states)


def test_answers_do_not_depend_on_what_the_cache_held(tmp_path, monkeypatch):
    """The issue's case (GOCBF, seed 56): an empty cache and a filled one give the same bits."""
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path))
    cold = _closed_loop()  # compiles first, then solves
    warm = _closed_loop()  # loads the cached library
    np.testing.assert_array_equal(cold, warm)


def test_the_optimisation_level_names_the_library_not_the_answers(tmp_path, monkeypatch):
    """``$OCBF_GYM_OPT`` compiles another library (the test suite runs ``-Og``, which compiles
    faster; users get ``-O2``) with the same answers: the level must not change what a solver
    returns, or the tests would not vouch for the default build.  (On x86-64, whose baseline
    has no fused multiply-add, the bits agree; a target with one may contract ``a * b + c``
    differently at each level, a rounding-level difference.)"""
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path))
    runs, libs = {}, {}
    for level in ("-O2", "-Og"):
        monkeypatch.setenv("OCBF_GYM_OPT", level)
        runs[level] = _closed_loop()
        libs[level] = {p.name for p in (tmp_path / "codegen").glob("*.so")} - set().union(
            *libs.values()
        )
    assert libs["-O2"] and libs["-Og"]  # each level compiled libraries of its own
    np.testing.assert_allclose(runs["-Og"], runs["-O2"], rtol=0, atol=1e-12)
    monkeypatch.setenv("OCBF_GYM_OPT", "-O9")
    with pytest.raises(ValueError, match=r"OCBF_GYM_OPT must be one of .*-O2.*'-O9'"):
        codegen.opt_level()
    monkeypatch.setenv("OCBF_GYM_OPT", "")
    assert codegen.opt_level() == codegen.OPT_LEVEL == "-O2"


def test_a_companion_that_disagrees_with_its_original_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    fn = ca.Function("probe_f", [x], [2 * x])
    companion = ca.Function("probe_c", [x], [3 * x + 1])
    owner = type("Owner", (), {})()
    ok = codegen.load_generated(fn, [companion], owner=owner)
    assert ok is not None and float(ok[1](2.0)) == 7.0
    with pytest.warns(RuntimeWarning, match="disagrees"):
        bad = codegen.load_generated(
            fn, [companion], owner=owner, transform=lambda t: t.replace("a0=3.;", "a0=4.;")
        )
    assert bad is None


def test_a_full_memory_pool_loads_a_private_copy(tmp_path, monkeypatch):
    """More MPCs of one problem than the library's memory pool serves: the next one loads a
    copy with a pool of its own and runs generated, with the same answers."""
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path))
    monkeypatch.setattr(codegen, "MAX_SHARERS", 1)
    from ocbf_gym.mpc import MPC

    spec = gym.make("ocbf_gym/DoubleIntegrator-v0").unwrapped.control_spec()
    a, b = (MPC.filter(spec, "dcbf", 1) for _ in range(2))
    assert a.backend_impl == b.backend_impl == "generated"
    x0, bp = np.array([-5.0, -5.0, 0.0, 0.0]), np.array([[-2.0, -2.25, 1.5]])
    sa, sb = a.solve(x0, [1.0, 1.0], bp), b.solve(x0, [1.0, 1.0], bp)
    np.testing.assert_array_equal(sa.w, sb.w)


def test_prune_keeps_the_recently_used_and_loaded_libraries(tmp_path, monkeypatch):
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path))
    folder = cache.cache_dir()
    folder.mkdir(parents=True)
    for i in range(5):  # lib0 oldest ... lib4 newest, 1 kB each
        lib = folder / f"lib{i}.so"
        lib.write_bytes(b"x" * 1000)
        cache.manifest(lib).write_text(cache.digest(lib))
        os.utime(lib, (1e9 + i, 1e9 + i))
    monkeypatch.setitem(cache.LOADED, str(folder / "lib1.so"), 1)  # loaded here
    assert cache.cache_info() == (folder, 5, 5000)
    assert cache.prune_cache(max_bytes=2500) == 3  # lib0, lib2, lib3 go; lib1 is in use
    assert sorted(p.name for p in folder.glob("*.so")) == ["lib1.so", "lib4.so"]
    assert not cache.manifest(folder / "lib0.so").exists()  # its manifest went with it
    assert cache.clear_cache() == 1 and cache.cache_info()[1:] == (1, 1000)
    monkeypatch.setenv("OCBF_GYM_CACHE_MB", "-1")
    with pytest.warns(RuntimeWarning, match="OCBF_GYM_CACHE_MB"):
        assert cache.cache_limit_bytes() == cache.CACHE_MB * 1e6
    monkeypatch.setenv("OCBF_GYM_CACHE_MB", "0.5")
    assert cache.cache_limit_bytes() == 5e5


def test_no_compiler_runs_interpreted_with_one_warning(monkeypatch):
    from ocbf_gym.mpc import MPC

    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    spec = gym.make("ocbf_gym/DoubleIntegrator-v0").unwrapped.control_spec()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mpc = MPC.filter(spec, "dcbf", 1)
    assert [str(w.message) for w in caught if "C compiler" in str(w.message)]
    assert mpc.backend_impl.startswith("interpreted")
    sol = mpc.solve([-5.0, -5.0, 0.0, 0.0], [1.0, 1.0], [[-2.0, -2.25, 1.5]])
    assert sol.success
