"""The compiled control period (formation_env.compiled.period) equals the numpy path bit for bit.

On the numba backend a control period is one compiled call that also judges the step and scores
the default reward; the numpy backend computes the same step by step. Observations, rewards,
terminations, reasons and states must agree exactly (the energies in the infos are summed in
another order: last-bit differences).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_soa import assert_same_bits

import formation_env
from formation_env import compiled

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba not installed")


@pytest.mark.parametrize("n", [*range(1, 20), 31, 32, 33, 64, 100, 127, 128])
def test_block_sum_has_numpy_bits(n):
    from formation_env.compiled import block_sum

    rng = np.random.default_rng(n)
    for _ in range(20):
        x = rng.standard_normal((3, n)) * 10.0 ** rng.uniform(-8, 8, (3, n))
        ref = np.add.reduce(x, axis=-1)
        got = np.array([0.0 + block_sum(np.ascontiguousarray(row), n) for row in x])
        np.testing.assert_array_equal(got, ref)


# (scenario, options): formations with fewer and more than 8 edges (numpy's plain and blocked
# sums), the default reward (scored in the compiled call) and the others (scored by numpy)
CASES = [
    ("triangle", {}),
    ("paper_tetrahedron", {"action_mode": "residual"}),
    ("hexagon", {"action_mode": "residual", "frame": "local", "obs_noise": 0.01}),
    ("octahedron", {"u_sat": 20.0, "actuator_tau": 0.1, "obs_u_ref": True, "obs_time": True}),
    ("tetrahedron", {"action_mode": "residual", "act_delay": 1, "obs_delay": 1, "dropout": 0.2,
                     "mass_range": (0.8, 1.2), "damping_range": (0.5, 2.0)}),
    ("tetrahedron", {"effort_coef": 0.2, "local_ratio": 0.5}),
    ("square", {"reward": "quadratic", "method": "euler", "reference": "ida-pbc"}),
    ("hexagon", {"action_mode": "residual", "method": "rk5", "substeps": 2, "frame": "local"}),
    ("paper_tetrahedron", {"action_mode": "residual", "method": "rk4", "substeps": 5}),
    ("triangle", {"u_max": 1e6, "max_steps": 30}),  # drives agents into collisions / blow-ups
]


def _rollout(scenario, options, backend, n_steps=60):
    env = formation_env.parallel_env(scenario, backend=backend, **options)
    rng = np.random.default_rng(7)
    out = []
    obs, _ = env.reset(seed=3)
    episode = 0
    for _ in range(n_steps):
        act = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
               for a in env.agents}
        obs, rew, term, trunc, infos = env.step(act)
        out.append((np.concatenate(list(obs.values())), np.array(list(rew.values())),
                    list(term.values()), list(trunc.values()), infos[env.possible_agents[0]],
                    env.state()))
        if not env.agents:
            episode += 1
            obs, _ = env.reset(seed=3 + episode)
    return env, out


@pytest.mark.parametrize(("scenario", "options"), CASES,
                         ids=[f"{s}-{'-'.join(o) or 'default'}" for s, o in CASES])
def test_compiled_period_equals_numpy_path(scenario, options):
    env, fast = _rollout(scenario, options, "numba")
    assert env.task.fused == (options.get("reference_input", "true") == "true")
    _, slow = _rollout(scenario, options, "numpy")
    reasons = set()
    for (o1, r1, te1, tu1, i1, s1), (o2, r2, te2, tu2, i2, s2) in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        assert (te1, tu1) == (te2, tu2)
        assert type(i1["reason"]) is int and i1["reason"] == i2["reason"]
        reasons.add(i1["reason"])
        np.testing.assert_array_equal(s1, s2)
        for k in ("edge_errors", "lambda", "theta", "u_ref", "u"):
            np.testing.assert_array_equal(i1[k], i2[k], err_msg=k)
        for k in ("V", "H", "dissipated", "damping_work", "effort"):
            assert i1[k] == pytest.approx(i2[k], rel=1e-12, abs=1e-12), k
    if options.get("u_max") == 1e6:
        assert reasons - {0}, "the hard case should end episodes"


@pytest.mark.parametrize("scenario", ["triangle", "octahedron", "random_12", "random_40"])
def test_scored_rewards_are_the_reward_function(scenario):
    """The rewards scored inside the compiled period are :meth:`FormationTask.rewards` of the
    period's summary (formations of 3 to 90 edges: numpy's plain and blocked sums)."""
    from formation_env.envs.task import EnvConfig, FormationTask

    task = FormationTask(EnvConfig.make(scenario, backend="numba", action_mode="residual"))
    assert task.period.kernel.scored
    rng = np.random.default_rng(1)
    b = task.sample(rng, 5)
    for _ in range(10):
        a = np.where(task.free_mask, rng.uniform(-1, 1, (5, task.n_agents, 3)), 0.0)
        tr = task.transition(b, a)
        ok = ~tr.terminated
        np.testing.assert_array_equal(tr.rewards[ok], task.rewards(tr.summary, a)[ok])


def test_compiled_period_puts_a_blown_up_episode_back():
    """A batch where one episode's state stops being finite: it is put back and terminated as
    non_finite, the other goes on; both backends agree."""
    from formation_env.envs.task import EnvConfig, FormationTask

    res = []
    for backend in ("numba", "numpy"):
        task = FormationTask(EnvConfig.make("triangle", backend=backend))
        b = task.sample(np.random.default_rng(0), 2)
        b.p[1, 0, 0] = 5e5  # quadratic damping: the integrator overshoots beyond STATE_LIMIT
        q0 = b.q.copy()
        with np.errstate(all="ignore"):
            tr = task.transition(b, np.zeros((2, task.n_agents, 3)))
        assert tr.reason.tolist()[1] == 2 and bool(tr.terminated[1])
        np.testing.assert_array_equal(b.q[1], q0[1])
        assert np.isfinite(tr.summary.obs).all()
        res.append((tr, b))
    (t1, b1), (t2, b2) = res
    for k in ("rewards", "terminated", "truncated", "reason", "u", "lam", "u_ref"):
        np.testing.assert_array_equal(getattr(t1, k), getattr(t2, k), err_msg=k)
    np.testing.assert_array_equal(t1.summary.obs, t2.summary.obs)
    np.testing.assert_array_equal(b1.q, b2.q)
    np.testing.assert_array_equal(b1.p, b2.p)
    np.testing.assert_array_equal(b1.steps, b2.steps)


def test_row_mean_has_numpys_bits():
    from formation_env.compiled import PAIRWISE_BLOCK, mean_rows, row_mean

    rng = np.random.default_rng(3)
    for k in (1, 2, 3, 4, 7, 8, 9, 15, 16, 17, 63, 100, PAIRWISE_BLOCK):
        x = rng.standard_normal((41, k)) * 10.0 ** rng.integers(-3, 4, (41, k))
        x[0] = -0.0
        x[1, 0] = np.nan
        x[2, -1] = np.inf
        x[3, :] = -np.inf if k == 1 else [np.inf, -np.inf] + [0.0] * (k - 2)
        with np.errstate(invalid="ignore"):  # inf - inf
            want = x.mean(axis=1)
        assert_same_bits(row_mean(x), want)
        assert_same_bits(mean_rows(x), want)
    wide = rng.standard_normal((5, PAIRWISE_BLOCK + 1))
    assert_same_bits(mean_rows(wide), wide.mean(axis=1))  # numpy's own path


def test_unpack_columns_is_the_fancy_index():
    from formation_env.compiled import unpack_columns

    rng = np.random.default_rng(0)
    agent = np.array([0, 0, 1, 1, 2, 2, 2, 4])
    axis = np.array([0, 1, 0, 1, 0, 1, 2, 1])
    for dtype in (np.float32, np.float64):
        a = rng.uniform(-2, 2, (37, agent.size)).astype(dtype)
        a[0, 0], a[1, 1] = -0.0, np.nan
        want = np.zeros((37, 5, 3))
        want[:, agent, axis] = a
        got = unpack_columns(a, 3 * agent + axis, 5)
        assert got.shape == want.shape and got.dtype == want.dtype
        assert_same_bits(got, want)



def test_plans_name_the_kernels_arguments():
    """PeriodPlan's fields are control_period's arguments after ``rewards`` (and rollout_periods'
    after ``r_min``), LoopPack's integrate's after ``inv_tau``, ObsPack's observe_batch's after
    ``rot``: ``*plan`` passes each by its name's position."""
    import inspect

    from formation_env.compiled.loop import LoopPack
    from formation_env.compiled.observe import ObsPack

    def after(fn, name):
        params = list(inspect.signature(getattr(fn, "py_func", fn)).parameters)
        return tuple(params[params.index(name) + 1:])

    assert compiled.PeriodPlan._fields == after(compiled.control_period, "rewards")
    assert compiled.PeriodPlan._fields == after(compiled.rollout_periods, "r_min")
    assert LoopPack._fields == after(compiled.integrate, "inv_tau")
    assert ObsPack._fields == after(compiled.observe_batch, "rot")
