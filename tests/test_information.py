"""Equal information: the sensing and actuation models, the sampled reference, the reward bound."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
import formation_env.policies
from formation_env.envs.rewards import R_MAX, R_MIN

BACKENDS = ("numba", "numpy")


def zeros(env):
    return {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents}


def rollout(env, steps, seed=0, actions=None):
    obs, infos = env.reset(seed=seed)
    out = [(obs, None, infos, env.state())]
    for t in range(steps):
        a = zeros(env) if actions is None else actions(t, env)
        obs, rew, term, trunc, infos = env.step(a)
        out.append((obs, rew, infos, env.state()))
        if not env.agents:
            break
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [1, 3])
def test_observation_delay_shifts_observations_by_k_periods(backend, k):
    """Noise off, the reference on the true state: the trajectory is unchanged and the
    observation at step t is the measurement of step max(t - k, 0)."""
    kw = dict(action_mode="residual", backend=backend, max_steps=40)
    ref = rollout(formation_env.parallel_env("tetrahedron", **kw), 30)
    late = rollout(formation_env.parallel_env("tetrahedron", obs_delay=k, **kw), 30)
    assert len(ref) == len(late)
    for t, (o, r, _, s) in enumerate(late):
        np.testing.assert_array_equal(s, ref[t][3])  # same physics
        src = ref[max(t - k, 0)][0]
        for a in o:
            np.testing.assert_array_equal(o[a], src[a])
        if r is not None:
            assert r == ref[t][1]  # rewards are on the true state


@pytest.mark.parametrize("backend", BACKENDS)
def test_dropout_holds_the_last_value_and_flags_its_age(backend):
    kw = dict(action_mode="residual", backend=backend, max_steps=60)
    fresh = rollout(formation_env.parallel_env("paper_tetrahedron", obs_links=True, **kw), 50)
    env = formation_env.parallel_env("paper_tetrahedron", dropout=0.4, **kw)
    lossy = rollout(env, 50)
    lay, task = env.task.layout, env.task
    held_seen = 0
    for i, name in enumerate(task.names):
        nbr = lay.neighbour_blocks(i)
        links = [blk for blk in lay.blocks[i] if blk.name.startswith("link:")]
        assert len(links) == len(nbr)
        for nb, lk in zip(nbr, links, strict=True):
            last = None
            for t, (o, *_rest) in enumerate(lossy):
                block, (valid, age) = o[name][nb.offset:nb.stop], o[name][lk.offset:lk.stop]
                truth = fresh[t][0][name][nb.offset:nb.stop]
                if age == 0 and valid == 1:
                    np.testing.assert_array_equal(block, truth)
                    last = block.copy()
                elif valid == 1:  # lost: the last received value, held
                    np.testing.assert_array_equal(block, last)
                    held_seen += 1
                else:  # never received since the start: masked
                    assert last is None and not block.any()
                np.testing.assert_array_equal(lossy[t][3], fresh[t][3])
    assert held_seen > 20
    # ages count the periods since the last reception
    ages = np.array([o["free_0"][-2 * 3 + 1::2] for o, *_ in lossy])
    assert ages.max() >= 2 and set(np.diff(ages, axis=0).ravel()) <= {1.0} | set(-ages[:-1].ravel())


def test_dropout_draws_from_the_reset_seed():
    a = rollout(formation_env.parallel_env("tetrahedron", dropout=0.3, obs_noise=0.01), 20, seed=5)
    b = rollout(formation_env.parallel_env("tetrahedron", dropout=0.3, obs_noise=0.01), 20, seed=5)
    c = rollout(formation_env.parallel_env("tetrahedron", dropout=0.3, obs_noise=0.01), 20, seed=6)
    for x, y in zip(a, b, strict=True):
        for ag in x[0]:
            np.testing.assert_array_equal(x[0][ag], y[0][ag])
    assert any(not np.array_equal(x[0]["free_0"], z[0]["free_0"]) for x, z in zip(a, c, strict=True))


@pytest.mark.parametrize("backend", BACKENDS)
def test_neighbours_beyond_the_sense_radius_are_masked_and_flagged(backend):
    radius = 4.6
    env = formation_env.parallel_env("paper_tetrahedron", sense_radius=radius, backend=backend,
                                     action_mode="residual")
    free = formation_env.parallel_env("paper_tetrahedron", obs_links=True, backend=backend,
                                      action_mode="residual")
    seen = {True: 0, False: 0}
    for (o, *_, s), (of, *_) in zip(rollout(env, 40), rollout(free, 40), strict=True):
        q = s[:12].reshape(4, 3)
        for i, name in enumerate(env.task.names):
            nbr = env.task.layout.neighbour_blocks(i)
            links = [blk for blk in env.task.layout.blocks[i] if blk.name.startswith("link:")]
            for j, nb, lk in zip(env.task.neighbours[i], nbr, links, strict=True):
                inside = np.linalg.norm(q[j] - q[i]) <= radius
                seen[bool(inside)] += 1
                valid = o[name][lk.offset]
                if inside:
                    assert valid == 1
                    np.testing.assert_array_equal(o[name][nb.offset:nb.stop],
                                                  of[name][nb.offset:nb.stop])
                else:
                    assert valid == 0 and not o[name][nb.offset:nb.stop].any()
    assert seen[True] > 50 and seen[False] > 50


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["rk4", "euler", "rk5"])
def test_actuator_lag_step_response(backend, method):
    """A step command u through a first-order lag of tau: output u (1 - exp(-t/tau)) exactly,
    momentum u (t - tau (1 - exp(-t/tau))) to integrator accuracy (no damping, planar: no
    gravity, force mode: no controller)."""
    tau, dt, u_max = 0.2, 0.05, 10.0
    env = formation_env.parallel_env("triangle", damping="none", actuator_tau=tau, dt=dt,
                                     substeps=5, method=method, u_max=u_max, backend=backend,
                                     init="fixed", collision_dist=0.0)
    env.reset(seed=0)
    p0 = env.momenta[0, 0]
    act = {a: np.zeros(2, np.float32) for a in env.agents}
    act["planar_0"] = np.array([1.0, 0.0], np.float32)
    err = []
    for k in range(1, 41):
        env.step(act)
        t = k * dt
        lag = env._batch.u_lag[0, 0, 0]  # the actuator's output at the end of the period
        assert lag == pytest.approx(u_max * (1 - np.exp(-t / tau)), rel=1e-12)
        want = u_max * (t - tau * (1 - np.exp(-t / tau)))
        err.append(abs(env.momenta[0, 0] - p0 - want))
    tol = 0.1 if method == "euler" else 1e-8  # semi-implicit Euler: first order in h = 0.01
    assert max(err) < tol, max(err)


@pytest.mark.parametrize("backend", BACKENDS)
def test_action_delay_applies_the_command_of_d_periods_ago(backend):
    d = 2
    env = formation_env.parallel_env("triangle", act_delay=d, backend=backend, damping="none",
                                     collision_dist=0.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    cmds = []
    for t in range(10):
        a = {ag: rng.uniform(-0.1, 0.1, 2).astype(np.float32) for ag in env.agents}
        cmds.append(a)
        _, _, _, _, infos = env.step(a)
        for ag in env.possible_agents:
            applied = infos[ag]["u"][:2]
            want = 0.0 if t < d else 100.0 * cmds[t - d][ag].astype(np.float64)
            np.testing.assert_allclose(applied, want, rtol=1e-12, atol=0)


def test_measured_reference_is_the_distributed_policy():
    """reference_input="measured" with a zero residual is the sampled-data IDA-PBC: the same
    trajectory as the distributed policy in force mode on the same observations (to the float32
    rounding of the policy's action)."""
    kw = dict(dt=0.005, substeps=1, max_steps=400)
    env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual",
                                     reference="ida-pbc", reference_input="measured", **kw)
    pol_env = formation_env.parallel_env("paper_tetrahedron", u_max=2000.0, **kw)
    pol = formation_env.policies.IdaPbcPolicy(pol_env)
    a = rollout(env, 200)
    b = rollout(pol_env, 200, actions=lambda t, e: pol.act(e._obs_dict(e._summary)))
    for x, y in zip(a, b, strict=True):  # q and p (the force-mode env's theta is its own)
        np.testing.assert_allclose(x[3][:24], y[3][:24], atol=1e-3)
    # and its u_ref (info) is what it applied
    assert np.allclose(a[6][2]["free_0"]["u_ref"], a[6][2]["free_0"]["u"], atol=1e-9)


def _final_positions(reference, dt, reference_input, t_final=0.5):
    n = int(round(t_final / dt))
    env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual",
                                     reference=reference, dt=dt, substeps=1, max_steps=n,
                                     reference_input=reference_input)
    return rollout(env, n)[-1][3][:12]


@pytest.mark.parametrize("reference", ["adaptive", "ida-pbc", "gradient"])
def test_measured_reference_converges_to_the_true_one_at_first_order(reference):
    """The sampled-data reference (zero-order hold) tends to the continuous-time one as the
    control period shrinks, at first order: halving dt halves the gap."""
    gaps = [np.abs(_final_positions(reference, dt, "true")
                   - _final_positions(reference, dt, "measured")).max()
            for dt in (0.004, 0.002, 0.001)]
    assert 1.8 < gaps[0] / gaps[1] < 2.2 and 1.8 < gaps[1] / gaps[2] < 2.2, gaps


def test_measured_reference_sees_only_what_the_agent_observes():
    """With sensor noise, the measured reference's force changes with the noise; the true one
    does not."""
    forces = {}
    for ri in ("true", "measured"):
        for seed in (0, 1):
            env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual",
                                             obs_noise=0.05, reference_input=ri)
            env.reset(seed=seed)
            forces[ri, seed] = env.reference_force()["free_0"]
    assert np.array_equal(forces["true", 0], forces["true", 1])
    assert not np.allclose(forces["measured", 0], forces["measured", 1])


# -- the reward --------------------------------------------------------------------------------
def test_bounded_reward_stays_in_its_interval_on_random_rollouts():
    for name in ("tetrahedron", "hard_tetrahedron", "octahedron", "square"):
        env = formation_env.parallel_env(name, effort_coef=0.2, local_ratio=0.5)
        rng = np.random.default_rng(0)
        for seed in range(3):
            env.reset(seed=seed)
            while env.agents:
                _, rew, *_ = env.step({a: rng.uniform(-1, 1, env.action_space(a).shape)
                                       for a in env.agents})
                assert all(R_MIN <= r <= R_MAX for r in rew.values())


def _crash_then(env, prefix_steps=None):
    """Drive planar_0 and planar_1 together at a closing speed of 2 m/s (slow enough that the
    collision check at every control period sees them meet); return (return, steps, reason).
    With ``prefix_steps``: the same for that many steps, then zero force to the end."""
    env.reset(seed=10000)
    total, steps, reason = 0.0, 0, None
    while env.agents:
        act = zeros(env)
        if prefix_steps is None or steps < prefix_steps:
            q, v = env.positions, env.momenta / env.task.agents.m[:, None]
            d = (q[1, :2] - q[0, :2]) / np.linalg.norm(q[1, :2] - q[0, :2])
            closing = float(np.dot(v[0, :2] - v[1, :2], d))
            push = np.clip(0.5 * (2.0 - closing), -1.0, 1.0)
            act["planar_0"] = (push * d).astype(np.float32)
            act["planar_1"] = (-push * d).astype(np.float32)
        _, rew, _, _, infos = env.step(act)
        total += rew["planar_0"]
        steps += 1
        reason = formation_env.reason_name(infos["planar_0"]["reason"])
    return total, steps, reason


@pytest.mark.parametrize("name", ["paper_tetrahedron", "tetrahedron", "hard_tetrahedron"])
def test_crashing_never_pays(name):
    """A crash-seeking policy against the same prefix of actions followed by doing nothing:
    the crash earns R_MIN on its last step and nothing after, so doing nothing from the state
    before the crash scores at least as much (whether it then survives or not)."""
    env = formation_env.parallel_env(name, max_steps=300)
    crash, steps, reason = _crash_then(env)
    assert reason == "collision" and steps < 300
    survive, steps2, _ = _crash_then(env, prefix_steps=steps - 1)
    assert steps2 >= steps and survive >= crash, (survive, crash)
    env.reset(seed=10000)  # the terminal step's reward is exactly R_MIN
    _, rew, term, _, _ = _replay_crash(env)
    assert all(term.values()) and set(rew.values()) == {R_MIN}


def _replay_crash(env):
    out = None
    while env.agents:
        q, v = env.positions, env.momenta / env.task.agents.m[:, None]
        d = (q[1, :2] - q[0, :2]) / np.linalg.norm(q[1, :2] - q[0, :2])
        push = np.clip(0.5 * (2.0 - float(np.dot(v[0, :2] - v[1, :2], d))), -1.0, 1.0)
        act = zeros(env)
        act["planar_0"], act["planar_1"] = (push * d).astype(np.float32), \
            (-push * d).astype(np.float32)
        out = env.step(act)
    return out


def test_the_v0_reward_can_be_gamed_by_crashing():
    """Why the default changed: under reward="quadratic" crashing the tetrahedron beats
    surviving with zero force (the free agent falls and its distance errors grow without
    bound)."""
    env = formation_env.parallel_env("tetrahedron", max_steps=300, reward="quadratic",
                                     substeps=5)  # v0 as it was released
    crash, steps, reason = _crash_then(env)
    survive, steps2, reason2 = _crash_then(env, prefix_steps=steps - 1)
    assert reason == "collision" and reason2 == "time_limit"
    assert crash > survive


def test_bounded_reward_rejects_a_large_effort_weight():
    with pytest.raises(ValueError, match="effort_coef"):
        formation_env.parallel_env("triangle", effort_coef=2.0)
    formation_env.parallel_env("triangle", effort_coef=2.0, reward="quadratic")
