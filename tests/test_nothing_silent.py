"""Regression tests of the "nothing silent" fixes (commit 2aa3552): every one of them fails on
the commit before (c84f10e).

1. a NaN in the state ends the episode as ``non_finite`` on the numba backend too;
2. non-finite or absurd option values are rejected, naming the option;
3. options of the wrong type are rejected, naming the option;
5. a malformed ``FORMATION_ENV_THREADS`` is ignored with one warning;
7. clipping warns once per env (constant message) and counts in ``info["n_clipped"]``;
8. one action validation for every env: masked, complex, bool, ragged rejected; torch accepted;
9. clear errors before reset, no overflow warnings on a non-finite step, ell = 1 at coincident
   agents, and ``random_10000`` in bounded memory.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from helpers import canon

import formation_env
from formation_env import compiled
from formation_env.core.params import Formation, Scenario
from formation_env.core.presets import paper_tetrahedron
from formation_env.envs.task import EnvConfig, FormationTask
from formation_env.envs.vector import FormationVecEnv

BACKENDS = ("numba", "numpy")


def zero_actions(env):
    return {a: np.zeros(env.action_space(a).shape) for a in env.possible_agents}


def names_option(exc_info, name: str) -> bool:
    return re.search(rf"\b{re.escape(name)}\b", str(exc_info.value)) is not None


def rng_state(env):
    return canon(env.np_random.bit_generator.state)


# -------------------------------------------------------------------------------------------------
# 1. NaN detection on the numba backend
def _rollout_until_end(backend: str, max_steps: int = 600):
    env = formation_env.parallel_env("triangle", damping="paper", init="random",
                                     action_mode="residual", backend=backend)
    obs, _ = env.reset(seed=0)
    assert all(np.isfinite(o).all() for o in obs.values())
    rng = np.random.default_rng(0)
    for k in range(1, max_steps + 1):
        actions = {a: rng.uniform(-1, 1, 2) for a in env.possible_agents}
        obs, rew, term, trunc, infos = env.step(actions)
        for a in env.possible_agents:
            assert np.isfinite(obs[a]).all(), f"{backend}: non-finite observation at step {k}"
            assert np.isfinite(rew[a]), f"{backend}: non-finite reward at step {k}"
        reason = formation_env.reason_name(infos["planar_0"]["reason"])
        if term["planar_0"] or trunc["planar_0"]:
            return k, reason
    return None, None


def test_nan_blow_up_ends_the_episode_on_both_backends_at_the_same_step():
    ends = {b: _rollout_until_end(b) for b in BACKENDS}
    assert ends["numba"] == ends["numpy"]
    step, reason = ends["numpy"]
    assert step is not None and reason == "non_finite"


@pytest.mark.parametrize("field", ["q", "p", "theta"])
@pytest.mark.parametrize("agent", [0, 1, 2])
def test_planted_nan_makes_stats_max_nan_on_numba_like_numpy(field, agent):
    """stats[:, 5] (max |entry| of q, p, theta) is NaN whenever one entry is NaN, also when a
    later agent's finite entries are larger (the old kernel let them overwrite the NaN)."""
    out = {}
    for backend in BACKENDS:
        task = FormationTask(EnvConfig.make("triangle", backend=backend))
        b = task.sample(np.random.default_rng(3), 4)
        getattr(b, field)[1, agent, 0] = np.nan
        getattr(b, field)[3, agent, 1] = np.nan
        out[backend] = task.summarize(b).stats
    for backend, stats in out.items():
        assert np.array_equal(np.isnan(stats[:, 5]), [False, True, False, True]), backend
    np.testing.assert_array_equal(out["numba"][:, 5:], out["numpy"][:, 5:])
    # (stats[:, 4] differs for a NaN in q: see test_fuzz.py::test_min_distance_of_a_nan_state_*)


# -------------------------------------------------------------------------------------------------
# 2. non-finite or absurd values, 3. wrong types
BAD_VALUES = [
    ("u_max", np.inf), ("residual_scale", np.inf), ("effort_coef", np.inf),
    ("collision_penalty", np.inf), ("obs_noise", np.inf), ("obs_noise", 1e39),
    ("init_noise", 1e300), ("init_noise", np.inf), ("init_speed", 1e300), ("init_speed", np.inf),
    ("mass_range", (1e300, 1e300)), ("damping_range", (1e300, 1e300)),
]


@pytest.mark.parametrize(("name", "value"), BAD_VALUES, ids=[f"{n}={v}" for n, v in BAD_VALUES])
def test_non_finite_or_absurd_option_is_a_value_error_naming_it(name, value):
    with pytest.raises(ValueError) as exc:
        formation_env.parallel_env("triangle", **{name: value})
    assert names_option(exc, name), str(exc.value)


BAD_TYPES = [
    ("dt", "0.05"), ("substeps", float("nan")), ("scenario", None), ("dt", True),
    ("max_steps", True), ("obs_theta", "False"), ("substeps", 5.0),
    # a range of the wrong shape: a 0-d array has no len() (it raised that TypeError, unnamed)
    ("damping_range", np.array(0.5)), ("mass_range", np.ones((2, 2))),
]


@pytest.mark.parametrize(("name", "value"), BAD_TYPES, ids=[f"{n}={v!r}" for n, v in BAD_TYPES])
def test_option_of_the_wrong_type_is_a_type_error_naming_it(name, value):
    with pytest.raises(TypeError) as exc:
        if name == "scenario":
            formation_env.parallel_env(value)
        else:
            formation_env.parallel_env("triangle", **{name: value})
    assert names_option(exc, name), str(exc.value)


def test_huge_substeps_is_rejected_up_front():
    with pytest.raises(ValueError) as exc:
        formation_env.parallel_env("triangle", substeps=10**9)
    assert names_option(exc, "substeps"), str(exc.value)


# -------------------------------------------------------------------------------------------------
# 5. FORMATION_ENV_THREADS
def _vec_rollout(n_steps: int = 2):
    # a step reads the thread count; residual actions: the specialised module of the other
    # large-batch tests of paper_tetrahedron (the thread count does not depend on it)
    env = FormationVecEnv(compiled.STEP_PARALLEL_MIN_BATCH, "paper_tetrahedron", seed=0,
                          backend="numba", action_mode="residual")
    out = [canon(env.reset())]
    rng = np.random.default_rng(0)
    for _ in range(n_steps):
        obs, rew, done, infos = env.step(rng.uniform(-1, 1, (env.num_envs, 9)))
        out.append(canon((obs, rew, done)))
    out.append(canon(env.state()))
    return out


@pytest.mark.parametrize("raw", ["", "abc", "1.5", "0"])
def test_malformed_thread_count_warns_once_and_changes_nothing(monkeypatch, raw):
    monkeypatch.delenv(compiled.THREADS_VAR if hasattr(compiled, "THREADS_VAR")
                       else "FORMATION_ENV_THREADS", raising=False)
    expected = _vec_rollout()
    monkeypatch.setattr(compiled.threads, "_parsed", {}, raising=False)  # forget earlier parses
    monkeypatch.setenv("FORMATION_ENV_THREADS", raw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _vec_rollout()
    threads = [w for w in caught if issubclass(w.category, RuntimeWarning)
               and "FORMATION_ENV_THREADS" in str(w.message)]
    assert len(threads) == 1, [str(w.message) for w in caught]
    assert got == expected


@pytest.mark.parametrize("raw", ["99999", "3", "-3", "1e3", "9" * 5000])
def test_thread_count_is_capped_at_the_usable_cpus_with_one_warning(monkeypatch, raw):
    """FORMATION_ENV_THREADS=99999 was taken as it was: ~2,000 threads, 3 steps of 1,024
    formations in 16-42 s. Now it is capped at the CPUs this process may use (its affinity),
    with one warning; a value that is no integer >= 1 warns once and uses them too."""
    monkeypatch.setattr(compiled.threads, "_usable_cpus", lambda: 2)
    monkeypatch.setattr(compiled.threads, "_parsed", {})
    monkeypatch.delenv(compiled.THREADS_VAR, raising=False)
    expected = _vec_rollout()
    monkeypatch.setenv(compiled.THREADS_VAR, raw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert compiled.n_threads() == 2
        got = _vec_rollout()
        assert compiled.n_threads() == 2
    msgs = [str(w.message) for w in caught if compiled.THREADS_VAR in str(w.message)]
    assert len(msgs) == 1 and "2" in msgs[0] and len(msgs[0]) < 200, msgs
    assert ("more than the 2 CPUs" if raw in ("99999", "3") else "must be an integer >= 1") \
        in msgs[0]
    assert compiled.threads._POOL is None or compiled.threads._POOL._max_workers <= 2
    assert got == expected


# -------------------------------------------------------------------------------------------------
# 7. one clip warning per env, counted in the infos
@pytest.mark.parametrize("backend", BACKENDS)
def test_clipping_warns_once_per_env_and_counts_in_infos(backend):
    env = formation_env.parallel_env("triangle", backend=backend)
    rng = np.random.default_rng(1)
    env.reset(seed=0)
    count = 0
    episodes = 1
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(2000):
            actions = {a: rng.uniform(-1.5, 1.5, 2) for a in env.possible_agents}
            count += sum(int(np.abs(a).max() > 1.0) for a in actions.values())
            _, _, term, trunc, infos = env.step(actions)
            assert all(info["n_clipped"] == count for info in infos.values())
            if not env.agents:
                env.reset()
                count = 0
                episodes += 1
    clip = [w for w in caught if issubclass(w.category, UserWarning)]
    assert len(clip) == 1, sorted({str(w.message) for w in clip})[:5]
    assert episodes > 1  # the warning is per env, not per episode


def test_clip_warning_message_is_constant_and_registry_stays_small():
    """Under the default filter the warning registry of the module the warning is attributed
    to holds one key per distinct message: a message with the action values in it grows it."""
    envs = [formation_env.parallel_env("triangle") for _ in range(3)]
    rng = np.random.default_rng(2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for env in envs:
            env.reset(seed=0)
            for _ in range(50):
                env.step({a: rng.uniform(-1.5, 1.5, 2) for a in env.possible_agents})
                if not env.agents:
                    env.reset()
    messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(messages) == len(envs)  # one per env
    assert len(set(messages)) == 1  # constant text: a registry keyed by message does not grow


# -------------------------------------------------------------------------------------------------
# 8. action containers
def test_masked_action_is_rejected_and_env_unchanged():
    env = formation_env.parallel_env("paper_tetrahedron")
    env.reset(seed=0)
    before, rng_before = env.state().copy(), rng_state(env)
    for bad in (np.ma.array([0.1, 0.5, 0.2], mask=[0, 1, 0]), np.ma.masked_all(3)):
        actions = {**zero_actions(env), "free_0": bad}
        with pytest.raises(ValueError, match="masked") as exc:
            env.step(actions)
        assert "free_0" in str(exc.value)
        assert np.array_equal(env.state(), before)
        assert rng_state(env) == rng_before
    # an unmasked masked array is just its data
    ok = {**zero_actions(env), "free_0": np.ma.array([0.1, 0.5, 0.2], mask=[0, 0, 0])}
    env.step(ok)


def _message_kind(text: str) -> str:
    for kind in ("masked", "dtype complex", "dtype bool", "numpy cannot convert"):
        if kind in text:
            return kind
    return text


@pytest.mark.parametrize("view", ["centralized", "shared"])
@pytest.mark.parametrize("kind", ["complex", "bool", "masked", "masked_all"])
def test_vec_env_rejects_actions_like_the_parallel_env(view, kind):
    par = formation_env.parallel_env("paper_tetrahedron")
    par.reset(seed=0)
    vec = FormationVecEnv(2, "paper_tetrahedron", view=view, seed=0)
    vec.reset()
    shape = vec.action_space.shape
    base = np.zeros((vec.num_envs, *shape))

    def make(x):
        if kind == "complex":
            return x.astype(complex)
        if kind == "bool":
            return x.astype(bool)
        if kind == "masked":
            m = np.zeros(x.shape, dtype=bool)
            m.flat[1] = True
            return np.ma.array(x, mask=m)
        return np.ma.masked_all(x.shape)

    with pytest.raises(ValueError) as par_exc:
        par.step({**zero_actions(par), "free_0": make(np.zeros(3))})
    before = vec.state().copy()
    with pytest.raises(ValueError) as vec_exc:
        vec.step(make(base))
    assert "actions" in str(vec_exc.value)
    assert _message_kind(str(vec_exc.value)) == _message_kind(str(par_exc.value))
    assert np.array_equal(vec.state(), before)


def test_ragged_action_names_the_agent():
    env = formation_env.parallel_env("paper_tetrahedron")
    env.reset(seed=0)
    before = env.state().copy()
    with pytest.raises(ValueError, match="free_0"):
        env.step({**zero_actions(env), "free_0": [[0.1], [0.2, 0.3], 0.4]})
    assert np.array_equal(env.state(), before)
    vec = FormationVecEnv(2, "paper_tetrahedron", seed=0)
    vec.reset()
    with pytest.raises(ValueError, match="actions"):
        vec.step([[0.0] * 9, [0.0] * 8])


@pytest.mark.parametrize("grad", [False, True], ids=["plain", "requires_grad"])
def test_torch_tensor_action_gives_the_same_step_as_numpy(grad):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(4)
    acts = {a: rng.uniform(-1, 1, 3 if a.startswith("free") else 2)
            for a in ("planar_0", "planar_1", "planar_2", "free_0")}
    out = []
    for use_torch in (False, True):
        env = formation_env.parallel_env("paper_tetrahedron")
        env.reset(seed=0)
        if use_torch:
            step = {a: torch.tensor(v, dtype=torch.float64, requires_grad=grad)
                    for a, v in acts.items()}
        else:
            step = acts
        out.append(canon(env.step(step)) + (canon(env.state()),))
    assert out[0] == out[1]
    # and in the VecEnv
    flat = np.concatenate([acts[a] for a in ("planar_0", "planar_1", "planar_2", "free_0")])
    res = []
    for use_torch in (False, True):
        vec = FormationVecEnv(1, "paper_tetrahedron", seed=0)
        vec.reset()
        a = flat[None]
        if use_torch:
            a = torch.tensor(a, requires_grad=grad)
        obs, rew, done, _ = vec.step(a)
        res.append(canon((obs, rew, done, vec.state())))
    assert res[0] == res[1]


# -------------------------------------------------------------------------------------------------
# 9. before reset, overflow on a non-finite step, ell = 1, random_10000
def test_render_before_reset_is_a_clear_runtime_error():
    env = formation_env.parallel_env("triangle", render_mode="rgb_array")
    with pytest.raises(RuntimeError, match=r"reset\(\)"):
        env.render()


@pytest.mark.parametrize("prop", ["positions", "momenta", "yaw"])
def test_state_properties_before_reset_are_a_clear_runtime_error(prop):
    env = formation_env.parallel_env("triangle")
    with pytest.raises(RuntimeError, match=rf"{prop} read before reset\(\)"):
        getattr(env, prop)


def test_vec_env_state_before_reset_is_a_clear_runtime_error():
    vec = FormationVecEnv(2, "triangle")
    with pytest.raises(RuntimeError, match=r"reset\(\)"):
        vec.state()


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_step_with_u_ref_block_is_silent(backend):
    env = formation_env.parallel_env("paper_tetrahedron", u_max=1e6, dt=10.0, substeps=1,
                                     obs_u_ref=True, backend=backend)
    env.reset(seed=0)
    ones = {a: np.ones(env.action_space(a).shape) for a in env.possible_agents}
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        obs, rew, term, _, infos = env.step(ones)
    assert formation_env.reason_name(infos["free_0"]["reason"]) == "non_finite" and term["free_0"]
    assert all(np.isfinite(o).all() for o in obs.values())
    assert all(np.isfinite(r) for r in rew.values())


def _ell1_coincident_scenario() -> Scenario:
    sc = paper_tetrahedron()
    f = sc.formation
    q0 = np.array(sc.q0)
    q0[1] = q0[0]  # planar_0 and planar_1 coincide
    return Scenario(name="ell1_coincident", agents=sc.agents,
                    formation=Formation(edges=f.edges, d=f.d, K=f.K, ell=1), q0=q0, p0=sc.p0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_ell1_at_coincident_agents_gives_a_finite_reference(backend):
    env = formation_env.parallel_env(_ell1_coincident_scenario(), collision_dist=0.0,
                                     obs_u_ref=True, init="fixed", backend=backend)
    obs, _ = env.reset(seed=0)
    assert np.array_equal(env.positions[0], env.positions[1])
    for a in env.possible_agents:
        assert np.isfinite(env.reference_force()[a]).all(), a
        layout = env.obs_layout(a)
        block = obs[a][[k for k, n in enumerate(layout) if n.startswith("u_ref")]]
        assert block.size and np.isfinite(block).all(), (a, block)
        assert np.isfinite(obs[a]).all()


@pytest.mark.slow
def test_random_10000_builds_in_bounded_memory():
    """The dense (N, E) incidence of the local reward took 1.8 GB (3.8 GB peak RSS, 20 s) for
    random_10000; sparse it is ~0.2 GB and ~6 s. Measured in a fresh interpreter, by its own
    peak: on Linux ``ru_maxrss`` keeps the forking process's across ``exec`` (here the test
    worker's, with everything it compiled), ``VmHWM`` is the new process's alone."""
    code = textwrap.dedent("""
        import resource, sys, formation_env
        env = formation_env.parallel_env("random_10000")
        try:
            with open("/proc/self/status") as f:
                kb = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
        except (OSError, StopIteration):
            kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            kb //= 1024 if sys.platform == "darwin" else 1  # bytes there
        print(kb // 1024)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    peak_mb = int(out.stdout.split()[-1])
    assert peak_mb < 1200, f"peak RSS {peak_mb} MB"
