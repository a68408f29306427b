"""Behaviour of the envs, stated as physics: the residual mode is the paper's continuous-time
closed loop, frames, the planar constraint and its force, episode ends, noise, saturation, and
property tests over random actions, seeds and initial conditions."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import formation_env
from formation_env.core import make_scenario, simulate

PLANAR = np.array([True, True, True, False])


def zero_actions(env):
    return {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}


def random_actions(env, rng, scale=1.0):
    return {a: (scale * rng.uniform(-1, 1, env.action_space(a).shape)).astype(np.float32)
            for a in env.possible_agents}


def all_edge_errors(env) -> np.ndarray:
    """||z_k|| - d_k for every edge (E,), from the positions."""
    f = env.task.formation
    q = env.positions
    z = q[f.edges[:, 0]] - q[f.edges[:, 1]]
    return np.linalg.norm(z, axis=-1) - f.d


def zero_residual_run(n_steps=600, seed=3, **opts):
    """Positions (n+1, N, 3), momenta, estimates and edge errors (n+1, E) of a zero residual run."""
    env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual",
                                     max_steps=n_steps, **opts)
    env.reset(seed=seed)
    zero = zero_actions(env)
    q, p, th, err = [env.positions], [env.momenta], [], [all_edge_errors(env)]
    th.append(env.state()[24:].reshape(4, 3))
    while env.agents:
        env.step(zero)
        q.append(env.positions)
        p.append(env.momenta)
        th.append(env.state()[24:].reshape(4, 3))
        err.append(all_edge_errors(env))
    return np.array(q), np.array(p), np.array(th), np.array(err), env


# -------------------------------------------------------------------------------------------------
# residual mode = the continuous-time controller of the core
@pytest.mark.parametrize("reference", ["adaptive", "ida-pbc"])
def test_zero_residual_reproduces_core_simulate(reference):
    """Zero residual is the reference controller evaluated inside every RK4 stage: the same
    numbers as ``core.simulate`` at h = dt / substeps, recorded every control period."""
    q, p, th, _, env = zero_residual_run(reference=reference)
    cfg = env.config
    scenario = make_scenario("paper_tetrahedron", damping=cfg.damping or "quadratic")
    traj = simulate(scenario, reference, t_final=600 * cfg.dt, dt=cfg.dt / cfg.substeps,
                    record_dt=cfg.dt)
    assert traj.q.shape == q.shape == (601, 4, 3)
    assert np.abs(traj.q - q).max() <= 1e-9
    assert np.abs(traj.p - p).max() <= 1e-9
    if reference == "adaptive":
        assert np.abs(traj.theta - th).max() <= 1e-9


@functools.cache
def _fine_adaptive():
    return simulate(make_scenario("paper_tetrahedron", damping="quadratic"), "adaptive",
                    t_final=30.0, record_dt=0.05)  # default dt = 5e-5


def test_default_env_is_close_to_continuous_time_reference():
    """The default control period dt = 0.05 s with the default RK4 substeps stays within 1 mm of
    the h = 50 us solution over 30 s (measured: 2.6e-7 m with 10 substeps, 5.5e-6 m with 5)."""
    q, _, _, _, env = zero_residual_run(reference="adaptive")
    assert env.config.dt == 0.05
    assert env.task.scenario.agents.damping == "quadratic"
    fine = _fine_adaptive()
    assert fine.q.shape == q.shape
    err = np.abs(fine.q - q).max()
    assert err <= 1e-3, err
    assert np.abs(fine.dist_err[-1]).max() < 1e-6  # and both have reached the formation


# -------------------------------------------------------------------------------------------------
# frames
@pytest.mark.parametrize("damping", ["quadratic", "linear", "paper"])
def test_world_and_local_frames_agree_for_ida_pbc(damping):
    """IDA-PBC cancels the damping exactly, so the closed loop p' = -R_d v - grad H_s is invariant
    under each agent's yaw (R_d = r I): the same distance errors in both frames."""
    *_, ew, _ = zero_residual_run(reference="ida-pbc", damping=damping)
    *_, el, env = zero_residual_run(reference="ida-pbc", damping=damping, frame="local")
    assert np.abs(env.yaw).min() > 0.1  # the frames really are turned
    assert np.abs(ew - el).max() <= 1e-10
    assert np.abs(el[-1]).max() < 1e-5


@pytest.mark.parametrize("gamma", [1.0, 1e-6])
def test_adaptive_frame_dependence(gamma):
    """The adaptive estimate is diagonal per body axis (theta_j' = -gamma xi_j v_j^2 with the
    body-frame v), so with random yaw even linear damping (R = c I, frame-invariant itself) gives a
    different transient in the local frame; the difference is the adaptation's alone (it scales
    with gamma). With axis-wise models (quadratic) the plant's damping itself acts along the body
    axes and is not cancelled by the estimate, so the frames differ at any gamma. Both converge."""
    *_, ew, _ = zero_residual_run(reference="adaptive", damping="linear", gamma=gamma)
    *_, el, _ = zero_residual_run(reference="adaptive", damping="linear", gamma=gamma,
                                  frame="local")
    diff = np.abs(ew - el).max()
    if gamma == 1.0:
        assert diff > 1e-2
        *_, eqw, _ = zero_residual_run(reference="adaptive", damping="quadratic", gamma=1e-6)
        *_, eql, _ = zero_residual_run(reference="adaptive", damping="quadratic", gamma=1e-6,
                                       frame="local")
        assert np.abs(eqw - eql).max() > 1e-2
        assert max(np.abs(eqw[-1]).max(), np.abs(eql[-1]).max()) < 1e-5
    else:
        assert 1e-9 < diff < 1e-4
    assert max(np.abs(ew[-1]).max(), np.abs(el[-1]).max()) < 1e-6


# -------------------------------------------------------------------------------------------------
# the planar constraint and its force
@pytest.mark.parametrize("method", ["rk4", "euler", "rk5"])
@pytest.mark.parametrize("frame", ["world", "local"])
@pytest.mark.parametrize("mode", ["force", "residual"])
def test_planar_agents_stay_exactly_in_the_plane(mode, frame, method):
    for backend, n in (("numba", 150), ("numpy", 8)):
        env = formation_env.parallel_env("tetrahedron", action_mode=mode, frame=frame,
                                         method=method, backend=backend, damping="linear",
                                         obs_noise=0.01, max_steps=n)
        rng = np.random.default_rng(1)
        env.reset(seed=2)
        while env.agents:
            env.step(random_actions(env, rng))
            assert np.all(env.positions[PLANAR, 2] == 0.0)
            assert np.all(env.momenta[PLANAR, 2] == 0.0)
            assert np.all(env.state()[2:9:3] == 0.0)  # q_z of the planar agents in state()


@pytest.mark.parametrize("frame", ["world", "local"])
@pytest.mark.parametrize("mode", ["force", "residual"])
def test_lambda_is_minus_the_other_z_forces(mode, frame):
    """lambda_i = -(u_i,z - m_i g_i,z - (R_i v_i)_z) and v_z = 0, g = 0 in the plane: lambda = -u_z
    on planar agents; 0 on free agents."""
    env = formation_env.parallel_env("tetrahedron", action_mode=mode, frame=frame, max_steps=60)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    seen = 0.0
    while env.agents:
        *_, infos = env.step(random_actions(env, rng, scale=0.5))
        for i, a in enumerate(env.possible_agents):
            lam, u = infos[a]["lambda"], infos[a]["u"]
            if PLANAR[i]:
                assert lam == -u[2]
                seen = max(seen, abs(lam))
            else:
                assert lam == 0.0
    if mode == "residual":
        assert seen > 1.0  # the reference pushes planar agents towards the free one: a real force
    else:
        assert seen == 0.0  # force mode actuates only the free coordinates


# -------------------------------------------------------------------------------------------------
# episode ends
def test_collision_terminates_with_penalty_and_reason():
    env = formation_env.FormationGymEnv("paper_tetrahedron", reward="quadratic")
    env.reset(seed=0)
    par = env.par
    for _ in range(200):
        q = par.positions
        d = (q[1, :2] - q[0, :2]) / np.linalg.norm(q[1, :2] - q[0, :2])
        a = np.zeros(9, np.float32)
        a[0:2], a[2:4] = d, -d  # planar_0 towards planar_1 and back
        obs, r, term, trunc, info = env.step(a)
        if term or trunc:
            break
    assert term and not trunc and formation_env.reason_name(info["reason"]) == "collision"
    q = par.positions
    dist = np.linalg.norm(q[:, None] - q[None], axis=-1)[np.triu_indices(4, 1)]
    assert dist.min() < env.task.config.collision_dist
    assert r == pytest.approx(-np.mean(info["edge_errors"] ** 2) - 100.0, rel=1e-12)
    assert par.agents == [] and np.isfinite(obs).all()
    with pytest.raises(RuntimeError):
        env.step(a)


def test_non_finite_state_terminates_cleanly():
    """``paper`` damping (R = c diag(v), not passive) with no control escapes in finite time."""
    env = formation_env.parallel_env("paper_tetrahedron", damping="paper", reward="quadratic")
    env.reset(seed=0)
    steps = 0
    while env.agents:
        obs, rew, terms, truncs, infos = env.step(zero_actions(env))
        steps += 1
    assert steps < 100 and all(terms.values()) and not any(truncs.values())
    assert {formation_env.reason_name(i["reason"]) for i in infos.values()} == {"non_finite"}
    assert all(np.isfinite(o).all() for o in obs.values())
    s = env.state()
    assert np.isfinite(s).all() and np.abs(s).max() < 1e6  # restored to the last finite state
    assert all(np.isfinite(r) and r < -100.0 + 1e-9 for r in rew.values())
    assert all(np.isfinite(i["V"]) and np.isfinite(i["H"]) for i in infos.values())


def test_truncation_at_max_steps():
    env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual", max_steps=7,
                                     obs_time=True)
    obs, _ = env.reset(seed=0)
    assert obs["free_0"][-1] == 1.0
    for k in range(1, 8):
        obs, rew, terms, truncs, infos = env.step(zero_actions(env))
        assert obs["planar_0"][-1] == pytest.approx((7 - k) / 7)
        if k < 7:
            assert not any(truncs.values()) and infos["planar_0"]["reason"] == 0
    assert all(truncs.values()) and not any(terms.values())
    assert {formation_env.reason_name(i["reason"]) for i in infos.values()} == {"time_limit"}
    assert env.agents == []


# -------------------------------------------------------------------------------------------------
# observation noise, saturation, rewards
def test_obs_noise_changes_observations_not_the_state():
    """Noise is drawn from the env's generator after the initial state, so with the same seed and
    actions the state trajectory (first episode) equals the noise-free one and is deterministic.
    (Later episodes differ from the noise-free env's: the noise draws advance the generator that
    also samples the next initial condition.)"""
    def run(noise, seed=4):
        env = formation_env.parallel_env("tetrahedron", obs_noise=noise, max_steps=80)
        rng = np.random.default_rng(2)
        obs, _ = env.reset(seed=seed)
        states, observations = [env.state()], [obs]
        while env.agents:
            obs, *_ = env.step(random_actions(env, rng, scale=0.3))
            states.append(env.state())
            observations.append(obs)
        return np.array(states), observations

    s0, o0 = run(0.0)
    s1, o1 = run(0.1)
    s2, o2 = run(0.1)
    assert np.array_equal(s0, s1) and np.array_equal(s1, s2)
    for a in o0[0]:
        assert all(np.array_equal(x[a], y[a]) for x, y in zip(o1, o2, strict=True))
        dev = np.array([np.abs(x[a] - y[a]).max() for x, y in zip(o0, o1, strict=True)])
        assert (dev > 0).all() and dev.max() < 1.5


@pytest.mark.parametrize("mode", ["force", "residual"])
def test_u_sat_limits_each_agents_force(mode):
    u_sat = 20.0
    env = formation_env.parallel_env("paper_tetrahedron", action_mode=mode, u_sat=u_sat,
                                     max_steps=200)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    top = 0.0
    while env.agents:
        *_, infos = env.step(random_actions(env, rng))
        for a in env.possible_agents:
            nf = env.action_space(a).shape[0]
            norm = np.linalg.norm(infos[a]["u"][:nf])
            assert norm <= u_sat * (1 + 1e-12)
            top = max(top, norm)
    assert top > 0.99 * u_sat  # the limit is active


def test_reward_formula():
    """The v0 reward, kept by name: reward="quadratic"."""
    env = formation_env.parallel_env("tetrahedron", local_ratio=0.25, effort_coef=0.1,
                                     reward="quadratic")
    rng = np.random.default_rng(0)
    env.reset(seed=1)
    f = env.task.formation
    for _ in range(20):
        acts = random_actions(env, rng, scale=0.3)
        _, rew, terms, _, infos = env.step(acts)
        if any(terms.values()):
            break
        e2 = all_edge_errors(env) ** 2
        effort = sum(float(np.sum(a.astype(np.float64) ** 2)) for a in acts.values()) / 4
        for i, a in enumerate(env.possible_agents):
            inc = (f.edges == i).any(axis=1)
            assert np.allclose(infos[a]["edge_errors"] ** 2, e2[inc], rtol=0, atol=1e-12)
            want = 0.75 * -e2.mean() + 0.25 * -e2[inc].mean() - 0.1 * effort
            assert rew[a] == pytest.approx(want, rel=1e-10, abs=1e-12)


# -------------------------------------------------------------------------------------------------
# properties
@pytest.mark.filterwarnings("ignore:.*was clipped.*:UserWarning")
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), action_seed=st.integers(0, 2**31 - 1),
       init_noise=st.floats(0.0, 2.0), init_speed=st.floats(0.0, 2.0),
       mode=st.sampled_from(["force", "residual"]), frame=st.sampled_from(["world", "local"]),
       scale=st.sampled_from([0.1, 1.0, 3.0]))
def test_property_random_episodes_end_cleanly(seed, action_seed, init_noise, init_speed, mode,
                                              frame, scale):
    max_steps = 40
    env = formation_env.parallel_env("tetrahedron", action_mode=mode, frame=frame,
                                     init_noise=init_noise, init_speed=init_speed,
                                     max_steps=max_steps, obs_time=True, obs_u_ref=True)
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    steps = 0
    while env.agents:
        assert all(np.isfinite(o).all() for o in obs.values())
        acts = random_actions(env, rng, scale=scale)  # scale 3: out of range, clipped
        obs, rew, terms, truncs, infos = env.step(acts)
        steps += 1
        assert all(np.isfinite(o).all() for o in obs.values())
        assert all(np.isfinite(r) for r in rew.values())
        assert np.all(env.positions[PLANAR, 2] == 0.0) and np.all(env.momenta[PLANAR, 2] == 0.0)
        assert len(set(terms.values())) == 1 and len(set(truncs.values())) == 1
    reason, term, trunc = formation_env.reason_name(infos["planar_0"]["reason"]), terms["planar_0"], truncs["planar_0"]
    if reason == "time_limit":
        assert trunc and not term and steps == max_steps
    else:
        assert reason in ("collision", "non_finite") and term and not trunc
        assert steps <= max_steps
    with pytest.raises(RuntimeError):
        env.step(acts)


@settings(max_examples=10, deadline=None)
@given(actions=st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=9, max_size=9),
       seed=st.integers(0, 1000), mode=st.sampled_from(["force", "residual"]))
def test_property_any_finite_action_is_accepted_and_clipped(actions, seed, mode):
    """Any finite action is accepted in clip mode and acts exactly like its clipped value."""
    import warnings

    a = np.array(actions)
    env = formation_env.FormationGymEnv("tetrahedron", action_mode=mode)
    twin = formation_env.FormationGymEnv("tetrahedron", action_mode=mode)
    env.reset(seed=seed)
    twin.reset(seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = env.step(a)
    ref = twin.step(np.clip(a, -1, 1))
    assert np.array_equal(out[0], ref[0]) and out[1] == ref[1]
    assert np.array_equal(env.state(), twin.state())
