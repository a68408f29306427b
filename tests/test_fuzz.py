"""Property tests (hypothesis) of "nothing silent" on both backends.

- any action, of any container, dtype or shape, is either rejected with a ``ValueError`` or
  ``TypeError`` naming the agent (or ``actions``) and changes nothing, or stepped with finite
  observations and rewards and a documented ``info["reason"]``; ParallelEnv and VecEnv alike;
- any option dict is either rejected naming an option, or gives an env that resets and steps;
- extreme physics inside the accepted limits stays finite;
- the compiled summary (``compiled.observe_batch``) and transition equal the numpy twin.

The bottom section reproduces, deterministically, the defects these properties found
(``xfail(strict=True)``).
"""

from __future__ import annotations

import dataclasses
import functools
import re
import warnings
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import formation_env
from formation_env.core.params import Scenario
from formation_env.core.presets import paper_tetrahedron
from formation_env.envs.task import REASONS, EnvConfig, FormationTask
from formation_env.envs.vector import FormationVecEnv

try:
    import torch
except ImportError:  # pragma: no cover
    torch = None

BACKENDS = ("numba", "numpy")
SCENARIO = "paper_tetrahedron"  # planar agents (2 action entries) and a free one (3)
AGENTS = ("planar_0", "planar_1", "planar_2", "free_0")
N_FREE = {"planar_0": 2, "planar_1": 2, "planar_2": 2, "free_0": 3}
FUZZ = settings(deadline=None, suppress_health_check=list(HealthCheck), print_blob=True)


def fuzz(n: int) -> settings:
    return settings(FUZZ, max_examples=n)


pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


def finite_step(obs, rewards) -> None:
    for a, o in obs.items():
        assert np.isfinite(o).all(), f"non-finite observation of {a}: {o}"
    for a, r in rewards.items():
        assert np.isfinite(r), f"non-finite reward of {a}: {r}"


def rng_state(gen: np.random.Generator) -> str:
    return repr(gen.bit_generator.state)


# -------------------------------------------------------------------------------------------------
# action strategies: each draw is (value, expected) with expected True (must be accepted, given
# the range rule), False (must be rejected) or None (either)
FLOAT_DTYPES = [np.float16, np.float32, np.float64, np.longdouble, ">f8", ">f4"]
INT_DTYPES = [np.int8, np.int16, np.int64, np.uint8, np.uint64, ">i4"]


def _expect_array(a: np.ndarray, n: int):
    """Expected verdict for a plain array: real numeric, shape (n,), finite in float64."""
    if a.dtype.kind not in "fiu" or a.shape != (n,):
        return False, None
    with np.errstate(all="ignore"):
        f = a.astype(np.float64)
    if not np.isfinite(f).all():
        return False, None
    return True, float(np.abs(f).max(initial=0.0))


@st.composite
def raw_arrays(draw, n: int):
    shape = draw(st.sampled_from([(n,)] * 6 + [(), (n - 1,), (n + 1,), (1, n), (n, 1), (0,)]))
    kind = draw(st.sampled_from(["in", "in", "in", "any", "int", "bool", "complex", "str",
                                 "bytes", "datetime", "object"]))
    if kind == "in":
        dt = np.dtype(draw(st.sampled_from(FLOAT_DTYPES)))
        elems = st.floats(-1, 1, width=min(64, 8 * dt.itemsize))
        return draw(hnp.arrays(dt, shape, elements=elems))
    if kind == "any":
        dt = np.dtype(draw(st.sampled_from(FLOAT_DTYPES)))
        if dt.itemsize > 8:  # longdouble: values beyond float64 too
            vals = draw(st.lists(st.sampled_from(["1e4000", "-1e4000", "0.5", "nan", "2.0"]),
                                 min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
            return np.array(vals, dtype=dt).reshape(shape)
        return draw(hnp.arrays(dt, shape))
    if kind == "int":
        return draw(hnp.arrays(np.dtype(draw(st.sampled_from(INT_DTYPES))), shape))
    if kind == "bool":
        return draw(hnp.arrays(np.bool_, shape))
    if kind == "complex":
        return draw(hnp.arrays(draw(hnp.complex_number_dtypes()), shape))
    if kind == "str":
        return draw(hnp.arrays(draw(hnp.unicode_string_dtypes(max_len=4)), shape))
    if kind == "bytes":
        return draw(hnp.arrays(draw(hnp.byte_string_dtypes(max_len=4)), shape))
    if kind == "datetime":
        return draw(hnp.arrays(draw(hnp.datetime64_dtypes()), shape))
    return draw(hnp.arrays(object, shape, elements=st.floats(-1, 1)))


@st.composite
def good_actions(draw, n: int):
    """A valid action for an agent with ``n`` entries, in one of the accepted containers:
    (value, True, max|entry|)."""
    dt = np.dtype(draw(st.sampled_from(FLOAT_DTYPES + ["int8", "int64", "uint8"])))
    if dt.kind == "f":
        a = draw(hnp.arrays(dt, (n,), elements=st.floats(-1.5, 1.5,
                                                          width=min(64, 8 * dt.itemsize))))
    else:
        a = draw(hnp.arrays(dt, (n,), elements=st.integers(0 if dt.kind == "u" else -2, 2)))
    mag = float(np.abs(a.astype(np.float64)).max())
    how = draw(st.sampled_from(["array", "list", "tuple", "masked", "torch"]))
    if how == "list":
        return a.tolist(), True, mag
    if how == "tuple":
        return tuple(a.tolist()), True, mag
    if how == "masked":
        return np.ma.array(a, mask=np.zeros(n, dtype=bool)), True, mag
    if how == "torch" and torch is not None:
        t = torch.tensor(a.astype(np.float64), dtype=draw(st.sampled_from([torch.float32,
                                                                            torch.float64])))
        if draw(st.booleans()):
            t.requires_grad_(True)
        return t, True, float(t.detach().abs().max())
    return a, True, mag


@st.composite
def agent_actions(draw, n: int):
    """(value, expected, max|entry|) for one agent with ``n`` action entries: mostly valid, else
    anything."""
    if draw(st.integers(0, 5)) > 0:
        return draw(good_actions(n))
    how = draw(st.sampled_from(["array"] * 4 + ["list", "masked", "torch", "scalar", "ragged",
                                                "junk"]))
    if how in ("array", "list", "masked"):
        a = draw(raw_arrays(n))
        ok, mag = _expect_array(a, n)
        if how == "array":
            return a, ok, mag
        if how == "masked":
            mask = draw(hnp.arrays(np.bool_, a.shape))
            if mask.any():
                return np.ma.array(a, mask=mask), False, None
            return np.ma.array(a, mask=mask), ok, mag
        lst = a.tolist()
        try:
            conv = np.asarray(lst)
        except (ValueError, TypeError):
            return lst, False, None
        ok, mag = _expect_array(conv, n)
        return lst, ok, mag
    if how == "torch":
        if torch is None:
            return np.zeros(n), True, 0.0
        dtype = draw(st.sampled_from(["float16", "float32", "float64", "int64", "int8", "uint8",
                                      "bool", "complex64"]))
        size = draw(st.sampled_from([n, n, n, n - 1, n + 1]))
        elem = (st.floats(-1.5, 1.5) if dtype.startswith(("float", "complex")) else
                st.booleans() if dtype == "bool" else st.integers(0 if dtype == "uint8" else -2, 2))
        vals = draw(st.lists(elem, min_size=size, max_size=size))
        if vals and draw(st.booleans()) and dtype.startswith("float"):
            vals[0] = draw(st.sampled_from([float("nan"), float("inf"), -float("inf")]))
        t = torch.tensor(vals, dtype=getattr(torch, dtype))
        if dtype.startswith(("float", "complex")) and draw(st.booleans()):
            t.requires_grad_(True)
        if dtype in ("bool", "complex64") or size != n:
            return t, False, None
        f = t.detach().double().numpy()
        if not np.isfinite(f).all():
            return t, False, None
        return t, True, float(np.abs(f).max())
    if how == "scalar":
        v = draw(st.one_of(st.floats(), st.integers(-3, 3), st.just(np.float64(0.1))))
        return v, False, None
    if how == "ragged":
        v = draw(st.sampled_from([[[0.1], [0.2, 0.3]], [0.1, [0.2, 0.3]], [[0.1, 0.2], 0.3, 0.4],
                                  [[], [], []], [[0.1, 0.2]] * n]))
        return v, False, None
    junk = draw(st.sampled_from([None, "0.1", b"\x00\x01", {"x": 1.0}, {0.1, 0.2, 0.3}, object(),
                                 Fraction(1, 2), (x for x in range(n)), range(n), [None] * n,
                                 ["0.1"] * n, [1 + 1j] * n, [True] * n, [10**30] * n]))
    if isinstance(junk, range):  # numpy makes an int array of it: a valid action
        return junk, True, float(n - 1)
    return junk, False, None


@st.composite
def action_dicts(draw):
    """(actions, expected, max|entry|) where expected is True/False/None."""
    vals = {a: draw(agent_actions(N_FREE[a])) for a in AGENTS}
    actions = {a: v[0] for a, v in vals.items()}
    shape_ok = True
    how = draw(st.sampled_from(["dict"] * 8 + ["missing", "extra", "list", "none", "array"]))
    if how == "missing":
        del actions[draw(st.sampled_from(AGENTS))]
        shape_ok = False
    elif how == "extra":
        actions[draw(st.sampled_from(["free_1", "planar_9", 0, None, "PLANAR_0"]))] = np.zeros(2)
        shape_ok = False
    elif how == "list":
        return [v[0] for v in vals.values()], False, None
    elif how == "none":
        return None, False, None
    elif how == "array":
        return np.zeros(9), False, None
    expects = [v[1] for v in vals.values()]
    if not shape_ok or False in expects:
        return actions, False, None
    if None in expects:
        return actions, None, None
    return actions, True, max(v[2] for v in vals.values())


def check_rejection(exc: Exception, names) -> None:
    msg = str(exc)
    assert "actions" in msg or any(a in msg for a in names), msg


# -------------------------------------------------------------------------------------------------
# 1. any action to the ParallelEnv
@functools.cache
def par_env(backend: str, on_invalid: str):
    return formation_env.parallel_env(SCENARIO, backend=backend, on_invalid_action=on_invalid,
                                      obs_noise=0.05, max_steps=40, init="random")


@pytest.mark.parametrize("backend", BACKENDS)
@fuzz(80)
@given(seed=st.integers(0, 2**16), on_invalid=st.sampled_from(["clip", "raise"]),
       pre=st.integers(0, 3), steps=st.lists(action_dicts(), min_size=1, max_size=3))
def test_any_action_is_rejected_cleanly_or_stepped_finitely(backend, seed, on_invalid, pre, steps):
    env = par_env(backend, on_invalid)
    env.reset(seed=seed)
    zero = {a: np.zeros(N_FREE[a]) for a in AGENTS}
    for _ in range(pre):
        env.step(zero)
    for actions, expected, mag in steps:
        if not env.agents:
            env.reset()
        if expected and on_invalid == "raise" and mag > 1.0:
            expected = False
        state, rng = env.state().copy(), rng_state(env.np_random)
        try:
            obs, rew, term, trunc, infos = env.step(actions)
        except (ValueError, TypeError) as exc:
            assert expected is not True, f"valid actions rejected: {exc}"
            check_rejection(exc, AGENTS)
            assert np.array_equal(env.state(), state, equal_nan=True)
            assert rng_state(env.np_random) == rng
            event(f"rejected ({type(exc).__name__}), expected {expected}")
            continue
        assert expected is not False, f"invalid actions accepted: {actions!r}"
        event(f"stepped, expected {expected}")
        finite_step(obs, rew)
        assert np.isfinite(env.state()).all()
        for info in infos.values():
            assert type(info["reason"]) is int and 0 <= info["reason"] < len(REASONS)
            assert isinstance(info["n_clipped"], int) and info["n_clipped"] >= 0
        assert set(obs) == set(rew) == set(AGENTS)


# -------------------------------------------------------------------------------------------------
# 2. the VecEnv, both views
@functools.cache
def vec_env(backend: str, view: str, on_invalid: str):
    return FormationVecEnv(3, SCENARIO, view=view, seed=0, backend=backend, max_steps=5,
                           on_invalid_action=on_invalid, init="random")


@st.composite
def vec_actions(draw, shape, free):
    """(actions, expected, max|entry| on the free entries) for a VecEnv with action ``shape``;
    ``free`` is the mask of the entries the env uses (the rest is ignored)."""
    how = draw(st.sampled_from(["array"] * 4 + ["list", "masked", "torch", "wrong", "junk"]))
    kind = draw(st.sampled_from(["in", "in", "any", "int", "bool", "complex", "str", "object"]))
    if kind == "in":
        dt = np.dtype(draw(st.sampled_from(FLOAT_DTYPES)))
        a = draw(hnp.arrays(dt, shape, elements=st.floats(-1, 1, width=min(64, 8 * dt.itemsize))))
    elif kind == "any":
        a = draw(hnp.arrays(np.dtype(draw(st.sampled_from(FLOAT_DTYPES[:3]))), shape))
    elif kind == "int":
        a = draw(hnp.arrays(np.dtype(draw(st.sampled_from(INT_DTYPES))), shape))
    elif kind == "bool":
        a = draw(hnp.arrays(np.bool_, shape))
    elif kind == "complex":
        a = draw(hnp.arrays(np.complex128, shape))
    elif kind == "str":
        a = draw(hnp.arrays(draw(hnp.unicode_string_dtypes(max_len=3)), shape))
    else:
        a = draw(hnp.arrays(object, shape, elements=st.floats(-1, 1)))
    def expect(x):
        if x.dtype.kind not in "fiu" or x.shape != shape:
            return False, None
        with np.errstate(all="ignore"):
            f = x.astype(np.float64)
        if not np.isfinite(f[free]).all():
            return False, None
        return True, float(np.abs(f[free]).max())

    ok, mag = expect(a)
    if how == "array":
        return a, ok, mag
    if how == "list":
        return a.tolist(), *expect(np.asarray(a.tolist()))
    if how == "masked":
        mask = draw(hnp.arrays(np.bool_, shape))
        return np.ma.array(a, mask=mask), (False if mask.any() else ok), mag
    if how == "torch":
        if torch is None or kind not in ("in", "int"):
            return a, ok, mag
        t = torch.tensor(np.ascontiguousarray(a.astype(np.float64)))
        if draw(st.booleans()):
            t.requires_grad_(True)
        return t, ok, mag
    if how == "wrong":
        bad = draw(st.sampled_from([shape[:1], shape[::-1], (shape[0] + 1, shape[1]),
                                    (1, *shape), ()]))
        return np.zeros(bad), False, None
    junk = draw(st.sampled_from([None, "x", {0: 1}, [[0.1, 0.2], [0.3]], [None] * shape[0]]))
    return junk, False, None


@pytest.mark.parametrize("view", ["centralized", "shared"])
@pytest.mark.parametrize("backend", BACKENDS)
@fuzz(40)
@given(data=st.data(), on_invalid=st.sampled_from(["clip", "raise"]))
def test_vec_env_any_action_is_rejected_cleanly_or_stepped_finitely(backend, view, data,
                                                                    on_invalid):
    env = vec_env(backend, view, on_invalid)
    env.seed(data.draw(st.integers(0, 2**16)))
    env.reset()
    shape = (env.num_envs, *env.action_space.shape)
    if view == "centralized":
        free = np.ones(shape, dtype=bool)
    else:
        fm = env.task.free_mask
        free = np.broadcast_to(fm, (env.n_formations, *fm.shape)).reshape(shape)
    for _ in range(data.draw(st.integers(1, 3))):
        actions, expected, mag = data.draw(vec_actions(shape, free))
        if expected and on_invalid == "raise" and mag > 1.0:
            expected = False
        state = env.state().copy()
        try:
            obs, rew, done, infos = env.step(actions)
        except (ValueError, TypeError) as exc:
            assert expected is not True, f"valid actions rejected: {exc}"
            check_rejection(exc, AGENTS)
            assert np.array_equal(env.state(), state, equal_nan=True)
            event(f"rejected, expected {expected}")
            continue
        assert expected is not False, f"invalid actions accepted: {actions!r}"
        event(f"stepped, expected {expected}")
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        assert obs.shape == (env.num_envs, *env.observation_space.shape)
        for info in infos:
            if "reason" in info:
                assert type(info["reason"]) is int and 0 <= info["reason"] < len(REASONS)
                assert np.isfinite(info["terminal_observation"]).all()


# -------------------------------------------------------------------------------------------------
# 3. any option dict
FIELDS = [f.name for f in dataclasses.fields(EnvConfig) if f.name not in ("scenario", "backend")]
POS = dict(min_value=1e-6, allow_nan=False, allow_infinity=False)


def _unit(lo, hi):
    # (the bounds used here are exact in float32, and float32(lo) > 0 for lo > 0)
    return st.one_of(st.floats(lo, hi), st.integers(int(np.ceil(lo)), int(hi)),
                     st.floats(lo, hi).map(np.float32))


def _pair(lo, hi):
    return st.tuples(st.floats(lo, hi), st.floats(lo, hi)).map(sorted).flatmap(
        lambda p: st.sampled_from([tuple(p), list(p), np.array(p)]))


VALID = {
    "dt": _unit(1e-3, 10.0).filter(lambda x: x > 0),
    "substeps": st.one_of(st.integers(1, 4), st.integers(1, 4).map(np.int64)),
    "method": st.sampled_from(["rk4", "euler", "rk5"]),
    "damping": st.sampled_from([None, "paper", "quadratic", "linear", "none"]),
    "damping_range": st.one_of(st.none(), _pair(1e-3, 1e3)),
    "mass_range": st.one_of(st.none(), _pair(1e-3, 1e3)),
    "init": st.sampled_from([None, "fixed", "random"]),
    "init_noise": _unit(0.0, 1e3),
    "init_speed": _unit(0.0, 1e3),
    "frame": st.sampled_from(["world", "local"]),
    "action_mode": st.sampled_from(["force", "residual"]),
    "reference": st.sampled_from(["adaptive", "ida-pbc", "gradient"]),
    "gamma": _unit(1e-6, 1e6).filter(lambda x: x > 0),
    "u_max": _unit(1e-6, 1e6).filter(lambda x: x > 0),
    "residual_scale": _unit(1e-6, 1e6).filter(lambda x: x > 0),
    "u_sat": st.one_of(st.none(), _unit(1e-6, 1e6).filter(lambda x: x > 0)),
    "obs_noise": _unit(0.0, 100.0),
    "obs_theta": st.sampled_from([True, False, np.bool_(True)]),
    "obs_u_ref": st.sampled_from([True, False, np.bool_(False)]),
    "obs_time": st.sampled_from([True, False]),
    "obs_delay": st.integers(0, 3),
    "dropout": st.floats(0.0, 0.99),
    "sense_radius": st.one_of(st.none(), st.floats(0.5, 20.0)),
    "obs_links": st.sampled_from([None, True, False]),
    "obs_pad": st.sampled_from([True, False, np.bool_(False)]),
    "act_delay": st.integers(0, 3),
    "actuator_tau": st.one_of(st.just(0.0), st.floats(1e-3, 100.0)),
    "reference_input": st.sampled_from(["true", "measured"]),
    "reward": st.sampled_from(["bounded", "quadratic"]),
    "effort_coef": _unit(0.0, 1.0),  # [0, 1] for the bounded reward (the default)
    "local_ratio": st.floats(0.0, 1.0),
    "collision_dist": st.one_of(st.floats(0.0, 0.5), st.just(0)),
    "collision_penalty": _unit(0.0, 1e9),
    "max_steps": st.one_of(st.integers(1, 30), st.integers(1, 30).map(np.int32)),
    "on_invalid_action": st.sampled_from(["clip", "raise"]),
    "render_mode": st.sampled_from([None, "rgb_array"]),
}
JUNK = st.sampled_from([
    None, True, False, np.bool_(True), "0.05", "rk4", "", b"1", float("nan"), float("inf"),
    -float("inf"), -1, -1e-9, 0, 0.0, 1e300, -1e300, 1001, 10**9, 2.5, 5.0, 1e39, np.float64("nan"),
    np.float32(2.0), np.int64(-3), [1.0, 2.0], (0.5,), (2.0, 1.0), (1e-9, 1.0), (1.0, 1e9),
    (float("nan"), 1.0), {}, object(), 1 + 2j, np.array(0.5), np.array([1.0, 2.0]), "quadratic",
    "RK4", "random", "world ", Fraction(1, 3), "human ", ("a", "b"),
])


@st.composite
def option_dicts(draw):
    """(scenario, options, valid) where valid means every value was drawn from VALID."""
    keys = draw(st.lists(st.sampled_from(FIELDS), max_size=6, unique=True))
    opts = {}
    valid = True
    for k in keys:
        if draw(st.integers(0, 6)) == 0:
            opts[k] = draw(JUNK)
            valid = False  # (a junk value may happen to be valid too)
        else:
            opts[k] = draw(VALID[k])
    if draw(st.integers(0, 15)) == 0:
        opts[draw(st.sampled_from(["dT", "seed", "n_agents", "extra"]))] = 1.0
        valid = False
    if opts.get("obs_pad") is True and opts.get("obs_links") is False:
        valid = False  # refused: padding needs the link blocks
    if draw(st.integers(0, 9)) > 0:
        scenario = draw(st.sampled_from(["triangle", "paper_tetrahedron", "tetrahedron"]))
    else:
        scenario = draw(st.sampled_from(["nope", "random_1", None, 5, b"triangle",
                                         ("triangle",)]))
        valid = False
    return scenario, opts, valid


def names_an_option(msg: str, names) -> bool:
    return any(re.search(rf"\b{re.escape(str(k))}\b", msg) for k in names)


@pytest.mark.parametrize("backend", BACKENDS)
@fuzz(80)
@given(case=option_dicts(), seed=st.integers(0, 2**16))
def test_any_options_are_rejected_naming_one_or_give_a_working_env(backend, case, seed):
    scenario, opts, valid = case
    try:
        env = formation_env.parallel_env(scenario, backend=backend, **opts)
    except (ValueError, TypeError) as exc:
        assert not valid, f"valid options rejected: {exc}"
        assert names_an_option(str(exc), [*opts, "scenario", "task"]), str(exc)
        event(f"rejected ({type(exc).__name__})")
        return
    assert isinstance(scenario, str)
    rng = np.random.default_rng(seed)
    try:
        obs, _ = env.reset(seed=seed)
    except RuntimeError as exc:  # documented: random init with collision_dist too large
        assert "collision_dist" in str(exc)
        event("reset refused (collision_dist)")
        return
    event("env built, stepped 20 times")
    assert all(np.isfinite(o).all() for o in obs.values())
    for _ in range(20):
        if not env.agents:
            obs, _ = env.reset()
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape) for a in env.possible_agents}
        obs, rew, term, trunc, infos = env.step(actions)
        finite_step(obs, rew)
        assert all(0 <= info["reason"] < len(REASONS) for info in infos.values())
        assert np.isfinite(env.state()).all()


# -------------------------------------------------------------------------------------------------
# 4. extreme physics within the limits
def coincident_scenario() -> Scenario:
    sc = paper_tetrahedron()
    q0 = np.array(sc.q0)
    q0[1] = q0[0]
    q0[3, :2] = q0[0, :2]  # the free agent right above them
    return Scenario(name="coincident", agents=sc.agents, formation=sc.formation, q0=q0, p0=sc.p0)


@pytest.mark.parametrize("backend", BACKENDS)
@fuzz(40)
@given(
    scenario=st.sampled_from(["triangle", "paper_tetrahedron", "tetrahedron", "coincident"]),
    dt=st.sampled_from([10.0, 5.0, 1.0, 0.3, 0.05]),
    method=st.sampled_from(["rk4", "euler", "rk5"]),
    damping=st.sampled_from(["paper", "quadratic", "linear", "none"]),
    action_mode=st.sampled_from(["force", "residual"]),
    reference=st.sampled_from(["adaptive", "ida-pbc", "gradient"]),
    frame=st.sampled_from(["world", "local"]),
    big=st.sampled_from([1e6, 1e3, 10.0]),
    mass=st.sampled_from([None, (1e-3, 1e-3), (1e3, 1e3), (1e-3, 1e3)]),
    gamma=st.sampled_from([1.0, 1e6]),
    u_sat=st.sampled_from([None, 1e6, 1e-6]),
    seed=st.integers(0, 2**16),
    sign=st.sampled_from([1.0, -1.0, 0.0, None]),
)
def test_extreme_physics_inside_the_limits_stays_finite(backend, scenario, dt, method, damping,
                                                        action_mode, reference, frame, big,
                                                        mass, gamma, u_sat, seed, sign):
    opts = dict(dt=dt, substeps=1, method=method, damping=damping, action_mode=action_mode,
                reference=reference, frame=frame, u_max=big, residual_scale=big, u_sat=u_sat,
                mass_range=mass, damping_range=mass, gamma=gamma, obs_theta=True,
                obs_u_ref=True, obs_time=True, effort_coef=1e6, collision_penalty=1e9,
                reward="quadratic", max_steps=8, backend=backend, obs_noise=100.0)
    if scenario == "coincident":
        env = formation_env.parallel_env(coincident_scenario(), init="fixed", collision_dist=0.0,
                                         **opts)
    else:
        env = formation_env.parallel_env(scenario, init="random", init_speed=1e3,
                                         init_noise=1e3, collision_dist=0.0, **opts)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    assert all(np.isfinite(o).all() for o in obs.values())
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow noise either
        for k in range(1, 9):
            shape = {a: env.action_space(a).shape for a in env.possible_agents}
            actions = {a: (np.full(s, sign) if sign is not None else rng.uniform(-1, 1, s))
                       for a, s in shape.items()}
            before = env.state().copy()
            obs, rew, term, trunc, infos = env.step(actions)
            finite_step(obs, rew)
            reasons = {formation_env.reason_name(info["reason"]) for info in infos.values()}
            assert len(reasons) == 1 and reasons <= set(REASONS)
            if reasons == {"non_finite"}:  # rolled back to the last finite state
                assert np.array_equal(env.state(), before)
            assert np.isfinite(env.state()).all()
            for info in infos.values():
                for key in ("V", "H", "dissipated", "damping_work", "effort", "u", "u_ref",
                            "lambda", "theta", "edge_errors"):
                    assert np.isfinite(info[key]).all(), (key, info[key])
            if not env.agents:
                event(f"ended: {reasons.pop()} at step {k}")
                break
        else:
            event("ran 8 steps")


# -------------------------------------------------------------------------------------------------
# 5. numba == numpy: summarize on any state, one transition from finite states
@functools.cache
def task_pair(scenario: str, **opts) -> tuple[FormationTask, FormationTask]:
    return tuple(FormationTask(EnvConfig.make(scenario, backend=b, **opts)) for b in BACKENDS)


WILD = st.one_of(
    st.floats(-10, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1.4e154, 1e6, 0.0, -0.0, 5e-324]),
)


def _same_bits_or_nan(a, b, what):
    """Equal values and NaN positions (0.0 == -0.0: the sign of a zero is not compared; the
    kernel adds a zero noise term where numpy does not, which turns -0.0 into 0.0)."""
    np.testing.assert_array_equal(a, b, err_msg=what)


@st.composite
def summary_case(draw):
    scenario = draw(st.sampled_from(["triangle", "paper_tetrahedron", "tetrahedron"]))
    opts = dict(frame=draw(st.sampled_from(["world", "local"])),
                reference=draw(st.sampled_from(["adaptive", "ida-pbc", "gradient"])),
                obs_theta=draw(st.booleans()), obs_time=draw(st.booleans()),
                obs_noise=draw(st.sampled_from([0.0, 0.5])),
                mass_range=draw(st.sampled_from([None, (0.5, 2.0)])))
    nb = draw(st.integers(1, 3))
    n = 3 if scenario == "triangle" else 4
    arrays = [draw(hnp.arrays(np.float64, (nb, n, 3), elements=WILD)) for _ in range(3)]
    return scenario, opts, nb, arrays, draw(st.integers(0, 2**16))


@fuzz(200)
@given(case=summary_case())
def test_summarize_numba_equals_numpy_on_any_state(case):
    scenario, opts, nb, (q, p, theta), seed = case
    out = []
    for task in task_pair(scenario, **opts):
        b = task.sample(np.random.default_rng(seed), nb)
        b.q[...], b.p[...], b.theta[...] = q, p, theta
        b.steps[...] = seed % (task.config.max_steps + 1)
        rng = np.random.default_rng(seed) if opts["obs_noise"] else None
        with np.errstate(all="ignore"):
            out.append(task.summarize(b, rng))
    nba, npy = out
    _same_bits_or_nan(nba.obs, npy.obs, "obs")
    _same_bits_or_nan(nba.err, npy.err, "err")
    # stats[:, 4] (minimum pair distance) differs where a pair difference is NaN: see
    # test_min_distance_of_a_nan_state_matches_numpy below
    x = np.stack([q, p, theta])
    pi, pj = np.triu_indices(q.shape[1], 1)
    with np.errstate(invalid="ignore"):
        zz = q[:, pi] - q[:, pj]
    nan_pair = np.isnan(zz).any(axis=(1, 2))
    ok4 = ~nan_pair
    np.testing.assert_array_equal(nba.stats[ok4, 4], npy.stats[ok4, 4])
    np.testing.assert_array_equal(nba.stats[:, 5:], npy.stats[:, 5:])
    # energies: summation order (rtol 1e-12) on moderate states; overflow order differs beyond
    moderate = (np.isfinite(x) & (np.abs(x) < 1e100)).all(axis=(0, 2, 3))
    s1, s2 = nba.stats[moderate], npy.stats[moderate]
    # (atol: below the smallest normal double, 2.2e-308, relative precision is lost to
    # gradual underflow: a momentum of 1e-156 has a subnormal kinetic energy)
    np.testing.assert_allclose(s1[:, :3], s2[:, :3], rtol=1e-12, atol=1e-300)
    # stats[:, 3] is H - kinetic on the numpy path: exact up to the kinetic energy's rounding
    # (see test_gravity_potential_matches_numpy_to_1e_12 below)
    tol = 1e-12 * (np.abs(s1[:, 0]) + np.abs(s1[:, 3])) + 1e-300
    assert np.all(np.abs(s1[:, 3] - s2[:, 3]) <= tol), (s1[:, 3], s2[:, 3])


@st.composite
def transition_case(draw):
    scenario = draw(st.sampled_from(["triangle", "paper_tetrahedron", "tetrahedron"]))
    opts = dict(frame=draw(st.sampled_from(["world", "local"])),
                reference=draw(st.sampled_from(["adaptive", "ida-pbc", "gradient"])),
                action_mode=draw(st.sampled_from(["force", "residual"])),
                damping=draw(st.sampled_from(["paper", "quadratic", "linear", "none"])),
                method=draw(st.sampled_from(["rk4", "euler", "rk5"])),
                u_sat=draw(st.sampled_from([None, 5.0])),
                dt=draw(st.sampled_from([0.05, 0.5])), substeps=draw(st.sampled_from([1, 3])),
                obs_theta=draw(st.booleans()), obs_u_ref=draw(st.booleans()),
                local_ratio=draw(st.sampled_from([0.0, 0.5])),
                effort_coef=draw(st.sampled_from([0.0, 0.1])),
                collision_dist=draw(st.sampled_from([0.2, 3.0])),
                max_steps=draw(st.sampled_from([1, 600])), init="fixed")  # q is drawn below
    nb = draw(st.integers(1, 3))
    n = 3 if scenario == "triangle" else 4
    fl = st.floats(-20, 20)
    q = draw(hnp.arrays(np.float64, (nb, n, 3), elements=fl))
    p = draw(hnp.arrays(np.float64, (nb, n, 3), elements=fl))
    theta = draw(hnp.arrays(np.float64, (nb, n, 3), elements=st.floats(-5, 5)))
    act = draw(hnp.arrays(np.float64, (nb, n, 3), elements=st.floats(-1, 1)))
    return scenario, opts, nb, (q, p, theta, act), draw(st.integers(0, 2**16))


@fuzz(100)
@given(case=transition_case())
def test_one_transition_numba_equals_numpy(case):
    scenario, opts, nb, (q, p, theta, act), seed = case
    res = []
    for task in task_pair(scenario, **opts):
        b = task.sample(np.random.default_rng(seed), nb)
        pl = task.agents.planar
        q2, p2 = q.copy(), p.copy()
        q2[:, pl, 2] = 0.0
        p2[:, pl, 2] = 0.0
        b.q[...], b.p[...], b.theta[...] = q2, p2, theta
        a = np.where(task.free_mask, act, 0.0)
        with np.errstate(all="ignore"):
            tr = task.transition(b, a)
        res.append((tr, b))
    (t1, b1), (t2, b2) = res
    for k in ("q", "p", "theta"):
        _same_bits_or_nan(getattr(b1, k), getattr(b2, k), k)
    np.testing.assert_allclose(b1.acc, b2.acc, rtol=1e-13, atol=1e-12)
    for k in ("rewards", "terminated", "truncated", "reason", "u", "lam", "u_ref"):
        _same_bits_or_nan(np.asarray(getattr(t1, k), float), np.asarray(getattr(t2, k), float), k)
    _same_bits_or_nan(t1.summary.obs, t2.summary.obs, "obs")
    _same_bits_or_nan(t1.summary.err, t2.summary.err, "err")
    np.testing.assert_array_equal(t1.summary.stats[:, 4:], t2.summary.stats[:, 4:])
    # the energies are summed in another order: last-bit differences, which for a subnormal
    # energy (below 2.2e-308 J; hypothesis found a kinetic energy of 3.7e-315 J) are large
    # relative ones
    np.testing.assert_allclose(t1.summary.stats[:, :3], t2.summary.stats[:, :3], rtol=1e-12,
                               atol=1e-300)
    assert np.isfinite(t1.summary.obs).all() and np.isfinite(t1.rewards).all()
    assert set(t1.reason.tolist()) <= set(range(len(REASONS)))


# -------------------------------------------------------------------------------------------------
# Defects found by the properties above, reproduced deterministically (fixed ones stay as
# regression tests; the xfail one is known and documented)
def test_min_distance_of_a_nan_state_matches_numpy():
    out = []
    for task in task_pair("triangle"):
        b = task.sample(np.random.default_rng(0), 1)
        b.q[0, 1, 0] = np.nan
        out.append(task.summarize(b).stats[0, 4])
    assert np.isnan(out[1])  # numpy
    assert np.isnan(out[0])  # numba


@pytest.mark.xfail(strict=True, reason="task.py _summarize_numpy computes the gravity potential "
                   "as hamiltonian(...) - kinetic: catastrophic cancellation when the kinetic "
                   "energy dominates (rel. error 2e-11 here); the kernel sums m g q directly")
def test_gravity_potential_matches_numpy_to_1e_12():
    out = []
    for task in task_pair("paper_tetrahedron"):
        b = task.sample(np.random.default_rng(0), 1)
        b.p[0, 3] = 1000.0  # free agent fast, just above the ground
        b.q[0, 3, 2] = 1e-3
        out.append(task.summarize(b).stats[0, 3])
    np.testing.assert_allclose(out[0], out[1], rtol=1e-12)


@pytest.mark.parametrize("name", ["dt", "u_sat", "init_noise", "mass_range"])
def test_huge_integer_option_is_a_value_error_naming_it(name):
    value = (1, 10**400) if name == "mass_range" else 10**400
    try:
        formation_env.parallel_env("triangle", **{name: value})
    except ValueError as exc:
        assert name in str(exc)
    except Exception as exc:  # the defect: another exception type
        raise AssertionError(f"{type(exc).__name__}: {exc}") from exc
    else:
        raise AssertionError("accepted")


@pytest.mark.parametrize("value", [{"lo": 1.0, "hi": 2.0}, {1.0, 2.0}], ids=["dict", "set"])
def test_unindexable_range_is_rejected_naming_the_option(value):
    try:
        formation_env.parallel_env("triangle", mass_range=value)
    except (TypeError, ValueError) as exc:
        assert "mass_range" in str(exc), f"{type(exc).__name__}: {exc}"
    except Exception as exc:
        raise AssertionError(f"{type(exc).__name__}: {exc}") from exc
    else:
        raise AssertionError("accepted")


def _torch_cases():
    if torch is None:
        return []
    return [
        pytest.param(lambda: torch.zeros(3, dtype=torch.bfloat16), id="bfloat16"),
        pytest.param(lambda: torch.zeros(3).to_sparse(), id="sparse"),
        pytest.param(lambda: [torch.tensor(0.1, requires_grad=True)] * 3, id="list-of-grad"),
    ]


@pytest.mark.parametrize("make", _torch_cases())
def test_unconvertible_torch_action_names_the_agent(make):
    env = par_env("numba", "clip")
    env.reset(seed=0)
    state = env.state().copy()
    try:
        env.step({**{a: np.zeros(N_FREE[a]) for a in AGENTS}, "free_0": make()})
    except (ValueError, TypeError) as exc:
        assert "free_0" in str(exc), f"{type(exc).__name__}: {exc}"
    except Exception as exc:
        raise AssertionError(f"{type(exc).__name__}: {exc}") from exc
    else:
        raise AssertionError("accepted")
    finally:
        assert np.array_equal(env.state(), state)


@pytest.mark.parametrize("kind", ["parallel", "vec"])
def test_clip_warning_points_at_the_callers_step(kind):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if kind == "parallel":
            env = formation_env.parallel_env("triangle")
            env.reset(seed=0)
            env.step({a: np.full(2, 2.0) for a in env.possible_agents})
        else:
            env = FormationVecEnv(2, "triangle", seed=0)
            env.reset()
            env.step(np.full((2, 6), 2.0))
    clip = [w for w in caught if issubclass(w.category, UserWarning)]
    assert len(clip) == 1
    assert clip[0].filename == __file__
