"""The sampled-data controllers ``pid`` and ``adaptive-zoh``: their design, their physics, that
they act on the agents' information only, and that the env, the evaluation and the sweep run
them on both backends."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import gymnasium
import numpy as np
import pytest
from gymnasium.utils import seeding

import formation_env
from formation_env import compiled
from formation_env.core.controllers import (
    CONTROLLERS,
    AdaptiveZoh,
    Pid,
    make_controller,
    register_controller,
    zoh_mode_matrix,
    zoh_pid_gains,
    zoh_spectral_radius,
)
from formation_env.core.graph import rigidity_matrix
from formation_env.core.presets import paper_tetrahedron
from formation_env.envs.task import EnvConfig, FormationTask, Summary
from formation_env.evaluation import PRIVILEGED, evaluate, make_runner

SAMPLED = ("pid", "adaptive-zoh")
BACKENDS = ("numba", "numpy")
needs_numba = pytest.mark.skipif(not compiled.available(), reason="numba not installed")


def zeros(env):
    return {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents}


def run(env, steps=None, seed=0, actions=None):
    """Step to the end (or ``steps`` periods); the last infos and the number of steps."""
    env.reset(seed=seed)
    n, infos = 0, None
    while env.agents and (steps is None or n < steps):
        _, _, _, _, infos = env.step(zeros(env) if actions is None else actions(n, env))
        n += 1
    return infos, n


def final_max_error(infos) -> float:
    return float(np.abs(next(iter(infos.values()))["edge_errors"]).max())


def unit_modes() -> np.ndarray:
    """Nonzero eigenvalues of the unit rigidity Laplacian of the paper's tetrahedron."""
    sc = paper_tetrahedron()
    q, e = sc.q_star, sc.formation.edges
    r = rigidity_matrix(q, e, sc.agents.planar)
    r = r / np.linalg.norm(q[e[:, 0]] - q[e[:, 1]], axis=1)[:, None]
    lam = np.linalg.eigvalsh(r.T @ r)
    return lam[lam > 1e-9]


# -- the design --------------------------------------------------------------------------------
@pytest.mark.parametrize("dt", [0.2, 0.05, 0.01])
def test_pole_placement_puts_the_unit_mode_where_asked(dt):
    kp, kd, ki = zoh_pid_gains(dt, 2.75, 1.375)
    poles = np.sort_complex(np.linalg.eigvals(zoh_mode_matrix(dt, 1.0, kp, kd, ki)))
    want = np.sort_complex(np.exp(-dt * np.array([2.75, 2.75, 1.375])).astype(complex))
    # a double pole is sensitive to rounding (sqrt of the error): 1e-6 is far below the design
    np.testing.assert_allclose(poles, want, atol=1e-6)


def test_the_default_design_is_stable_on_every_mode_mass_ratio_and_one_period_delay():
    lam = unit_modes()
    sc = paper_tetrahedron()
    for sigma in (0.0, 0.01):  # the noise-free and the 1 cm design
        ctrl = Pid(sc.formation, sc.agents, dt=0.05, obs_noise=sigma)
        modes = np.concatenate([[0.0], lam])  # the rigid motions too, through alpha
        r = zoh_spectral_radius(0.05, modes, *ctrl.gains, rhos=(0.8, 1.0, 1.25), delays=(0, 1),
                                alpha=ctrl.alpha)
        assert r < 0.99, (sigma, r)
        # without the velocity term the rigid motions are not damped by the integral's state
        assert zoh_spectral_radius(0.05, [0.0], *ctrl.gains, alpha=0.0) >= 1 - 1e-12
    # the continuous-time paper springs under the same hold are not (the reason for the design)
    ad = AdaptiveZoh(sc.formation, sc.agents, dt=0.05)
    assert 0 < ad.kappa < 1
    np.testing.assert_allclose(ad.R_d[:, 0], sc.agents.m * 0.35 / 0.05)


def test_noise_rule_lowers_the_bandwidth_above_the_reference_noise():
    sc = paper_tetrahedron()
    quiet = Pid(sc.formation, sc.agents, obs_noise=0.0)
    same = Pid(sc.formation, sc.agents, obs_noise=quiet.noise_ref)
    noisy = Pid(sc.formation, sc.agents, obs_noise=0.01)
    loud = Pid(sc.formation, sc.agents, obs_noise=1.0)
    assert quiet.omega_d == same.omega_d == 2.75
    np.testing.assert_allclose(noisy.omega_d, 2.75 * (0.0067 / 0.01) ** 2)
    assert loud.omega_d == loud.omega_min
    assert noisy.gains[0] < quiet.gains[0]


def test_bad_options_name_the_controller_and_the_option():
    sc = paper_tetrahedron()
    f, a = sc.formation, sc.agents
    with pytest.raises(ValueError, match=r"Pid\.dt must be a finite number > 0, got -1"):
        Pid(f, a, dt=-1.0)
    with pytest.raises(ValueError, match=r"Pid\.obs_noise must be a finite number >= 0"):
        Pid(f, a, obs_noise=float("nan"))
    with pytest.raises(ValueError, match=r"Pid\.gains must be \(kp, kd, ki\)"):
        Pid(f, a, gains=(1.0, -1.0, 0.0))
    with pytest.raises(ValueError, match=r"Pid\.integral_limit must be a finite number > 0"):
        Pid(f, a, integral_limit=0.0)
    with pytest.raises(ValueError, match=r"AdaptiveZoh\.beta_dt must be < 2"):
        AdaptiveZoh(f, a, beta_dt=2.5)
    with pytest.raises(ValueError, match=r"AdaptiveZoh\.theta_max must be finite and >= 0"):
        AdaptiveZoh(f, a, theta_max=-1.0)


# -- the agents' information only --------------------------------------------------------------
def _hidden_twin(task, b, rng, shift: bool = True):
    """A copy of batch ``b`` that differs in everything the observations cannot show: the true
    masses (with the momenta scaled so that the velocities stay), the damping coefficients, and
    (``shift``) the absolute positions (a common horizontal shift: the neighbour blocks are
    relative)."""
    t = b.take(np.arange(b.q.shape[0]))
    scale = rng.uniform(0.5, 2.0, size=t.m.shape)
    t.m = t.m * scale
    t.p = t.p * scale[..., None]
    t.c = t.c * rng.uniform(0.2, 5.0, size=t.c.shape)
    if shift:
        t.q = t.q + np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), 0.0])
    return t


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", SAMPLED)
@pytest.mark.parametrize("task_name", ["tetrahedron", "digital_tetrahedron", "hard_tetrahedron"])
def test_sampled_force_is_unchanged_by_what_the_observations_cannot_show(backend, name,
                                                                         task_name):
    """Rows on the agents' information get no true-state input: perturbing the true masses,
    damping and absolute positions leaves every observation, the sampled force and rate, and
    the force applied over the next period unchanged (bit for bit); the true state's
    difference only shows one period later, through the observations."""
    task = FormationTask(EnvConfig.make(task_name, reference=name, reference_input="measured",
                                        action_mode="residual", backend=backend))
    assert task.use_numba == (backend == "numba")
    n = 8
    b = task.sample(seeding.np_random(3)[0], n)
    twin = _hidden_twin(task, b, np.random.default_rng(7))
    assert not np.allclose(b.m, twin.m) and not np.allclose(b.c, twin.c)
    raw = task.summarize(b, [seeding.np_random(s)[0] for s in range(n)])
    raw_twin = task.summarize(twin, [seeding.np_random(s)[0] for s in range(n)])
    # the hidden state differs, the measurements do not (velocities, relative positions; the
    # shifted positions round differently in float32)
    np.testing.assert_allclose(raw_twin.obs, raw.obs, rtol=0, atol=2e-6)
    for x in (b, twin):  # both sense the same measurement
        task.sense(x, Summary(raw.obs.copy(), raw.err.copy(), raw.stats.copy()), None,
                   first=True)
    np.testing.assert_array_equal(b.u_meas, twin.u_meas)
    np.testing.assert_array_equal(b.theta_dot_meas, twin.theta_dot_meas)
    # the force applied over the next period and the integral / estimate after it
    act = np.zeros((n, task.n_agents, 3))
    tr1 = task.transition(b, act, [seeding.np_random(s)[0] for s in range(n)])
    tr2 = task.transition(twin, act, [seeding.np_random(s)[0] for s in range(n)])
    np.testing.assert_array_equal(tr1.u, tr2.u)
    np.testing.assert_array_equal(tr1.u_ref, tr2.u_ref)
    np.testing.assert_array_equal(b.theta, twin.theta)
    # ... while the plants respond differently to it
    assert not np.allclose(b.q, twin.q - (twin.q - b.q).mean(axis=(0, 1)), atol=1e-6)


@pytest.mark.parametrize("name", SAMPLED)
def test_the_privileged_forms_do_read_the_true_state(name):
    """The check above can fail: a twin that differs only in what no observation shows (the
    true masses m and damping c; positions and velocities are the same) gets the same
    observations, yet the continuous-time form (privileged) acts differently on it. Its force
    is a function of the true positions and velocities, evaluated inside every integrator
    stage: equal at the start of the period (to rounding), it differs inside it as the two
    plants respond differently, and so do the end-of-period force and the integral /
    estimate ``theta`` that the check above requires to be equal bit for bit."""
    task = FormationTask(EnvConfig.make("tetrahedron", reference=name, backend="numpy",
                                        action_mode="residual", reference_input="true"))
    n = 4
    b = task.sample(seeding.np_random(3)[0], n)
    twin = _hidden_twin(task, b, np.random.default_rng(7), shift=False)
    np.testing.assert_array_equal(twin.q, b.q)
    assert not np.allclose(b.m, twin.m) and not np.allclose(b.c, twin.c)
    raw = task.summarize(b, [seeding.np_random(s)[0] for s in range(n)])
    raw_twin = task.summarize(twin, [seeding.np_random(s)[0] for s in range(n)])
    np.testing.assert_allclose(raw_twin.obs, raw.obs, rtol=0, atol=2e-6)
    np.testing.assert_allclose(task.reference_force(twin), task.reference_force(b),
                               rtol=0, atol=1e-9)
    act = np.zeros((n, task.n_agents, 3))
    task.transition(b, act, [seeding.np_random(s)[0] for s in range(n)])
    task.transition(twin, act, [seeding.np_random(s)[0] for s in range(n)])
    assert not np.allclose(b.theta, twin.theta, rtol=0, atol=1e-6)
    assert not np.allclose(task.reference_force(b), task.reference_force(twin), rtol=0,
                           atol=1e-6)


# -- physics -----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SAMPLED)
def test_zero_residual_forms_the_tetrahedron_from_the_paper_start(name):
    """Noise-free, nominal parameters, 20 Hz: every distance reaches d within 0.1 mm (PID) or
    1 mm (adaptive-zoh, no integral: the static error of gravity under the nominal mass is 0
    here, the slow mode sets it), planar agents on their plane."""
    env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual", reference=name,
                                     reference_input="measured")
    infos, n = run(env)
    assert n == 600 and next(iter(infos.values()))["reason"] == formation_env.REASONS.index("time_limit")
    assert final_max_error(infos) < (1e-4 if name == "pid" else 1e-3)
    q = env.state()[:12].reshape(4, 3)
    assert np.all(q[:3, 2] == 0.0)
    np.testing.assert_allclose(q[3, 2] - q[:3, 2].mean(), 5 * np.sqrt(2 / 3), atol=1e-3)


@pytest.mark.parametrize("task_name", ["paper_tetrahedron", "tetrahedron"])
def test_pid_comes_to_rest_without_drift_or_spin(task_name):
    """An integral of relative errors cannot see the formation's rigid motions: without the
    velocity term (alpha = 0) its leftover drives a steady drift or turn of the formed
    formation (measured: 1-4 cm/s after 30 s); with it every agent comes to rest."""
    for seed in (0, 2):
        env = formation_env.parallel_env(task_name, action_mode="residual", reference="pid",
                                         reference_input="measured")
        infos, n = run(env, seed=seed)
        assert n == 600 and final_max_error(infos) < 1e-5
        p = env.state()[12:24].reshape(4, 3)
        v = p / env.task.agents.m[:, None]  # (nominal masses: a velocity scale is enough)
        assert np.abs(v).max() < 1e-3, v


@dataclass(frozen=True, eq=False)
class _Pd(Pid):
    """The PID without its integral (ki = 0): what the integral is for."""

    name = "test-pd"

    def __post_init__(self) -> None:
        kp, kd, _ = zoh_pid_gains(self.dt, self.omega, 0.5 * self.omega)
        object.__setattr__(self, "gains", (kp, kd, 0.0))
        super().__post_init__()


@pytest.fixture
def pd():
    register_controller(_Pd)
    try:
        yield _Pd.name
    finally:
        CONTROLLERS.pop(_Pd.name, None)


def test_the_integral_removes_the_error_of_a_wrong_nominal_mass(pd):
    """Every true mass 20% above the nominal (gravity under-compensated by 7.8 N on the free
    agent): the PD part alone leaves a static error, the integral removes it."""
    kw = dict(action_mode="residual", reference_input="measured", mass_range=(1.2, 1.2))
    err = {}
    for name in ("pid", pd):
        infos, n = run(formation_env.parallel_env("paper_tetrahedron", reference=name, **kw))
        assert n == 600
        err[name] = final_max_error(infos)
    assert err[pd] > 0.02 and err["pid"] < 5e-4, err


def test_the_discrete_integral_is_exact_for_the_held_rate():
    """The env advances the integral by dt x the held rate, and that is exactly the clamped
    discrete integral s + dt e (to rounding)."""
    task = FormationTask(EnvConfig.make("tetrahedron", reference="pid",
                                        reference_input="measured", action_mode="residual"))
    rngs = [seeding.np_random(s)[0] for s in range(6)]
    b = task.sample(seeding.np_random(0)[0], 6)
    obs = task.reset_observation(b, rngs).obs
    for _ in range(40):
        s0 = b.theta.copy()
        _, rate = task.sampled_reference(obs, b)
        np.testing.assert_array_equal(rate, b.theta_dot_meas)
        obs = task.transition(b, np.zeros((6, task.n_agents, 3)), rngs).summary.obs
        np.testing.assert_array_equal(b.theta, s0 + task.config.dt * rate)
    # the held rate is the clamped step: s + dt e inside the bound
    ctrl = task.reference
    e = np.random.default_rng(0).normal(0, 0.1, (5, 4, 3))
    s = np.random.default_rng(1).uniform(-0.1, 0.1, (5, 4, 3)) * ctrl.model.free_mask
    _, rate = ctrl.sampled(np.zeros((5, 4, 3)), e, s)
    np.testing.assert_allclose(s + ctrl.dt * rate, np.clip(s + ctrl.dt * e, -ctrl.s_max,
                                                           ctrl.s_max), rtol=0, atol=1e-15)


def test_anti_windup_bounds_the_integral():
    """A persistent error (an agent held away) drives the integral to its bound and no further,
    in the sampled form and in the continuous one; an error of the other sign moves it back at
    once."""
    sc = paper_tetrahedron()
    ctrl = Pid(sc.formation, sc.agents, integral_limit=2.0)
    np.testing.assert_allclose(ctrl.s_max[3], 2.0 / ctrl.gains[2])
    assert np.all(ctrl.s_max[:3, 2] == 0)  # planar agents: no z integral
    e = np.full((4, 3), 0.7)
    s = np.zeros((4, 3))
    for _ in range(2000):
        _, rate = ctrl.sampled(np.zeros((4, 3)), e, s)
        s = s + ctrl.dt * rate
    assert np.all(np.abs(s) <= ctrl.s_max * (1 + 1e-12))
    np.testing.assert_allclose(s, ctrl.s_max, rtol=1e-12)
    u, _ = ctrl.sampled(np.zeros((4, 3)), np.zeros((4, 3)), s)
    integral_force = u - ctrl.gravity_compensation()
    np.testing.assert_allclose(integral_force / sc.agents.m[:, None],
                               2.0 * sc.agents.free_mask, rtol=1e-12)
    _, back = ctrl.sampled(np.zeros((4, 3)), -e, s)
    assert np.all(back[sc.agents.free_mask] < 0)
    # continuous form: frozen at the bound while the error pushes outwards, free inside
    z = np.zeros((4, 3))
    e0 = ctrl(sc.q0, z, z)[1]  # the rate at s = 0 is the error itself
    assert np.count_nonzero(e0) == 9
    out = np.where(e0 > 0, ctrl.s_max, -ctrl.s_max)
    np.testing.assert_array_equal(ctrl(sc.q0, z, out)[1], np.zeros((4, 3)))
    np.testing.assert_array_equal(ctrl(sc.q0, z, -out)[1], e0)


def test_adaptive_zoh_estimate_stays_in_its_box():
    sc = paper_tetrahedron()
    ctrl = AdaptiveZoh(sc.formation, sc.agents, gamma=50.0)
    th = np.zeros((4, 3))
    v = np.full((4, 3), 3.0)
    for _ in range(200):
        _, rate = ctrl.sampled(v, np.zeros((4, 3)), th)
        th = th + ctrl.dt * rate
    assert np.all(th >= -ctrl.theta_max * (1 + 1e-12)) and np.all(th <= 0)
    np.testing.assert_allclose(th, -ctrl.theta_max, rtol=1e-12)


@pytest.mark.parametrize("obs_noise", [0.02])
def test_zero_residual_on_the_pid_base_succeeds_where_the_adaptive_base_blows_up(obs_noise):
    """The residual env on the agents' information: with the old base (sampled adaptive) a zero
    residual ends non_finite within the first periods; on the PID it forms (30 s, 2 cm noise)."""
    kw = dict(action_mode="residual", reference_input="measured", obs_noise=obs_noise)
    infos, n = run(formation_env.parallel_env("tetrahedron", **kw))
    assert next(iter(infos.values()))["reason"] == formation_env.REASONS.index("non_finite") and n < 20
    infos, n = run(formation_env.parallel_env("tetrahedron", reference="pid", **kw))
    assert n == 600 and next(iter(infos.values()))["reason"] == formation_env.REASONS.index("time_limit")
    assert final_max_error(infos) < 0.05


@pytest.mark.parametrize("env_id", ["formation_env/TetrahedronResidual-v3",
                                    "formation_env/DigitalTetrahedronResidual-v3",
                                    "formation_env/HardTetrahedronResidual-v3"])
def test_v3_residual_ids_have_the_pid_base_on_the_agents_information(env_id):
    env = gymnasium.make(env_id)
    cfg = env.unwrapped.task.config
    assert (cfg.action_mode, cfg.reference, cfg.reference_input) == ("residual", "pid",
                                                                     "measured")
    env.reset(seed=10)
    for _ in range(600):
        _, _, term, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
        if term or trunc:
            break
    assert trunc and not term and info["reason"] == formation_env.REASONS.index("time_limit")
    assert np.abs(info["edge_errors"]).max() < 0.01
    # v2 keeps its meaning: the privileged continuous-time adaptive base
    old = gymnasium.make(env_id.replace("-v3", "-v2")).unwrapped.task.config
    assert (old.reference, old.reference_input) == (
        "adaptive", "measured" if "Digital" in env_id else "true")


# -- both backends, the evaluation and the sweep -----------------------------------------------
def _random_actions(rng):
    def act(t, env):
        return {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
                for a in env.agents}
    return act


@needs_numba
@pytest.mark.parametrize("name", SAMPLED)
def test_measured_reference_runs_compiled_and_matches_numpy(name):
    """A sampled reference without a compiled form takes the compiled period (the integrator
    carries no controller), without a warning, and gives the numpy path's numbers."""
    kw = dict(action_mode="residual", reference=name, reference_input="measured",
              obs_noise=0.01, obs_delay=1, frame="local", max_steps=120)
    states = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for backend in BACKENDS:
            env = formation_env.parallel_env("tetrahedron", backend=backend, **kw)
            assert env.task.use_numba == (backend == "numba")
            infos, n = run(env, actions=_random_actions(np.random.default_rng(0)))
            assert n == 120
            states[backend] = env.state()
    np.testing.assert_allclose(states["numba"], states["numpy"], rtol=1e-9, atol=1e-9)


@needs_numba
@pytest.mark.parametrize("name", SAMPLED)
def test_privileged_form_runs_on_numpy_and_numba_names_it(name):
    with pytest.warns(RuntimeWarning, match=f"reference={name!r}.*numpy path"):
        task = FormationTask(EnvConfig.make("tetrahedron", reference=name, backend="auto"))
    assert not task.use_numba
    with pytest.raises(ValueError, match=f"reference={name!r}.*has no compiled form"):
        FormationTask(EnvConfig.make("tetrahedron", reference=name, backend="numba"))


def test_specs_label_the_information_of_each_row():
    base = {}
    for name in SAMPLED:
        r = make_runner(f"sampled:{name}", base)
        assert r.options["reference"] == name and r.options["reference_input"] == "measured"
        assert r.note != PRIVILEGED and r.label == f"{name} (sampled)"
        p = make_runner(name, base)
        assert p.options["reference_input"] == "true" and p.note == PRIVILEGED
    with pytest.raises(ValueError, match="name must be one of"):
        make_runner("sampled:nope", base)


def test_evaluate_and_sweep_run_the_sampled_designs():
    from formation_env.sweep import sweep

    res = evaluate(["sampled:pid", "sampled:adaptive-zoh", "pid"], "tetrahedron", n_seeds=3,
                   t_final=15.0, tol=0.01)
    by = {r["policy"]: r for r in res.rows()}
    assert by["pid (sampled)"]["success_mean"] == 1.0
    assert by["pid (sampled)"]["final_max_mean"] < 1e-3
    assert [r.note == PRIVILEGED for r in res.runners] == [False, False, True]
    out = sweep("tetrahedron", "control_rate", [10, 20], ["sampled:pid"], n_seeds=2,
                t_final=10.0)
    assert [r["value"] for r in out.rows] == [10.0, 20.0]
    assert all(not r["privileged"] for r in out.rows)
    assert all(r["collisions"] == 0 for r in out.rows)


def test_make_controller_passes_the_env_options():
    cfg = EnvConfig.make("digital_tetrahedron", reference="pid", dt=0.02)
    task = FormationTask(cfg)
    assert task.reference.dt == 0.02 and task.reference.obs_noise == 0.01
    sc = paper_tetrahedron()
    assert isinstance(make_controller("adaptive-zoh", sc.formation, sc.agents, dt=0.1),
                      AdaptiveZoh)


@pytest.mark.parametrize("name", SAMPLED)
def test_continuous_forms_turn_with_the_body_frames(name):
    """Turning the initial condition and every agent's body frame (yaw) by the same angle turns
    the privileged continuous-time trajectory; the integral (PID) and the estimate, per body
    axis, are unchanged."""
    from formation_env.core.integrate import State, step

    sc = paper_tetrahedron("quadratic")
    ctrl = make_controller(name, sc.formation, sc.agents)
    ang = 0.7
    rot = np.array([[np.cos(ang), -np.sin(ang), 0.0], [np.sin(ang), np.cos(ang), 0.0],
                    [0.0, 0.0, 1.0]])

    def run(q, p, yaw):
        st = State(q, p, np.zeros((4, 3)), np.zeros(3))
        for _ in range(300):
            st, _ = step(st, 1e-3, sc.agents, ctrl, yaw=yaw, method="rk4")
        return st

    a = run(sc.q0.copy(), sc.p0.copy(), None)
    b = run(sc.q0 @ rot.T, sc.p0 @ rot.T, np.full(4, ang))
    assert np.abs(a.theta).max() > 1e-3  # the integral / estimate did move
    np.testing.assert_allclose(b.q, a.q @ rot.T, atol=1e-9)
    np.testing.assert_allclose(b.p, a.p @ rot.T, atol=1e-9)
    np.testing.assert_allclose(b.theta, a.theta, atol=1e-9)
