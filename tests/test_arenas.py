"""The arena reserve of large ParallelEnvs (formation_env.envs.arenas)."""

import copy
import pickle
import resource
import sys

import numpy as np
import pytest

import formation_env
from formation_env.envs import arenas, parallel
from formation_env.envs.arenas import ArenaReserve

needs_pymalloc = pytest.mark.skipif(not arenas.pymalloc_active(),
                                    reason="the interpreter has no pymalloc arenas")


@pytest.mark.parametrize("bad", [-1, 1.5, "8", None, True])
def test_bad_size_is_named(bad):
    with pytest.raises(ValueError, match=r"n_bytes must be an int >= 0, got"):
        ArenaReserve(bad)


@needs_pymalloc
def test_holds_what_it_was_asked_for():
    r = ArenaReserve(8 * 2**20)
    assert (r.n_bytes, r.held) == (8 * 2**20, 8 * 2**20)
    # one filler in every 1024 kept: two or three in each 1 MiB arena
    assert len(r._kept) == -(-(8 * 2**20 // arenas._FILLER_SIZE) // arenas._KEEP_EVERY)
    assert ArenaReserve(0).held == 0 and not ArenaReserve(0)._kept


def test_empty_without_pymalloc(monkeypatch):
    monkeypatch.setattr(arenas, "pymalloc_active", lambda: False)
    r = ArenaReserve(8 * 2**20)
    assert (r.n_bytes, r.held, r._kept) == (8 * 2**20, 0, [])


@pytest.mark.parametrize("env_value, active", [("malloc", False), ("malloc_debug", False),
                                               ("pymalloc", True), ("pymalloc_debug", True),
                                               ("debug", True), ("default", True), ("", True)])
def test_pymalloc_follows_the_environment(monkeypatch, env_value, active):
    monkeypatch.setenv("PYTHONMALLOC", env_value)
    built_with = bool(arenas.sysconfig.get_config_var("WITH_PYMALLOC")) and not \
        arenas.sysconfig.get_config_var("Py_GIL_DISABLED")
    assert arenas.pymalloc_active() is (active and built_with)


@needs_pymalloc
def test_copies_build_their_own():
    r = ArenaReserve(4 * 2**20)
    for c in (pickle.loads(pickle.dumps(r)), copy.deepcopy(r), copy.copy(r)):
        assert (c.n_bytes, c.held) == (r.n_bytes, r.held)
        assert len(c._kept) == len(r._kept) and c._kept[0] is not r._kept[0]


def _faults_of_churn(rounds=6, objects=40_000) -> int:
    """Minor page faults of ``rounds`` times building and dropping ``objects`` small lists
    (~8 MB of pymalloc blocks each time), as a step's output is built and dropped."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        junk = [[0.5 + k, k] for k in range(objects)]
        del junk
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@needs_pymalloc
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="minor faults as Linux counts")
def test_keeps_the_arenas_of_a_dropped_output_mapped():
    """What it is for: without it, every round maps fresh arenas and faults on their pages;
    with it (larger than a round), the rounds reuse the same arenas."""
    _faults_of_churn(rounds=1)
    without = _faults_of_churn()
    reserve = ArenaReserve(32 * 2**20)
    with_it = _faults_of_churn()
    del reserve
    assert without > 1_000, without  # ~2,000 pages mapped again per round
    assert with_it < without / 10, (with_it, without)


def test_env_keeps_a_reserve_from_the_threshold_on(monkeypatch):
    monkeypatch.setattr(parallel, "RESERVE_MIN_AGENTS", 20)
    small = formation_env.parallel_env("random_19")
    assert small._arenas is None
    env = formation_env.parallel_env("random_20")
    assert env._arenas.n_bytes == 20 * parallel.RESERVE_BYTES_PER_AGENT
    env.reset(seed=0)
    twin = pickle.loads(pickle.dumps(env))
    assert twin._arenas.n_bytes == env._arenas.n_bytes and twin._arenas is not env._arenas
    zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    out, out_twin = env.step(zero), twin.step(zero)
    for a in env.possible_agents:
        assert np.array_equal(out[0][a], out_twin[0][a])
    env.close()
    assert env._arenas is None
    with pytest.raises(RuntimeError, match=r"step\(\) called after close\(\)"):
        env.step(zero)  # a closed env says so


def test_default_threshold():
    assert parallel.RESERVE_MIN_AGENTS == 2_000
    assert parallel._arena_reserve(1_999) is None
    assert parallel._arena_reserve(2_000).n_bytes == 2_000 * parallel.RESERVE_BYTES_PER_AGENT
