"""Batched simulation: the VecEnv equals B single envs, SB3 accepts it, large formations step."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
from formation_env import compiled
from formation_env.core import graph
from formation_env.envs.gym_env import FormationGymEnv
from formation_env.envs.vector import FormationVecEnv

CASES = [
    dict(scenario="tetrahedron", max_steps=25),
    dict(scenario="tetrahedron", max_steps=25, obs_noise=0.05, frame="local",
         action_mode="residual", obs_theta=True, obs_u_ref=True, obs_time=True),
    dict(scenario="paper_tetrahedron", max_steps=25, action_mode="residual", u_sat=30.0),
]


@pytest.mark.parametrize("case", CASES, ids=["force", "residual-local-noise", "saturated"])
def test_vec_env_equals_single_envs(case):
    """Row b of the batch is a single env reset with seed + b, through auto-resets, bit for bit."""
    kw = dict(case)
    sc = kw.pop("scenario")
    B, seed = 5, 11
    venv = FormationVecEnv(B, sc, seed=seed, **kw)
    singles = [FormationGymEnv(sc, **kw) for _ in range(B)]
    ov = venv.reset()
    os_ = [e.reset(seed=seed + b)[0] for b, e in enumerate(singles)]
    np.testing.assert_array_equal(ov, np.stack(os_))
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(60):
        a = rng.uniform(-1, 1, (B, venv.action_space.shape[0])).astype(np.float32)
        ov, rv, dv, iv = venv.step(a)
        for b, e in enumerate(singles):
            o, r, te, tr, info = e.step(a[b])
            assert dv[b] == (te or tr)
            if te or tr:
                n_done += 1
                np.testing.assert_array_equal(iv[b]["terminal_observation"], o)
                assert iv[b]["TimeLimit.truncated"] == (tr and not te)
                o, _ = e.reset()
            np.testing.assert_array_equal(ov[b], o)
            assert rv[b] == np.float32(r)
    assert n_done >= B  # auto-reset was exercised


def test_shared_view_rows_are_padded_agent_observations():
    venv = FormationVecEnv(3, "tetrahedron", view="shared", seed=0)
    single = formation_env.parallel_env("tetrahedron")
    obs = venv.reset()
    task = single.task
    n = task.n_agents
    width = 3 + int(max(task.obs_dims - task.n_free))
    assert obs.shape == (3 * n, width + n)
    for b in range(3):
        o, _ = single.reset(seed=b)
        for i, ag in enumerate(single.possible_agents):
            row, nf, d = obs[b * n + i], int(task.n_free[i]), o[ag].size
            np.testing.assert_array_equal(row[:nf], o[ag][:nf])  # velocity
            assert not row[nf:3].any()  # a planar agent's v_z slot
            np.testing.assert_array_equal(row[3:3 + d - nf], o[ag][nf:])  # aligned blocks
            assert not row[3 + d - nf:width].any()
            assert row[width + i] == 1.0 and row[width:].sum() == 1.0
    o, r, d, info = venv.step(np.zeros((3 * n, 3), np.float32))
    assert r.shape == d.shape == (3 * n,)


def test_vec_env_bad_actions():
    venv = FormationVecEnv(2, "paper_tetrahedron", seed=0)
    venv.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 9\)"):
        venv.step(np.zeros((2, 8)))
    a = np.zeros((2, 9))
    a[1, 8] = np.nan
    with pytest.raises(ValueError, match="env 1, agent 'free_0': action must be finite"):
        venv.step(a)


def test_sb3_ppo_runs_on_vec_env():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env  # noqa: F401 - import works

    venv = FormationVecEnv(4, "tetrahedron", seed=0, max_steps=50)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, verbose=0)
    model.learn(256)
    assert model.num_timesteps >= 256


def test_sb3_seed_gives_identical_rollouts():
    venv_a = FormationVecEnv(3, "tetrahedron")
    venv_b = FormationVecEnv(3, "tetrahedron")
    venv_a.seed(5)
    venv_b.seed(5)
    np.testing.assert_array_equal(venv_a.reset(), venv_b.reset())
    venv_b.seed(6)
    assert not np.array_equal(venv_a.reset(), venv_b.reset())


@pytest.mark.skipif(not compiled.available(), reason="numba not installed")
@pytest.mark.parametrize("case", CASES[:2], ids=["force", "residual-local-noise"])
def test_numba_and_numpy_backends_agree(case):
    kw = dict(case)
    sc = kw.pop("scenario")
    envs = [formation_env.parallel_env(sc, backend=bk, **kw) for bk in ("numba", "numpy")]
    rng = np.random.default_rng(1)
    acts = [{a: rng.uniform(-1, 1, envs[0].action_space(a).shape) for a in envs[0].possible_agents}
            for _ in range(25)]
    traces = []
    for env in envs:
        env.reset(seed=3)
        tr = []
        for a in acts:
            if not env.agents:
                break
            o, r, te, tu, info = env.step(a)
            tr.append((np.concatenate(list(o.values())), env.state(), info["free_0"]["V"]))
        traces.append(tr)
    assert len(traces[0]) == len(traces[1])
    for (o1, s1, v1), (o2, s2, v2) in zip(*traces, strict=True):
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(s1, s2)
        assert v1 == pytest.approx(v2, rel=1e-12)


def _full_row_rank_sparse(R: np.ndarray) -> bool:
    """Rank test for a large, sparse rigidity matrix: R R^T (E x E) is positive definite.

    A sparse LU of R R^T has no (relatively) zero pivot iff R has full row rank; this costs a
    fraction of a second where a dense SVD of a 2330 x 2333 matrix costs a minute.
    """
    import scipy.sparse as sps
    from scipy.sparse.linalg import splu

    Rs = sps.csr_matrix(R)
    lu = splu((Rs @ Rs.T).tocsc())
    piv = np.abs(lu.U.diagonal())
    return bool(piv.min() > 1e-12 * piv.max())


def test_thousand_agent_formation_steps():
    """A 1000-agent random rigid formation: minimally rigid, and it steps with finite numbers."""
    env = formation_env.parallel_env("random_1000", action_mode="residual")
    sc = env.task.scenario
    a = sc.agents
    n_trivial = graph.n_trivial_motions(sc.q_star, a.planar)
    assert sc.formation.n_edges == int(a.n_free.sum()) - n_trivial  # minimal edge count
    R = graph.rigidity_matrix(sc.q_star, sc.formation.edges, a.planar)
    assert _full_row_rank_sparse(R)  # rank = |E| = sum n_i - T: infinitesimally rigid
    obs, _ = env.reset(seed=0)
    zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
    err0 = None
    for _ in range(5):
        obs, rew, term, trunc, info = env.step(zero)
        assert all(np.isfinite(o).all() for o in obs.values())
        err = np.abs(env.task.edge_errors(env._batch)).max()
        err0 = err if err0 is None else err0
    assert not any(term.values())
    assert np.all(env.positions[sc.agents.planar, 2] == 0.0)
    assert err <= err0  # the reference controller reduces the largest error


@pytest.mark.skipif(not compiled.available(), reason="numba not installed")
@pytest.mark.parametrize("name", ["adaptive", "ida-pbc", "gradient"])
@pytest.mark.parametrize("apply", [True, False])
def test_kernel_matches_numpy_with_yaw_batch_parameters_and_saturation(name, apply):
    """The compiled integrator equals the numpy one with every option of the envs switched on."""
    from types import SimpleNamespace

    from formation_env.core import make_controller, paper_tetrahedron
    from formation_env.core.integrate import State, step

    sc = paper_tetrahedron("quadratic")
    a = sc.agents
    rng = np.random.default_rng(0)
    B = 3
    m = a.m * rng.uniform(0.8, 1.2, (B, 4))
    c = a.c * rng.uniform(0.5, 2.0, (B, 4, 3))
    yaw = rng.uniform(-3, 3, (B, 4))
    plant = SimpleNamespace(m=m, c=c, planar=a.planar, g=a.g, R_d=a.R_d, damping=a.damping,
                            free_mask=a.free_mask)
    ctrl = make_controller(name, sc.formation, a)
    q = np.broadcast_to(sc.q0, (B, 4, 3)).copy()
    p = np.broadcast_to(sc.p0, (B, 4, 3)).copy()
    uext = rng.normal(size=(B, 4, 3)) * 5.0
    uext[:, a.planar, 2] = 0.0
    st = State(q.copy(), p.copy(), np.zeros((B, 4, 3)), np.zeros((B, 3)))
    info0 = None
    for _ in range(20):
        st, info = step(st, 1e-2, plant, ctrl, uext, 30.0, "rk4", yaw=yaw, apply_controller=apply)
        info0 = info0 or info
    loop = compiled.CompiledLoop(a, sc.formation, ctrl, u_sat=30.0)
    q2, p2, th2, acc2 = q.copy(), p.copy(), np.zeros((B, 4, 3)), np.zeros((B, 3))
    u, lam, ur = loop.advance(q2, p2, th2, acc2, 20, 1e-2, "rk4", uext, m=m, c=c, yaw=yaw,
                              apply_controller=apply)
    np.testing.assert_array_equal(st.q, q2)
    np.testing.assert_array_equal(st.p, p2)
    np.testing.assert_array_equal(st.theta, th2)
    np.testing.assert_allclose(st.acc, acc2, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(info0.u, u)
    np.testing.assert_array_equal(info0.u_ref, ur)
    np.testing.assert_array_equal(info0.lam, lam)


@pytest.mark.skipif(not compiled.available(), reason="numba not installed")
def test_threaded_large_batch_equals_one_thread(monkeypatch):
    """Batches >= STEP_PARALLEL_MIN_BATCH are split over threads; the numbers do not change."""
    B = compiled.STEP_PARALLEL_MIN_BATCH + 17
    out = []
    for threads in ("1", "2"):
        monkeypatch.setenv("FORMATION_ENV_THREADS", threads)
        venv = FormationVecEnv(B, "tetrahedron", seed=3, action_mode="residual", max_steps=8)
        obs = [venv.reset()]
        rng = np.random.default_rng(0)
        for _ in range(10):
            o, r, d, _ = venv.step(rng.uniform(-1, 1, (B, 9)).astype(np.float32))
            obs += [o, r, d]
        out.append(obs)
    for a, b in zip(*out, strict=True):
        np.testing.assert_array_equal(a, b)
