"""The ParallelEnv's per-agent packing of actions and its per-agent outputs, pinned bit for bit.

``FormationParallelEnv.step``/``reset`` are compared with a straightforward reference written
here (one agent at a time, from the task's own methods): observations, rewards, terminations,
truncations and infos, every key in order, every value with its type and bits. The error
messages of :func:`~formation_env.envs.parallel.pack_actions` are pinned for every kind of bad
input, among many valid agents given as arrays or as other containers.
"""

from __future__ import annotations

import re
import sys
import warnings

import numpy as np
import pytest
from gymnasium.utils import seeding

import formation_env
from formation_env.envs.parallel import pack_actions


# -------------------------------------------------------------------------------------------------
# the reference: one agent at a time
def ref_pack(actions, task) -> np.ndarray:
    out = np.zeros((1, task.n_agents, 3))
    for i, name in enumerate(task.names):
        a = np.asarray(actions[name])
        assert a.shape == (int(task.n_free[i]),)
        out[0, i, :a.shape[0]] = a
    return out


def ref_obs(env, summary) -> dict:
    task = env.task
    return {ag: summary.obs[0, int(off):int(off) + int(dim)]
            for ag, off, dim in zip(env.possible_agents, task.obs_off, task.obs_dims, strict=True)}


def ref_infos(env, summary, u, lam, u_ref, code) -> dict:
    task, b = env.task, env._batch
    edges = task.formation.edges
    energies = task.episode_energies(summary.stats[0].tolist(), b.acc[0].tolist())
    infos = {}
    for i, ag in enumerate(env.possible_agents):
        incident = np.flatnonzero((edges[:, 0] == i) | (edges[:, 1] == i))
        infos[ag] = {"edge_errors": summary.err[0, incident], "lambda": float(lam[0, i]),
                     "theta": b.theta[0, i].copy(), "u_ref": u_ref[0, i], "u": u[0, i],
                     **energies, "reason": code,
                     "n_clipped": env._n_clipped}
    return infos


def ref_reset(env, seed=None):
    if seed is not None:
        env.np_random, _ = seeding.np_random(seed)
        for i, agent in enumerate(env.possible_agents):
            env.action_space(agent).seed(seed + 7919 * (i + 1))
            env.observation_space(agent).seed(seed + 104729 * (i + 1))
    task = env.task
    env._batch = task.sample(env.np_random, 1)
    env.agents = list(env.possible_agents)
    env._n_clipped = 0
    summary = env._summary = task.reset_observation(env._batch, env.np_random)
    u_ref = task.reference_force(env._batch)
    zeros = np.zeros_like(u_ref)
    return ref_obs(env, summary), ref_infos(env, summary, zeros, zeros[..., 0], u_ref, 0)


def ref_step(env, actions):
    task = env.task
    a, clipped = env._check(ref_pack(actions, task))
    env._n_clipped += int(clipped[0])
    tr = task.transition(env._batch, a, env.np_random)
    env._summary = tr.summary
    terminated, truncated = bool(tr.terminated[0]), bool(tr.truncated[0])
    code = int(tr.reason[0])
    names = env.possible_agents
    rewards = {ag: float(tr.rewards[0, i]) for i, ag in enumerate(names)}
    out = (ref_obs(env, tr.summary), rewards, {ag: terminated for ag in names},
           {ag: truncated for ag in names},
           ref_infos(env, tr.summary, tr.u, tr.lam, tr.u_ref, code))
    if terminated or truncated:
        env.agents = []
    return out


def assert_same(x, y, where="out"):
    """Equal bit for bit, with the same types, dict keys in the same order."""
    assert type(x) is type(y), f"{where}: {type(x).__name__} != {type(y).__name__}"
    if isinstance(x, dict):
        assert list(x) == list(y), f"{where}: keys {list(x)} != {list(y)}"
        for k in x:
            assert_same(x[k], y[k], f"{where}[{k!r}]")
    elif isinstance(x, tuple | list):
        assert len(x) == len(y), where
        for k, (a, b) in enumerate(zip(x, y, strict=True)):
            assert_same(a, b, f"{where}[{k}]")
    elif isinstance(x, np.ndarray):
        assert x.dtype == y.dtype and x.shape == y.shape, f"{where}: {x.dtype}{x.shape} != " \
                                                          f"{y.dtype}{y.shape}"
        assert x.tobytes() == y.tobytes(), f"{where}: {x} != {y}"
    elif isinstance(x, float):
        assert np.float64(x).tobytes() == np.float64(y).tobytes(), f"{where}: {x!r} != {y!r}"
    else:
        assert x == y, f"{where}: {x!r} != {y!r}"


def assert_no_shared_arrays(infos):
    """Every agent has its own dict, and writing into one agent's arrays changes no other
    agent's entries."""
    names = list(infos)
    assert len({id(d) for d in infos.values()}) == len(names)
    for probe in {names[0], names[len(names) // 2], names[-1]}:
        before = {ag: {k: np.array(v, copy=True) if isinstance(v, np.ndarray) else v
                       for k, v in d.items()} for ag, d in infos.items()}
        for v in infos[probe].values():
            if isinstance(v, np.ndarray):
                v[...] = -12345.0
        infos[probe]["V"] = "changed"
        for ag in names:
            if ag != probe:
                assert_same(infos[ag], before[ag], f"infos[{ag!r}] after writing {probe!r}'s")


def mixed_actions(env, rng, scale=1.0):
    """Valid actions of many dtypes and layouts (a float32 action space, given any way)."""
    out = {}
    for k, ag in enumerate(env.possible_agents):
        n = env.action_space(ag).shape[0]
        x = rng.uniform(-scale, scale, n)
        kind = k % 9
        if kind == 0:
            out[ag] = x.astype(np.float32)
        elif kind == 1:
            out[ag] = x  # float64
        elif kind == 2:
            out[ag] = np.round(x).astype(np.int8)
        elif kind == 3:
            out[ag] = (x > 0).astype(np.uint8)
        elif kind == 4:
            out[ag] = np.round(x).astype(np.int64)
        elif kind == 5:
            out[ag] = x.astype(np.float16)
        elif kind == 6:
            out[ag] = x.astype(">f8")  # byte-swapped
        elif kind == 7:
            out[ag] = np.repeat(x, 2)[::2]  # strided view
        else:
            y = x.astype(np.float32)
            y[0] = -0.0
            y.flags.writeable = False
            out[ag] = y
    return out


def run_twins(scenario, plan, **options):
    """Step an env and a reference twin through ``plan`` (("reset", seed) or ("step", actions
    maker)); compare every output, and that writing into the infos changes nothing after."""
    env = formation_env.parallel_env(scenario, **options)
    twin = formation_env.parallel_env(scenario, **options)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    ends = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the one-time clipping warning, of both
        for what, arg in plan:
            if what == "reset":
                got, want = env.reset(seed=arg), ref_reset(twin, seed=arg)
            else:
                if not env.agents:
                    got, want = env.reset(), ref_reset(twin)
                    assert_same(got, want, "reset()")
                got, want = env.step(arg(env, rng_a)), ref_step(twin, arg(twin, rng_b))
                ends += not env.agents
            assert_same(got, want, what)
            assert env.agents == twin.agents
            assert np.array_equal(env.state(), twin.state())
            assert_no_shared_arrays(got[-1])
            if what == "reset" and arg is not None:
                ag = env.possible_agents[-1]
                assert np.array_equal(env.action_space(ag).sample(),
                                      twin.action_space(ag).sample())
    return ends


def test_random_100_residual_matches_the_reference():
    def uniform(e, rng):
        return {a: rng.uniform(-1, 1, e.action_space(a).shape).astype(np.float32)
                for a in e.possible_agents}

    def mixed(e, rng):
        return mixed_actions(e, rng, scale=1.3)  # some outside [-1, 1]: clipped, counted

    plan = [("reset", 0)] + [("step", uniform)] * 12 + [("reset", 5)] + [("step", mixed)] * 6
    plan += [("reset", None)] + [("step", uniform)] * 3
    ends = run_twins("random_100", plan, action_mode="residual")
    assert ends >= 1  # an episode ended (a collision), then the env was reset


def test_per_agent_rewards_match_the_reference():
    """A reward that differs between agents (a local term) goes through the agent-by-agent
    path, a shared one through the one-value path: the same dicts either way."""
    def uniform(e, rng):
        return {a: rng.uniform(-1, 1, e.action_space(a).shape).astype(np.float32)
                for a in e.possible_agents}

    plan = [("reset", 0)] + [("step", uniform)] * 4
    for options in ({"local_ratio": 0.5}, {"reward": "quadratic"}, {}):
        run_twins("random_100", plan, action_mode="residual", **options)


def test_reward_dict_keeps_every_bit():
    """One value for all keys only when every reward has the same bits (not for 0.0 and -0.0,
    which compare equal)."""
    env = formation_env.parallel_env("random_100")
    n = env.task.n_agents
    for r in (np.full(n, 0.25), np.zeros(n), np.linspace(0, 1, n)):
        assert_same(env._reward_dict(r), dict(zip(env.possible_agents, r.tolist(), strict=True)))
    r = np.zeros(n)
    r[7] = -0.0
    got = env._reward_dict(r)
    assert np.signbit(got[env.possible_agents[7]]) and not np.signbit(got[env.possible_agents[0]])


def test_step_dicts_are_new_every_step():
    """Writing into one step's dicts changes neither the next step's nor the env."""
    env = formation_env.parallel_env("random_100", action_mode="residual", max_steps=3)
    twin = formation_env.parallel_env("random_100", action_mode="residual", max_steps=3)
    zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    for e in (env, twin):
        e.reset(seed=4)
    kept = []  # every step's dicts alive, so that no id is reused
    for _ in range(3):
        out = env.step(zero)
        assert_same(out, twin.step(zero))
        kept.append(out)
        for d in out[1:]:
            assert all(d is not other for step in kept[:-1] for other in step[1:])
            for k in list(d)[:5]:
                d[k] = "changed"
            d["extra"] = None
    assert not env.agents  # the time limit: every truncation True, after the writes
    assert env.reset(seed=4)[1].keys() == set(env.possible_agents)


def test_paper_tetrahedron_matches_the_reference():
    def small(e, rng):
        return mixed_actions(e, rng, scale=0.3)

    def lists(e, rng):  # other containers: the per-agent path
        return {a: rng.uniform(-1.2, 1.2, e.action_space(a).shape).tolist()
                for a in e.possible_agents}

    plan = [("reset", 3)] + [("step", small)] * 9 + [("step", lists)] * 3
    plan += [("reset", 4)] + [("step", small)] * 2 + [("reset", None), ("step", lists)]
    ends = run_twins("paper_tetrahedron", plan, max_steps=10)
    assert ends >= 1  # the time limit, then the env was reset
    run_twins("paper_tetrahedron", [("reset", 0)] + [("step", small)] * 4, action_mode="residual",
              obs_theta=True, obs_u_ref=True, obs_time=True)


def test_infos_do_not_alias_the_env_state():
    """Writing into every array of the infos changes neither the state nor what follows."""
    env = formation_env.parallel_env("random_100", action_mode="residual")
    twin = formation_env.parallel_env("random_100", action_mode="residual")
    zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    _, infos = env.reset(seed=2)
    twin.reset(seed=2)
    for _ in range(4):
        for d in infos.values():
            for v in d.values():
                if isinstance(v, np.ndarray):
                    v[...] = np.nan
        assert np.array_equal(env.state(), twin.state())
        *_, infos = env.step(zero)
        assert_same(infos, twin.step(zero)[-1])


# -------------------------------------------------------------------------------------------------
# pack_actions: the same bits, the same errors
@pytest.fixture(scope="module")
def env100():
    env = formation_env.parallel_env("random_100", action_mode="residual")
    env.reset(seed=0)
    return env


def test_pack_actions_bits(env100):
    task = env100.task
    rng = np.random.default_rng(0)
    for scale in (0.5, 1.0, 3.0):
        acts = mixed_actions(env100, rng, scale)
        assert_same(pack_actions(acts, task), ref_pack(acts, task))
        backwards = dict(reversed(list(acts.items())))  # key order does not matter
        assert_same(pack_actions(backwards, task), ref_pack(acts, task))
        as_lists = {**acts, env100.possible_agents[7]: acts[env100.possible_agents[7]].tolist()}
        assert_same(pack_actions(as_lists, task), ref_pack(acts, task))
    for dtype in (np.float32, np.float64, ">f4", np.int8, np.uint8, np.float16):
        one_dtype = {a: rng.uniform(-3, 3, env100.action_space(a).shape).astype(dtype)
                     for a in env100.possible_agents}
        assert_same(pack_actions(one_dtype, task), ref_pack(one_dtype, task))
        strided = {**one_dtype, PLANAR: np.repeat(one_dtype[PLANAR], 3)[::3]}  # not contiguous
        assert not strided[PLANAR].flags.c_contiguous
        assert_same(pack_actions(strided, task), ref_pack(strided, task))
    big = {a: np.full(env100.action_space(a).shape, 2**62 + 1, np.int64)
           for a in env100.possible_agents}
    big[env100.possible_agents[-1]] = np.full(3, 2**64 - 1, np.uint64)
    assert_same(pack_actions(big, task), ref_pack(big, task))
    lng = {a: np.full(env100.action_space(a).shape, 1 / 3, np.longdouble)
           for a in env100.possible_agents}
    assert_same(pack_actions(lng, task), ref_pack(lng, task))
    tetra = formation_env.parallel_env("paper_tetrahedron")
    one = {"planar_0": np.array([1, -1]), "planar_1": [0.5, 0.25], "planar_2": (0, 0),
           "free_0": np.float32([0.1, 0.2, 0.3])}
    assert_same(pack_actions(one, tetra.task), ref_pack(one, tetra.task))


def _valid(env, container):
    acts = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    if container == "lists":  # the others given as lists: not the array-only path
        acts = {a: v.tolist() for a, v in acts.items()}
    return acts


PLANAR, FREE = "planar_40", "free_20"


def _bad_cases(names):
    other = "the agents are " + re.escape(str(list(names)))
    return {
        "shape_planar": ({PLANAR: np.zeros(3, np.float32)},
                         rf"^agent '{PLANAR}': action must have shape \(2,\) \(planar agent\), "
                         r"got shape \(3,\)$"),
        "shape_free": ({FREE: np.zeros(2)},
                       rf"^agent '{FREE}': action must have shape \(3,\) \(free agent\), "
                       r"got shape \(2,\)$"),
        "shape_2d": ({FREE: np.zeros((1, 3))},
                     rf"^agent '{FREE}': action must have shape \(3,\) \(free agent\), "
                     r"got shape \(1, 3\)$"),
        # its length is the agent's action size: only the number of dimensions tells
        "shape_len_matches": ({FREE: np.zeros((3, 1))},
                              rf"^agent '{FREE}': action must have shape \(3,\) \(free agent\), "
                              r"got shape \(3, 1\)$"),
        "zero_d_array": ({PLANAR: np.array(0.5)},
                         rf"^agent '{PLANAR}': action must have shape \(2,\) \(planar agent\), "
                         r"got shape \(\)$"),
        "shape_list": ({PLANAR: [0.0, 0.0, 0.0]},
                       rf"^agent '{PLANAR}': action must have shape \(2,\) \(planar agent\), "
                       r"got shape \(3,\)$"),
        "scalar": ({PLANAR: 0.5},
                   rf"^agent '{PLANAR}': action must have shape \(2,\) \(planar agent\), "
                   r"got shape \(\)$"),
        "ragged_list": ({FREE: [0.0, [1.0, 2.0], 0.0]},
                        rf"^agent '{FREE}': action must be a real numeric array of shape \(3,\), "
                        r"got list that numpy cannot convert \("),
        "bool": ({PLANAR: np.array([True, False])},
                 rf"^agent '{PLANAR}': action must be a real numeric array of shape \(2,\) in "
                 r"\[-1, 1\], got dtype bool$"),
        "bool_list": ({PLANAR: [True, False]},
                      rf"^agent '{PLANAR}': action must be a real numeric array of shape \(2,\) "
                      r"in \[-1, 1\], got dtype bool$"),
        "object": ({FREE: np.array([None, 0.0, 0.0], dtype=object)},
                   rf"^agent '{FREE}': action must be a real numeric array of shape \(3,\) in "
                   r"\[-1, 1\], got dtype object$"),
        "complex": ({FREE: np.zeros(3, complex)},
                    rf"^agent '{FREE}': action must be a real numeric array of shape \(3,\) in "
                    r"\[-1, 1\], got dtype complex128$"),
        "string": ({PLANAR: np.array(["a", "b"])},
                   rf"^agent '{PLANAR}': action must be a real numeric array of shape \(2,\) in "
                   r"\[-1, 1\], got dtype <U1$"),
        "masked": ({PLANAR: np.ma.masked_array([0.0, 0.0], mask=[False, True])},
                   rf"^agent '{PLANAR}': action has masked entries"),
        # two bad agents: the first in the agents' order is named, whatever the dict's order
        "two_bad": ({FREE: np.zeros(4), PLANAR: np.zeros(1)},
                    rf"^agent '{PLANAR}': action must have shape \(2,\) \(planar agent\), "
                    r"got shape \(1,\)$"),
        "missing": ({FREE: None},
                    rf"^missing action\(s\) for agent\(s\) \['{FREE}'\]; every agent must act$"),
        "unknown": ({"free_99": np.zeros(3)}, rf"^unknown agent\(s\) \['free_99'\]; {other}$"),
        "unknown_and_missing": ({PLANAR: None, "bogus": np.zeros(2)},
                                rf"^unknown agent\(s\) \['bogus'\]; {other}$"),
    }


@pytest.mark.parametrize("container", ["arrays", "lists"])
@pytest.mark.parametrize("case", sorted(_bad_cases(["x"])))
def test_pack_actions_errors(env100, container, case):
    actions, match = _bad_cases(env100.possible_agents)[case]
    acts = _valid(env100, container)
    for k, v in actions.items():
        if v is None:
            del acts[k]
        else:
            acts[k] = v
    if case == "two_bad":  # FREE inserted before PLANAR
        acts = {FREE: acts.pop(FREE), **acts}
    with pytest.raises(ValueError, match=match):
        pack_actions(acts, env100.task)
    env = formation_env.parallel_env("random_100", action_mode="residual")
    env.reset(seed=1)
    before = env.state().copy()
    with pytest.raises(ValueError, match=match):
        env.step(acts)
    assert np.array_equal(env.state(), before) and env.agents  # nothing changed
    assert_same(env.step(_valid(env, container))[1:4],
                ref_step(_ref_env(), _valid(env, container))[1:4])


def _ref_env():
    twin = formation_env.parallel_env("random_100", action_mode="residual")
    ref_reset(twin, seed=1)
    return twin


@pytest.mark.parametrize("bad", [[np.zeros(2)], np.zeros((100, 3)), None, ("planar_0",)])
def test_pack_actions_not_a_dict(env100, bad):
    with pytest.raises(ValueError, match=rf"^actions must be a dict \{{agent: array\}}, got "
                                         rf"{type(bad).__name__}$"):
        pack_actions(bad, env100.task)


# ------------------------------------------------------------------------------------------
# the agents' spaces are seeded lazily: the same streams as seeding at once
@pytest.mark.parametrize("seed", [0, 1, 12345, 2**40])
def test_lazy_seed_box_has_the_streams_of_an_eager_box(seed):
    import copy
    import pickle

    from gymnasium import spaces

    from formation_env.envs.parallel import LazySeedBox

    lazy, eager = LazySeedBox(-1, 1, (3,), np.float32), spaces.Box(-1, 1, (3,), np.float32)
    assert lazy.seed(seed) == eager.seed(seed) == seed
    np.testing.assert_array_equal([lazy.sample() for _ in range(4)],
                                  [eager.sample() for _ in range(4)])
    # re-seeding before any use: the last seed counts
    lazy.seed(seed), eager.seed(seed), lazy.seed(seed + 1), eager.seed(seed + 1)
    np.testing.assert_array_equal(lazy.sample(), eager.sample())
    # copies carry the pending seed, or the generator once it is in use
    lazy.seed(seed), eager.seed(seed)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(lazy)).sample(),
                                  copy.deepcopy(eager).sample())
    assert lazy == eager and isinstance(lazy, spaces.Box)


@pytest.mark.parametrize("bad", [-1, 1.5, "x"])
def test_lazy_seed_box_rejects_what_box_rejects(bad):
    from gymnasium import spaces

    from formation_env.envs.parallel import LazySeedBox

    errors = []
    for cls in (LazySeedBox, spaces.Box):
        with pytest.raises(Exception) as info:
            cls(-1, 1, (3,), np.float32).seed(bad)
        errors.append((type(info.value), str(info.value)))
    assert errors[0] == errors[1]


def test_seeded_reset_seeds_every_agent_space_as_before():
    """After ``reset(seed=s)`` agent i's action space samples the stream of seed
    s + 7919 (i + 1), its observation space that of s + 104729 (i + 1)."""
    from gymnasium import spaces

    env = formation_env.parallel_env("random_20", action_mode="residual")
    for s in (3, 4):
        env.reset(seed=s)
        for i, ag in enumerate(env.possible_agents):
            for space, k in ((env.action_space(ag), 7919), (env.observation_space(ag), 104729)):
                ref = spaces.Box(space.low, space.high, space.shape, space.dtype)
                ref.seed(s + k * (i + 1))
                np.testing.assert_array_equal(space.sample(), ref.sample())


@pytest.mark.skipif(sys.implementation.name != "cpython", reason="CPython's split-table dicts")
def test_info_dicts_share_one_key_table():
    """The per-agent info dicts are copies of one split-table template: plain dicts with the
    documented keys in order, each smaller than an ordinary dict of the same items."""
    env = formation_env.parallel_env("random_30", action_mode="residual")
    _, infos = env.reset(seed=0)
    zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    for out in (infos, env.step(zero)[4]):
        for info in out.values():
            assert type(info) is dict
            assert list(info) == ["edge_errors", "lambda", "theta", "u_ref", "u", "V", "H",
                                  "dissipated", "damping_work", "effort", "reason",
                                  "n_clipped"]
            assert sys.getsizeof(info) < sys.getsizeof(dict(info))
