"""Tests that state the physics of the core (issue "Paper-exact physics core", parts 4-5).

Each test states one property of the closed loop of docs/model.md and checks it numerically against
something independent of the package: the paper's claims (Section V), exact constraint
satisfaction, the energy identity :math:`V(t) - V(0) + \\int_0^t v^\\top R_d v\\,ds = 0`, an
independent DOP853 solution (``tests/reference.py``), convergence orders, symmetries, batching and
determinism.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import reference_solution

from formation_env.compiled import CompiledLoop
from formation_env.core import (
    CONTROLLERS,
    DAMPING_MODELS,
    DEFAULT_DT,
    METHODS,
    EdgeOps,
    State,
    make_controller,
    paper_tetrahedron,
    simulate,
)
from formation_env.core.controllers import Adaptive
from formation_env.core.dynamics import spring_energy
from formation_env.core.integrate import step
from formation_env.core.presets import G_EARTH, regular_tetrahedron, triangle

PLANAR = np.array([True, True, True, False])  # Section V: agents 1-3 planar, agent 4 free
HEIGHT = 5.0 * np.sqrt(2.0 / 3.0)  # apex of the regular tetrahedron of side 5 m
# pairs whose solution escapes in finite time: the sign-blind `paper` drag is not passive and
# only the pH controllers cancel it (SimulationDiverged before ~0.5 s)
NON_PASSIVE = {("zero", "paper"), ("gradient", "paper")}
# the controllers with a compiled form (the paper's laws and zero), for the tests that run the
# compiled integrator; the sampled-data designs have none (tests/test_sampled_data.py)
COMPILED = [c for c in CONTROLLERS
            if make_controller(c, paper_tetrahedron().formation,
                               paper_tetrahedron().agents).compiled() is not None]


# ------------------------------------------------------------------------------------------
# independent helpers (written from docs/model.md, no package code)
# ------------------------------------------------------------------------------------------
def xi_ref(v: np.ndarray, model: str) -> np.ndarray:
    """Diagonal of the damping regressor :math:`\\xi(v)` (R = diag(c) diag(xi))."""
    return {"paper": v, "quadratic": np.abs(v), "linear": np.ones_like(v),
            "none": np.zeros_like(v)}[model]


def grad_spring_ref(q: np.ndarray, formation) -> np.ndarray:
    """:math:`\\nabla_{q_i} H_s` by a plain loop over edges, for q of shape (..., N, 3)."""
    grad = np.zeros_like(q)
    for k, (i, j) in enumerate(formation.edges.tolist()):
        z = q[..., i, :] - q[..., j, :]
        nz = np.linalg.norm(z, axis=-1, keepdims=True)
        ell = formation.ell
        f = formation.K[k] * (nz**ell - formation.d[k] ** ell) * nz ** (ell - 2) * z
        grad[..., i, :] += f
        grad[..., j, :] -= f
    return grad


def trapezoid_cumulative(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def rot_z(angle: float | None = None, quarter_turns: int | None = None) -> np.ndarray:
    """Rotation about z; ``quarter_turns`` gives the exact matrix of a multiple of 90 degrees."""
    if quarter_turns is not None:
        c, s = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][quarter_turns % 4]
    else:
        c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_about(x: np.ndarray, R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Rotate points x (..., 3) by R about the vertical axis through ``centre`` (z = 0)."""
    return (x - centre) @ R.T + centre


def with_gravity_everywhere(scenario):
    """The scenario with gravity on every agent, so that planar agents feel a ground reaction."""
    g = np.zeros((scenario.n_agents, 3))
    g[:, 2] = G_EARTH
    return scenario.replace(agents=scenario.agents.replace(g=g))


def initial_theta(controller, n: int) -> np.ndarray:
    if isinstance(controller, Adaptive):
        return np.array(np.broadcast_to(controller.theta0, (n, 3)), dtype=np.float64)
    return np.zeros((n, 3))


def run_loop(scenario, controller, q0, p0, *, t_final, dt, every, yaw=None):
    """Numba loop for one initial condition; samples (q, p, theta) every ``every`` steps."""
    ctrl = make_controller(controller, scenario.formation, scenario.agents)
    loop = CompiledLoop(scenario.agents, scenario.formation, ctrl)
    n = scenario.n_agents
    q = np.array(q0, dtype=np.float64)[None].copy()
    p = np.array(p0, dtype=np.float64)[None].copy()
    th = initial_theta(ctrl, n)[None].copy()
    acc = np.zeros((1, 3))
    out = {"q": [q[0].copy()], "p": [p[0].copy()], "theta": [th[0].copy()]}
    yaw_b = None if yaw is None else np.full((1, n), float(yaw))
    for _ in range(int(round(t_final / dt)) // every):
        loop.advance(q, p, th, acc, every, dt, "rk4", yaw=yaw_b)
        out["q"].append(q[0].copy())
        out["p"].append(p[0].copy())
        out["theta"].append(th[0].copy())
    return {k: np.array(v) for k, v in out.items()}


# ------------------------------------------------------------------------------------------
# 1. Section V of the paper
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
def test_section_v_converges_to_the_tetrahedron(section_v, controller):
    """Both Section V runs reach the formation at 30 s, agent 4 on the apex above the plane."""
    tr = section_v(controller)
    assert tr.t[-1] == pytest.approx(30.0)
    assert np.abs(tr.dist_err[0]).max() > 1.0  # it starts far from the formation
    assert np.abs(tr.dist_err[-1]).max() < 1e-4
    assert np.linalg.norm(tr.p[-1]) < 1e-3
    # the plane is z = 0, where the planar agents stay exactly
    assert np.all(tr.q[:, PLANAR, 2] == 0.0) and np.all(tr.p[:, PLANAR, 2] == 0.0)
    assert tr.q[-1, 3, 2] == pytest.approx(HEIGHT, abs=1e-3)


def test_section_v_planar_z_estimates_never_move(section_v):
    """Fig. 7: theta of a planar agent's z-axis stays at Theta(0) = 0 exactly; the others adapt."""
    tr = section_v("adaptive")
    assert np.all(tr.theta[:, PLANAR, 2] == 0.0)
    assert np.all(np.abs(tr.theta[-1, PLANAR, :2]) > 0.1)
    assert abs(tr.theta[-1, 3, 2]) > 0.05  # the free agent's z estimate does move


def test_planar_z_estimate_keeps_a_nonzero_initial_value():
    """Same with Theta(0) = 0.7: 'stays put' is not an artefact of starting at 0."""
    tr = simulate(paper_tetrahedron("paper"), "adaptive", t_final=5.0, dt=1e-3, backend="numba",
                  theta0=0.7)
    assert np.all(tr.theta[:, PLANAR, 2] == 0.7)
    assert np.abs(tr.theta[-1, :, :2] - 0.7).min() > 1e-3


def test_section_v_estimates_settle(section_v):
    """Each estimate settles to a constant: its rate over the last second, and the adaptive law
    :math:`\\dot\\theta = -\\gamma \\xi(v) v^2` at the final state, are ~0 (they were not early on)."""
    tr = section_v("adaptive")
    m = paper_tetrahedron().agents.m
    last = np.searchsorted(tr.t, 29.0)
    late_rate = (tr.theta[-1] - tr.theta[last]) / (tr.t[-1] - tr.t[last])
    early_rate = (tr.theta[100] - tr.theta[0]) / (tr.t[100] - tr.t[0])
    assert np.abs(early_rate).max() > 0.1
    assert np.abs(late_rate).max() < 1e-6
    v = tr.p[-1] / m[:, None]
    theta_dot = -1.0 * xi_ref(v, "paper") * v * v  # Gamma = I
    assert np.abs(theta_dot).max() < 1e-9


# ------------------------------------------------------------------------------------------
# 2. The planar constraint and its force
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("damping", DAMPING_MODELS)
@pytest.mark.parametrize("controller", COMPILED)
def test_planar_agents_exactly_in_plane_and_lambda(controller, damping):
    """Planar z and p_z are exactly 0 along the whole run, and lambda is the ground reaction.

    With gravity on every agent (so the ground carries weight), lambda must equal
    :math:`-(u_z - m g_z - (R(v) v)_z)` recomputed from the recorded input and state, and, since
    every controller here compensates :math:`m g` and its axis-wise terms vanish at
    :math:`v_z = 0`, the vertical spring pull :math:`\\partial H_s/\\partial q_{iz}` (the zero
    controller: the weight :math:`m g_z`).
    """
    sc = with_gravity_everywhere(paper_tetrahedron(damping))
    t_final = 0.2 if (controller, damping) in NON_PASSIVE else 3.0
    tr = simulate(sc, controller, t_final=t_final, dt=1e-3, record_dt=1e-2, backend="numba")
    assert np.all(tr.q[:, PLANAR, 2] == 0.0)
    assert np.all(tr.p[:, PLANAR, 2] == 0.0)
    assert np.ptp(tr.q[:, 3, 2]) > 1e-3  # the free agent does move vertically
    assert np.ptp(tr.q[:, PLANAR, :2]) > 1e-3

    a = sc.agents
    v = tr.p / a.m[:, None]
    damp_z = a.c[:, 2] * xi_ref(v[..., 2], damping) * v[..., 2]
    expected = -(tr.u[..., 2] - a.m * a.g[:, 2] - damp_z)
    np.testing.assert_allclose(tr.lam[:, PLANAR], expected[:, PLANAR], rtol=1e-12, atol=1e-12)
    assert np.all(tr.lam[:, ~PLANAR] == 0.0)
    if controller == "zero":
        physical = np.broadcast_to(a.m * a.g[:, 2], tr.lam.shape)
    else:
        physical = grad_spring_ref(tr.q, sc.formation)[..., 2]
    np.testing.assert_allclose(tr.lam[:, PLANAR], physical[:, PLANAR], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("damping", DAMPING_MODELS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_planar_exact_under_random_actions(controller, damping, method):
    """integrate.step with a random zero-order-hold u_ext (z components included): planar z and
    p_z stay exactly 0 and lambda cancels the z-force of the total input."""
    sc = with_gravity_everywhere(paper_tetrahedron(damping))
    a = sc.agents
    ctrl = make_controller(controller, sc.formation, a)
    rng = np.random.default_rng(2024)
    state = State(sc.q0.copy(), sc.p0.copy(), initial_theta(ctrl, 4), np.zeros(3))
    for _ in range(50):
        u_ext = rng.normal(scale=5.0, size=(4, 3))
        new, info = step(state, 1e-3, a, ctrl, u_ext=u_ext, method=method)
        v = state.p / a.m[:, None]
        damp_z = a.c[:, 2] * xi_ref(v[:, 2], damping) * v[:, 2]
        expected = -(info.u[:, 2] - a.m * a.g[:, 2] - damp_z)
        np.testing.assert_allclose(info.lam[PLANAR], expected[PLANAR], rtol=1e-12, atol=1e-12)
        assert np.all(info.lam[~PLANAR] == 0.0)
        assert np.all(info.u[PLANAR, 2] != 0.0)  # the z-input is there, only the ground takes it
        state = new
        assert np.all(state.q[PLANAR, 2] == 0.0)
        assert np.all(state.p[PLANAR, 2] == 0.0)
    assert np.all(np.isfinite(state.q))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("damping", DAMPING_MODELS)
@pytest.mark.parametrize("controller", COMPILED)
def test_planar_exact_under_random_actions_compiled(controller, damping, method):
    """The same through the compiled loop, on a batch of 3, one step per action."""
    sc = with_gravity_everywhere(paper_tetrahedron(damping))
    a = sc.agents
    ctrl = make_controller(controller, sc.formation, a)
    loop = CompiledLoop(a, sc.formation, ctrl)
    rng = np.random.default_rng(7)
    q = np.repeat(sc.q0[None], 3, axis=0)
    p = np.repeat(sc.p0[None], 3, axis=0)
    th = np.repeat(initial_theta(ctrl, 4)[None], 3, axis=0)
    acc = np.zeros((3, 3))
    for _ in range(50):
        u_ext = rng.normal(scale=5.0, size=(3, 4, 3))
        v = p / a.m[:, None]
        damp_z = a.c[:, 2] * xi_ref(v[..., 2], damping) * v[..., 2]
        u, lam, _ = loop.advance(q, p, th, acc, 1, 1e-3, method, u_ext)
        expected = -(u[..., 2] - a.m * a.g[:, 2] - damp_z)
        np.testing.assert_allclose(lam[:, PLANAR], expected[:, PLANAR], rtol=1e-12, atol=1e-12)
        assert np.all(q[:, PLANAR, 2] == 0.0)
        assert np.all(p[:, PLANAR, 2] == 0.0)
    assert np.all(np.isfinite(q))


def test_ground_reaction_at_rest():
    """A planar agent under gravity, at rest with zero input, stays put and the ground carries
    exactly its weight: lambda = m g_z. A pH controller at the target shape holds the weight
    itself (gravity compensation), so there the ground carries nothing."""
    m = np.array([1.5, 2.0, 3.0, 4.0])
    g = np.zeros((4, 3))
    g[:, 2] = G_EARTH
    sc = paper_tetrahedron("none")  # no drag on the free agent: it falls freely
    agents = sc.agents.replace(m=m, g=g)
    q = np.array([[0.0, 0, 0], [3, 4, 0], [4, 3, 0], [3, 1, 3]])
    state = State(q.copy(), np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(3))
    h = 1e-2
    for _ in range(20):
        state, info = step(state, h, agents, None)
        assert np.all(info.lam[PLANAR] == m[PLANAR] * G_EARTH)
        assert info.lam[3] == 0.0
    assert np.all(state.q[PLANAR] == q[PLANAR])
    assert np.all(state.p[PLANAR] == 0.0)
    # the free agent falls freely: p_z = -m g t
    assert state.p[3, 2] == pytest.approx(-m[3] * G_EARTH * 20 * h, rel=1e-12)

    # all-planar triangle with gravity, zero controller, from rest: nothing moves, lambda = m g
    tri = with_gravity_everywhere(triangle("quadratic"))
    tr = simulate(tri, "zero", t_final=1.0, dt=1e-3, backend="numba")
    assert np.all(tr.q == tri.q0)
    assert np.all(tr.lam == tri.agents.m * G_EARTH)

    # IDA-PBC at rest on the target shape: the controller holds the weight, lambda ~ 0
    tgt = with_gravity_everywhere(paper_tetrahedron("quadratic"))
    ctrl = make_controller("ida-pbc", tgt.formation, tgt.agents)
    state = State(regular_tetrahedron(5.0), np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(3))
    _, info = step(state, 1e-3, tgt.agents, ctrl)
    assert np.abs(info.lam).max() < 1e-9


# ------------------------------------------------------------------------------------------
# 3. Energy identity  V(t) - V(0) + int v' R_d v dt = 0
# ------------------------------------------------------------------------------------------
def identity_residual(tr) -> np.ndarray:
    """Relative residual of the energy identity along the record."""
    return (tr.V - tr.V[0] + tr.dissipated) / tr.V[0]


@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
def test_energy_identity_section_v(section_v, controller):
    """Section V (paper damping), 30 s at the default step: the identity holds to 1e-8."""
    tr = section_v(controller)
    assert np.abs(identity_residual(tr)).max() <= 1e-8
    assert tr.dissipated[-1] > 0.5 * tr.V[0]  # not 0 = 0: most of V(0) was dissipated


@pytest.mark.parametrize("damping", ["quadratic", "linear", "none"])
@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
def test_energy_identity(controller, damping):
    """Other damping models, 5 s at the default step. For the adaptive controller V includes
    :math:`\\sum (\\theta - \\theta^*)^2 / 2\\gamma`; without that term the identity fails."""
    sc = paper_tetrahedron(damping)
    tr = simulate(sc, controller, t_final=5.0, dt=DEFAULT_DT, record_dt=0.01, backend="numba")
    assert np.abs(identity_residual(tr)).max() <= 1e-8
    assert tr.dissipated[-1] > 0.05 * tr.V[0]  # not 0 = 0
    if controller == "adaptive" and damping != "none":
        m = sc.agents.m
        ops = EdgeOps(sc.formation.edges, sc.n_agents)
        V_plain = 0.5 * np.sum(tr.p**2 / m[:, None], axis=(-2, -1)) + spring_energy(
            tr.q, sc.formation, ops)
        assert np.abs((V_plain - V_plain[0] + tr.dissipated) / tr.V[0]).max() > 1e-3


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
def test_energy_identity_rk5(controller, backend):
    """rk5 at the env's default step (h = 0.025 s: two steps per 0.05 s period), quadratic
    damping, 30 s: the identity holds to 1e-5 (RK4 at h = 0.01 s: to 1e-5 as well), and halving
    h shrinks the residual more than 10-fold (fifth order: up to 32)."""
    sc = paper_tetrahedron("quadratic")
    t_final = 30.0 if backend == "numba" else 3.0
    res = []
    for dt in (0.025, 0.0125):
        tr = simulate(sc, controller, t_final=t_final, dt=dt, record_dt=0.05, method="rk5",
                      backend=backend)
        res.append(np.abs(identity_residual(tr)).max())
    assert res[0] <= 1e-5, res
    assert res[0] / res[1] > 10.0, res


@pytest.mark.parametrize("damping", ["linear", "quadratic"])
def test_energy_identity_fails_for_gradient_controller(damping):
    """The identity is specific to the pH controllers: the gradient law does not cancel the
    plant's damping, so :math:`V(t) - V(0) + \\int v^\\top R_d v = -\\int v^\\top R(v) v \\neq 0`."""
    sc = paper_tetrahedron(damping)
    tr = simulate(sc, "gradient", t_final=5.0, dt=1e-3, record_dt=2e-3, backend="numba")
    res = tr.V - tr.V[0] + tr.dissipated
    assert np.abs(res).max() > 0.1 * tr.V[0]
    v = tr.p / sc.agents.m[:, None]
    plant_power = np.sum(sc.agents.c * xi_ref(v, damping) * v * v, axis=(-2, -1))
    np.testing.assert_allclose(res, -trapezoid_cumulative(tr.t, plant_power),
                               atol=1e-4 * tr.V[0])


@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
def test_dissipated_matches_trapezoid(controller):
    """The integrated :math:`\\int v^\\top R_d v` against a trapezoid quadrature of the record."""
    sc = paper_tetrahedron("quadratic")
    tr = simulate(sc, controller, t_final=3.0, dt=1e-4, record_dt=1e-3, backend="numba")
    v = tr.p / sc.agents.m[:, None]
    power = np.sum(v * sc.agents.R_d * v, axis=(-2, -1))
    trap = trapezoid_cumulative(tr.t, power)
    assert np.abs(trap - tr.dissipated).max() <= 2e-5 * tr.dissipated[-1]


# ------------------------------------------------------------------------------------------
# 4. Agreement with an independent solver, between backends, and convergence orders
# ------------------------------------------------------------------------------------------
def reference_errors(tr, scenario, controller, rtol=1e-11):
    q, p, theta, diss = reference_solution(scenario, controller, tr.t, rtol=rtol)
    err = {"q": np.abs(tr.q - q).max(), "p": np.abs(tr.p - p).max(),
           "dissipated": np.abs(tr.dissipated - diss).max() / diss[-1]}
    if tr.theta is not None:
        err["theta"] = np.abs(tr.theta - theta).max()
    return err


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
def test_section_v_matches_reference(section_v, controller):
    """Section V at the default step vs DOP853 (rtol 1e-11), 30 s. The adaptive run is the
    ill-conditioned one (it amplifies perturbations ~1e5-fold in its first seconds)."""
    err = reference_errors(section_v(controller), paper_tetrahedron("paper"), controller)
    assert err["q"] <= 1e-6
    assert err["p"] <= 1e-4
    assert err.get("theta", 0.0) <= 1e-4
    assert err["dissipated"] <= 1e-6


@pytest.mark.slow
@pytest.mark.parametrize(("controller", "damping"), [
    ("ida-pbc", "quadratic"), ("adaptive", "quadratic"), ("gradient", "linear")])
def test_matches_reference(controller, damping):
    """Default step vs DOP853 (rtol 1e-11) over 15 s (the transient; all three have converged
    to ~1e-3 m by then, and the 30 s claim is made on the ill-conditioned Section V run)."""
    sc = paper_tetrahedron(damping)
    tr = simulate(sc, controller, t_final=15.0, dt=DEFAULT_DT, record_dt=0.1, backend="numba")
    err = reference_errors(tr, sc, controller)
    assert err["q"] <= 1e-6
    assert err["p"] <= 1e-6
    assert err.get("theta", 0.0) <= 1e-6
    assert err["dissipated"] <= 1e-8


@pytest.mark.slow
def test_zero_controller_matches_tight_reference():
    """Zero controller, quadratic damping: the free agent falls to |q| ~ 90 m, where DOP853 at
    rtol 1e-11 is itself off by ~1e-6; against rtol 1e-13 the default step agrees to < 1e-7."""
    sc = paper_tetrahedron("quadratic")
    tr = simulate(sc, "zero", t_final=30.0, dt=DEFAULT_DT, record_dt=0.1, backend="numba")
    assert tr.q[-1, 3, 2] < -50.0
    err = reference_errors(tr, sc, "zero", rtol=1e-13)
    assert err["q"] <= 1e-7


BACKEND_CASES = [("ida-pbc", "quadratic"), ("adaptive", "quadratic"), ("gradient", "quadratic"),
                 ("zero", "quadratic"), ("ida-pbc", "paper"), ("adaptive", "paper")]


@pytest.mark.parametrize(("controller", "damping"), BACKEND_CASES)
def test_backends_agree(controller, damping):
    """numba and numpy integrators give the same numbers (<= 1e-12) over 1 s at dt = 1e-3."""
    sc = paper_tetrahedron(damping)
    kw = dict(t_final=1.0, dt=1e-3, record_dt=0.01)
    a = simulate(sc, controller, backend="numba", **kw)
    b = simulate(sc, controller, backend="numpy", **kw)
    for name in ("q", "p", "u", "lam", "theta"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None:
            assert y is None
            continue
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=name)
    for name in ("V", "dissipated", "effort"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=name)


def test_backends_agree_with_body_frames():
    """Same with each agent's damping axes turned by a yaw (the numpy path through step)."""
    sc = paper_tetrahedron("quadratic")
    ctrl = make_controller("adaptive", sc.formation, sc.agents)
    yaw = np.array([0.3, -1.1, 2.0, 0.7])
    loop = CompiledLoop(sc.agents, sc.formation, ctrl)
    q, p = sc.q0[None].copy(), sc.p0[None].copy()
    th, acc = np.zeros((1, 4, 3)), np.zeros((1, 3))
    loop.advance(q, p, th, acc, 1000, 1e-3, "rk4", yaw=yaw[None])
    state = State(sc.q0.copy(), sc.p0.copy(), np.zeros((4, 3)), np.zeros(3))
    for _ in range(1000):
        state, _ = step(state, 1e-3, sc.agents, ctrl, yaw=yaw)
    for x, y in zip((q[0], p[0], th[0], acc[0]), state, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)


@functools.cache
def one_second_reference(controller):
    """DOP853 at rtol 1e-13 at t = 1 s, linear damping."""
    sc = paper_tetrahedron("linear")
    return reference_solution(sc, controller, np.array([0.0, 1.0]), rtol=1e-13, atol=1e-14)


def observed_orders(controller, method, dts):
    sc = paper_tetrahedron("linear")
    q_ref, p_ref, _, _ = one_second_reference(controller)
    errs = []
    for dt in dts:
        tr = simulate(sc, controller, t_final=1.0, dt=dt, record_dt=1.0, method=method,
                      backend="numba")
        errs.append(max(np.abs(tr.q[-1] - q_ref[-1]).max(), np.abs(tr.p[-1] - p_ref[-1]).max()))
    errs = np.array(errs)
    return np.log2(errs[:-1] / errs[1:]), errs


@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive"])
@pytest.mark.parametrize(("method", "dts", "order"), [
    ("rk4", [1e-2, 5e-3, 2.5e-3], 4.0), ("euler", [2e-3, 1e-3, 5e-4], 1.0),
    ("rk5", [2e-2, 1e-2, 5e-3], 5.0)])
def test_convergence_order(controller, method, dts, order):
    """Halving dt divides the 1 s error by 2^order: Euler (semi-implicit) 1, RK4 4, rk5 5.

    Linear damping keeps the closed loop smooth (|v| in the quadratic model is not, and costs
    RK4 its order for an agent that starts at rest).
    """
    orders, errs = observed_orders(controller, method, dts)
    assert errs.min() > 1e-9  # well above the reference's own error
    np.testing.assert_allclose(orders, order, atol=0.1 * order)


# ------------------------------------------------------------------------------------------
# 5. Symmetries
# ------------------------------------------------------------------------------------------
CENTRE = np.array([2.0, -1.5, 0.0])


def symmetry_horizon(controller: str, damping: str) -> float:
    """Horizon (s) of the symmetry tests. In the transient of the adaptive loop with ``paper``
    damping (the ill-conditioned case) rounding differences between a run and its image grow
    from ~1e-12 at 2 s to ~1e-9 at 4-5 s (dt = 1e-3), so it gets 2 s; non-passive pairs escape
    at ~0.25 s."""
    if (controller, damping) in NON_PASSIVE:
        return 0.2
    return 2.0 if (controller, damping) == ("adaptive", "paper") else 5.0


def rotated_runs(controller, damping, R, *, t_final=None, yaw=None):
    sc = paper_tetrahedron(damping)
    t_final = symmetry_horizon(controller, damping) if t_final is None else t_final
    base = run_loop(sc, controller, sc.q0, sc.p0, t_final=t_final, dt=1e-3, every=100)
    rot = run_loop(sc, controller, rotate_about(sc.q0, R, CENTRE), sc.p0 @ R.T,
                   t_final=t_final, dt=1e-3, every=100, yaw=yaw)
    dq = np.abs(rot["q"] - rotate_about(base["q"], R, CENTRE)).max()
    dp = np.abs(rot["p"] - base["p"] @ R.T).max()
    return base, rot, max(dq, dp)


@pytest.mark.parametrize(("controller", "damping"), [
    ("ida-pbc", "quadratic"), ("ida-pbc", "linear"), ("ida-pbc", "paper"),
    ("gradient", "linear"), ("zero", "linear")])
@pytest.mark.parametrize("angle", [0.7, -2.3])
def test_rotation_equivariance_any_angle(controller, damping, angle):
    """Rotating (q0, p0) about a vertical axis through any point rotates the trajectory.

    Holds for any angle when the closed loop is isotropic: IDA-PBC cancels the plant's damping
    whatever its model, and linear damping / damping injection are isotropic.
    """
    _, _, err = rotated_runs(controller, damping, rot_z(angle))
    assert err <= 1e-9


@pytest.mark.parametrize(("controller", "damping"), [
    ("adaptive", "quadratic"), ("adaptive", "linear"), ("zero", "quadratic"),
    ("gradient", "quadratic"), ("ida-pbc", "quadratic")])
@pytest.mark.parametrize("quarter_turns", [1, 2, 3])
def test_rotation_equivariance_quarter_turns(controller, damping, quarter_turns):
    """Axis-wise terms are diagonal in the world axes, so they commute with quarter turns only.

    A quarter turn maps the x axis to the y axis: an adaptive estimate follows it with its x and
    y entries swapped (odd multiples of 90 degrees) or unchanged (even ones).
    """
    R = rot_z(quarter_turns=quarter_turns)
    base, rot, err = rotated_runs(controller, damping, R)
    assert err <= 1e-9
    if controller == "adaptive":
        expected = base["theta"][..., [1, 0, 2]] if quarter_turns % 2 else base["theta"]
        np.testing.assert_allclose(rot["theta"], expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("controller", "damping", "gap"), [
    ("zero", "quadratic", 1e-2), ("gradient", "quadratic", 1e-1), ("adaptive", "quadratic", 1e-1),
    ("adaptive", "linear", 1e-1)])
def test_generic_angle_breaks_world_axis_damping(controller, damping, gap):
    """Not a bug: the ``paper`` and ``quadratic`` damping models are axis-wise,
    :math:`R = \\mathrm{diag}(c)\\,\\mathrm{diag}(\\xi(v))` in *world* axes, so a plant rotated by a
    generic angle sees a different drag (zero and gradient controllers, which do not cancel it).
    The adaptive law of docs/model.md keeps a diagonal estimate per world axis, so the adaptive
    closed loop is axis-wise for every damping model, linear included. Equivariance is restored by
    turning the body axes along (next test).
    """
    _, _, err = rotated_runs(controller, damping, rot_z(0.7))
    assert err > gap


@pytest.mark.parametrize("quarter_turns", [1, 2])
def test_paper_damping_breaks_even_quarter_turns(quarter_turns):
    """Not a bug either: the ``paper`` drag :math:`-c v^2` is sign-blind (even in v), so with
    the adaptive controller (which does not cancel it exactly) not even a half turn is a
    symmetry in world axes."""
    _, _, err = rotated_runs("adaptive", "paper", rot_z(quarter_turns=quarter_turns))
    assert err > 1.0


@pytest.mark.parametrize("damping", DAMPING_MODELS)
@pytest.mark.parametrize("controller", COMPILED)
def test_rotation_equivariance_with_body_frames(controller, damping):
    """Rotating the initial condition *and* every agent's damping axes (yaw) by the same generic
    angle rotates the trajectory, for every controller and damping model; the estimate, being
    per body axis, is unchanged."""
    angle = 0.7
    base, rot, err = rotated_runs(controller, damping, rot_z(angle), yaw=angle)
    assert err <= 1e-9
    np.testing.assert_allclose(rot["theta"], base["theta"], rtol=0, atol=1e-9)


@pytest.mark.parametrize(("controller", "damping"), [
    ("ida-pbc", "paper"), ("adaptive", "paper"), ("adaptive", "quadratic"),
    ("gradient", "linear"), ("zero", "quadratic")])
def test_translation_invariance(controller, damping):
    """A horizontal shift of the initial condition shifts the trajectory and leaves the distance
    errors and momenta unchanged."""
    sc = paper_tetrahedron(damping)
    shift = np.array([7.3, -4.1, 0.0])
    kw = dict(t_final=symmetry_horizon(controller, damping), dt=1e-3, backend="numba")
    a = simulate(sc, controller, **kw)
    b = simulate(sc, controller, q0=sc.q0 + shift, **kw)
    assert np.abs(b.dist_err - a.dist_err).max() <= 1e-9
    assert np.abs(b.p - a.p).max() <= 1e-9
    assert np.abs(b.q - shift - a.q).max() <= 1e-9


# ------------------------------------------------------------------------------------------
# 6-7. Batch and determinism
# ------------------------------------------------------------------------------------------
def random_initial_conditions(scenario, n, seed, spread=0.5):
    rng = np.random.default_rng(seed)
    q0 = scenario.q0 + rng.uniform(-spread, spread, size=(n,) + scenario.q0.shape)
    p0 = scenario.p0 + rng.uniform(-spread, spread, size=(n,) + scenario.p0.shape)
    q0[:, scenario.agents.planar, 2] = 0.0
    p0[:, scenario.agents.planar, 2] = 0.0
    return q0, p0


TRAJ_FIELDS = ("q", "p", "e", "dist_err", "lam", "u", "V", "H", "dissipated", "effort", "theta")


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("controller", ["adaptive", "ida-pbc"])
def test_batch_equals_single_runs(backend, controller):
    """A (8, N, 3) batch gives the numbers of 8 single runs (<= 1e-12)."""
    sc = paper_tetrahedron("quadratic")
    q0, p0 = random_initial_conditions(sc, 8, seed=11)
    kw = dict(t_final=2.0 if backend == "numba" else 0.1, dt=1e-3, record_dt=0.02,
              backend=backend)
    batch = simulate(sc, controller, q0=q0, p0=p0, **kw)
    assert batch.q.shape == (8, batch.t.size, 4, 3)
    for b in range(8):
        single = simulate(sc, controller, q0=q0[b], p0=p0[b], **kw)
        for name in TRAJ_FIELDS:
            x, y = getattr(single, name), getattr(batch, name)
            if x is None:
                assert y is None
                continue
            np.testing.assert_allclose(y[b], x, rtol=1e-12, atol=1e-12, err_msg=name)


def test_batch_with_two_leading_dims():
    sc = paper_tetrahedron("quadratic")
    q0, p0 = random_initial_conditions(sc, 6, seed=3)
    kw = dict(t_final=1.0, dt=1e-3, record_dt=0.05, backend="numba")
    flat = simulate(sc, "adaptive", q0=q0, p0=p0, **kw)
    grid = simulate(sc, "adaptive", q0=q0.reshape(2, 3, 4, 3), p0=p0.reshape(2, 3, 4, 3), **kw)
    assert grid.q.shape == (2, 3) + flat.q.shape[1:]
    np.testing.assert_array_equal(grid.q.reshape(flat.q.shape), flat.q)
    np.testing.assert_array_equal(grid.V.reshape(flat.V.shape), flat.V)


@pytest.mark.parametrize(("backend", "t_final"), [("numba", 30.0), ("numpy", 0.2)])
def test_determinism(backend, t_final):
    """The same call twice gives identical arrays (bit for bit)."""
    sc = paper_tetrahedron("paper")
    kw = dict(t_final=t_final, dt=1e-3, record_dt=0.05, backend=backend)
    a = simulate(sc, "adaptive", **kw)
    b = simulate(sc, "adaptive", **kw)
    for name in ("t",) + TRAJ_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


# ------------------------------------------------------------------------------------------
# 9. Property test: random small actions near the formation
# ------------------------------------------------------------------------------------------
PASSIVE_PAIRS = [(c, d) for c in CONTROLLERS for d in DAMPING_MODELS if (c, d) not in NON_PASSIVE]


@settings(max_examples=30, deadline=None)
@given(
    pair=st.sampled_from(PASSIVE_PAIRS),
    seed=st.integers(0, 2**32 - 1),
    spread=st.floats(0.0, 0.3),
    p_max=st.floats(0.0, 0.5),
    u_max=st.floats(0.0, 2.0),
)
def test_random_small_actions_near_formation(pair, seed, spread, p_max, u_max):
    """50 RK4 steps (dt = 0.01) with bounded random actions from near the formation: no
    exception, a finite state, planar z exactly 0. (The two non-passive pairs, zero/gradient
    with ``paper`` damping, escape in finite time by design and are left out.)"""
    controller, damping = pair
    sc = paper_tetrahedron(damping)
    rng = np.random.default_rng(seed)
    q = regular_tetrahedron(5.0) + rng.uniform(-spread, spread, size=(4, 3))
    p = rng.uniform(-p_max, p_max, size=(4, 3))
    q[PLANAR, 2] = 0.0
    p[PLANAR, 2] = 0.0
    ctrl = make_controller(controller, sc.formation, sc.agents)
    state = State(q, p, initial_theta(ctrl, 4), np.zeros(3))
    for _ in range(50):
        u_ext = rng.uniform(-u_max, u_max, size=(4, 3))
        state, info = step(state, 1e-2, sc.agents, ctrl, u_ext=u_ext, method="rk4")
        assert np.all(state.q[PLANAR, 2] == 0.0)
        assert np.all(state.p[PLANAR, 2] == 0.0)
    for a in (*state, info.u, info.lam):
        assert np.all(np.isfinite(a))
