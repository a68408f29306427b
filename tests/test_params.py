"""Bad input is rejected with a ValueError that names the field and the offending value."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from formation_env.core import (
    AgentParams,
    Formation,
    Scenario,
    graph,
    make_controller,
    make_scenario,
    paper_tetrahedron,
    simulate,
)
from formation_env.core.controllers import Adaptive, Gradient
from formation_env.core.graph import rigidity_report
from formation_env.core.integrate import State, step
from formation_env.core.presets import (
    D_RANGE,
    check_rigid,
    scenario_from_distances,
    validate_scenario,
)

K4 = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
PLANAR = np.array([True, True, True, False])
Q0 = np.array([[0.0, 0, 0], [3, 4, 0], [4, 3, 0], [3, 1, 3]])


def agents(**kw) -> AgentParams:
    base = dict(m=[1.0, 2.0, 3.0, 4.0], planar=PLANAR, g=0.0, c=1.0, R_d=1.0)
    return AgentParams(**{**base, **kw})


def formation(**kw) -> Formation:
    return Formation(**{**dict(edges=K4, d=5.0, K=1.0, ell=2), **kw})


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return paper_tetrahedron("quadratic")


# ------------------------------------------------------------------------------------------
# agent parameters
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kw", "match"), [
    (dict(m=[1.0, 0.0, 3.0, 4.0]), r"AgentParams\.m\[1\] must be > 0, got 0\.0"),
    (dict(m=[1.0, 2.0, -3.0, 4.0]), r"AgentParams\.m\[2\] must be > 0, got -3\.0"),
    (dict(m=[1.0, 2.0, np.nan, 4.0]), r"AgentParams\.m\[2\] must be finite, got nan"),
    (dict(m=[[1.0, 2.0]], planar=[True]), r"AgentParams\.m must be a non-empty 1-D array, got shape \(1, 2\)"),
    (dict(planar=[True, True, False]), r"AgentParams\.planar must have shape \(4,\), got \(3,\)"),
    (dict(planar=[1, 2, 0, 0]), r"AgentParams\.planar must be booleans"),
    (dict(g=np.zeros((4, 2))), r"AgentParams\.g must be a scalar, an \(4,\) or an \(4, 3\) array, got shape \(4, 2\)"),
    (dict(g=[[0, 0, 0]] * 3 + [[0, 0, np.inf]]), r"AgentParams\.g\[3, 2\] must be finite, got inf"),
    (dict(c=[1.0, -1.0, 1.0, 1.0]), r"AgentParams\.c\[1, 0\] must be >= 0, got -1\.0"),
    (dict(c=np.full((4, 3), np.nan)), r"AgentParams\.c\[0, 0\] must be finite, got nan"),
    (dict(R_d=[1.0, 1.0, 1.0, 0.0]), r"AgentParams\.R_d\[3, 0\] must be > 0, got 0\.0"),
    (dict(R_d=[1.0, np.nan, 1.0, 1.0]), r"AgentParams\.R_d\[1, 0\] must be finite, got nan"),
    (dict(damping="cubic"),
     r"AgentParams\.damping must be one of \('paper', 'quadratic', 'linear', 'none'\), got 'cubic'"),
    (dict(names=("a", "b", "a", "c")), r"AgentParams\.names must be 4 distinct names, got \('a', 'b', 'a', 'c'\)"),
])
def test_agent_params_rejects(kw, match):
    with pytest.raises(ValueError, match=match):
        agents(**kw)


def test_agent_params_accepts_and_freezes():
    a = agents(c=0.0)  # no damping is allowed (c >= 0)
    assert a.names == ("planar_0", "planar_1", "planar_2", "free_0")
    assert a.free_mask.tolist() == [[True, True, False]] * 3 + [[True, True, True]]
    with pytest.raises(ValueError, match="read-only"):
        a.m[0] = 2.0


@pytest.mark.parametrize("damping", ["cubic", "Paper", ""])
def test_unknown_damping_model_everywhere(damping, scenario):
    with pytest.raises(ValueError, match=rf"AgentParams\.damping must be one of .*got '{damping}'"):
        paper_tetrahedron(damping)
    with pytest.raises(ValueError, match=rf"AgentParams\.damping must be one of .*got '{damping}'"):
        make_scenario("triangle", damping=damping)
    with pytest.raises(ValueError, match=rf"Adaptive\.regressor must be one of .*got '{damping}'"):
        Adaptive(scenario.formation, scenario.agents, regressor=damping)


# ------------------------------------------------------------------------------------------
# formation
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kw", "match"), [
    (dict(d=[5, 5, 0, 5, 5, 5]), r"Formation\.d\[2\] must be > 0, got 0\.0"),
    (dict(d=-5.0), r"Formation\.d\[0\] must be > 0, got -5\.0"),
    (dict(d=[5, 5, 5, 5, 5, np.nan]), r"Formation\.d\[5\] must be finite, got nan"),
    (dict(d=[5.0, 5.0]), r"Formation\.d must be a scalar or an \(6,\) array \(one per edge\), got shape \(2,\)"),
    (dict(K=[1, 2, 3, -4, 5, 6]), r"Formation\.K\[3\] must be > 0, got -4\.0"),
    (dict(K=0.0), r"Formation\.K\[0\] must be > 0, got 0\.0"),
    (dict(K=[1, 2, 3, 4, np.inf, 6]), r"Formation\.K\[4\] must be finite, got inf"),
    (dict(K=np.ones((6, 1))), r"Formation\.K must be a scalar or an \(6,\) array \(one per edge\), got shape \(6, 1\)"),
    (dict(ell=0), r"Formation\.ell must be an integer >= 1, got 0"),
    (dict(ell=-2), r"Formation\.ell must be an integer >= 1, got -2"),
    (dict(ell=1.5), r"Formation\.ell must be an integer >= 1, got 1\.5"),
    (dict(edges=np.zeros((6, 3), dtype=int)), r"Formation\.edges must have shape \(E, 2\) with E >= 1, got \(6, 3\)"),
    (dict(edges=np.zeros((0, 2), dtype=int)), r"Formation\.edges must have shape \(E, 2\) with E >= 1, got \(0, 2\)"),
    (dict(edges=[[0, 1], [1, 1.5]]), r"Formation\.edges must be integers, got \[\[0\.0, 1\.0\], \[1\.0, 1\.5\]\]"),
    (dict(edges=[[0, 1], [-1, 2]]), r"Formation\.edges\[1\] = \(-1, 2\) names a negative agent index"),
    (dict(edges=[[0, 1], [2, 2]]), r"Formation\.edges\[1\] = \(2, 2\) is a self-loop"),
    (dict(edges=[[0, 1], [1, 0]]), r"Formation\.edges contains a duplicate edge"),
])
def test_formation_rejects(kw, match):
    with pytest.raises(ValueError, match=match):
        formation(**kw)


def test_formation_accepts_integer_valued_floats_and_ell():
    f = formation(edges=K4.astype(float), ell=3.0, d=[5, 5, 5, 5, 5, 5], K=range(1, 7))
    assert f.edges.dtype == np.int64 and f.ell == 3
    assert f.K.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


# ------------------------------------------------------------------------------------------
# scenario and initial state
# ------------------------------------------------------------------------------------------
def test_edge_naming_unknown_agent():
    edges = np.array([[0, 1], [0, 2], [2, 7]])
    with pytest.raises(ValueError,
                       match=r"Formation\.edges\[2\] = \(2, 7\) names agent 7 but there are only 4 agents"):
        Scenario("bad", agents(), formation(edges=edges), Q0, np.zeros((4, 3)))


@pytest.mark.parametrize(("which", "index", "match"), [
    ("q0", 1, r"q0: planar agent 'planar_1' \(index 1\) must start with position z = 0, got 0\.5"),
    ("p0", 2, r"p0: planar agent 'planar_2' \(index 2\) must start with momentum z = 0, got 0\.5"),
])
def test_planar_agent_off_plane(scenario, which, index, match):
    q0, p0 = Q0.copy(), np.zeros((4, 3))
    (q0 if which == "q0" else p0)[index, 2] = 0.5
    with pytest.raises(ValueError, match=match):
        Scenario("bad", agents(), formation(), q0, p0)
    with pytest.raises(ValueError, match=match):
        simulate(scenario, q0=q0, p0=p0, t_final=0.01, dt=1e-3)
    # a batch: the offending element is found and its value reported, wherever it is
    qb, pb = np.repeat(Q0[None], 3, axis=0), np.zeros((3, 4, 3))
    (qb if which == "q0" else pb)[2, index, 2] = 0.5
    with pytest.raises(ValueError, match=match + r" \(batch element \(2,\)\)"):
        simulate(scenario, q0=qb, p0=pb, t_final=0.01, dt=1e-3)


def test_free_agent_may_start_off_plane():
    q0 = Q0.copy()
    p0 = np.zeros((4, 3))
    p0[3, 2] = 0.5
    sc = Scenario("ok", agents(), formation(), q0, p0)
    assert sc.p0[3, 2] == 0.5


@pytest.mark.parametrize(("q0", "p0", "match"), [
    (np.zeros((4, 2)), np.zeros((4, 2)), r"q0 must have shape \(\.\.\., 4, 3\), got \(4, 2\)"),
    (np.zeros((3, 3)), np.zeros((3, 3)), r"q0 must have shape \(\.\.\., 4, 3\), got \(3, 3\)"),
    (Q0, np.zeros((5, 3)), r"p0 must have shape \(\.\.\., 4, 3\), got \(5, 3\)"),
    (np.repeat(Q0[None], 2, 0), np.zeros((3, 4, 3)),
     r"q0 and p0 must have the same shape, got \(2, 4, 3\) and \(3, 4, 3\)"),
    (np.where(np.arange(12).reshape(4, 3) == 3, np.nan, Q0), np.zeros((4, 3)),
     r"q0\[1, 0\] must be finite, got nan"),
    (Q0, np.full((4, 3), np.inf), r"p0\[0, 0\] must be finite, got inf"),
])
def test_initial_state_shape_and_finiteness(scenario, q0, p0, match):
    with pytest.raises(ValueError, match=match):
        Scenario("bad", agents(), formation(), q0, p0)
    with pytest.raises(ValueError, match=match):
        simulate(scenario, q0=q0, p0=p0, t_final=0.01, dt=1e-3)


def test_q_star_shape():
    with pytest.raises(ValueError, match=r"Scenario\.q_star must have shape \(4, 3\), got \(3, 3\)"):
        Scenario("bad", agents(), formation(), Q0, np.zeros((4, 3)), q_star=np.zeros((3, 3)))


def test_unknown_scenario_name():
    with pytest.raises(ValueError, match=r"scenario must be one of .*got 'pentagon'"):
        make_scenario("pentagon")
    with pytest.raises(ValueError, match=r"scenario 'random_x': expected random_<N> with an integer N"):
        make_scenario("random_x")


# ------------------------------------------------------------------------------------------
# controllers and simulate
# ------------------------------------------------------------------------------------------
def test_unknown_controller(scenario):
    match = (r"controller must be one of \('ida-pbc', 'adaptive', 'gradient', 'zero', 'pid', "
             r"'adaptive-zoh'\), got 'pd'")
    with pytest.raises(ValueError, match=match):
        make_controller("pd", scenario.formation, scenario.agents)
    with pytest.raises(ValueError, match=match):
        simulate(scenario, "pd", t_final=0.01, dt=1e-3)


@pytest.mark.parametrize(("kw", "match"), [
    (dict(gamma=0.0), r"Adaptive\.gamma must be finite and > 0, got \[\[0\.0"),
    (dict(gamma=[1.0, 1.0, -1.0, 1.0]), r"Adaptive\.gamma must be finite and > 0, got .*-1\.0"),
    (dict(gamma=np.ones((4, 2))),
     r"Adaptive\.gamma must be a scalar, an \(4,\) or an \(4, 3\) array, got shape \(4, 2\)"),
    (dict(theta0=np.ones(5)), r"Adaptive\.theta0 must be a scalar, an \(4,\) or an \(4, 3\) array, got shape \(5,\)"),
])
def test_adaptive_rejects(scenario, kw, match):
    with pytest.raises(ValueError, match=match):
        Adaptive(scenario.formation, scenario.agents, **kw)


def test_gradient_rejects(scenario):
    with pytest.raises(ValueError, match=r"Gradient\.k_v must be finite and > 0, got .*nan"):
        Gradient(scenario.formation, scenario.agents, k_v=[1.0, np.nan, 1.0, 1.0])


@pytest.mark.parametrize(("kw", "match"), [
    (dict(dt=-1e-3), r"dt must be > 0, got -0\.001"),
    (dict(dt=0.0), r"dt must be > 0, got 0\.0"),
    (dict(dt=np.nan), r"dt must be > 0, got nan"),
    (dict(t_final=-1.0), r"t_final must be > 0, got -1\.0"),
    (dict(t_final=0.0), r"t_final must be > 0, got 0\.0"),
    (dict(t_final=np.inf), r"t_final must be > 0, got inf"),
    (dict(backend="cuda"), r"backend must be one of \('auto', 'numba', 'numpy'\), got 'cuda'"),
    (dict(method="rk45"), r"method must be one of \('rk4', 'euler', 'rk5'\), got 'rk45'"),
])
def test_simulate_rejects(scenario, kw, match):
    with pytest.raises(ValueError, match=match):
        simulate(scenario, **{**dict(t_final=0.01, dt=1e-3), **kw})


def test_step_rejects_unknown_method(scenario):
    ctrl = make_controller("ida-pbc", scenario.formation, scenario.agents)
    state = State(scenario.q0.copy(), scenario.p0.copy(), np.zeros((4, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"method must be one of \('rk4', 'euler', 'rk5'\), got 'midpoint'"):
        step(state, 1e-3, scenario.agents, ctrl, method="midpoint")


# ------------------------------------------------------------------------------------------
# formations given by distances alone
# ------------------------------------------------------------------------------------------
def test_unrealizable_distances_are_rejected():
    """K4 with all d = 5 has no planar realisation (four mutually equidistant points need 3D)."""
    with pytest.raises(ValueError, match=r"not realizable: best residual \d\.\d+ m"):
        scenario_from_distances(agents(planar=[True] * 4), K4, 5.0)


def test_non_rigid_formation_is_rejected():
    """A square without its diagonal flexes (rank 4 < 2*4 - 3 = 5)."""
    square = [[0, 1], [1, 2], [2, 3], [3, 0]]
    with pytest.raises(ValueError, match=r"not infinitesimally rigid: rank 4 < 5 = 8 free "
                                         r"coordinates - 3 trivial motions"):
        scenario_from_distances(agents(planar=[True] * 4), square, 5.0)


def test_scenario_from_distances_accepts_rigid_realizable():
    """With one free agent the same K4 distances are realised by the tetrahedron of Section V."""
    sc = scenario_from_distances(agents(), K4, 5.0, K=[1, 2, 3, 4, 5, 6], seed=3)
    q = sc.q_star
    assert np.all(q[PLANAR, 2] == 0.0)
    lengths = np.linalg.norm(q[K4[:, 0]] - q[K4[:, 1]], axis=1)
    np.testing.assert_allclose(lengths, 5.0, atol=1e-5)
    assert abs(q[3, 2]) == pytest.approx(5.0 * np.sqrt(2.0 / 3.0), abs=1e-5)
    assert rigidity_report(q, K4, PLANAR).minimally_rigid
    np.testing.assert_array_equal(sc.q0, q)  # default: at rest on the shape
    assert np.all(sc.p0 == 0.0)
    # seeded: the same call gives the same shape
    np.testing.assert_array_equal(scenario_from_distances(agents(), K4, 5.0, seed=3).q_star, q)
    # the square with its diagonal is rigid
    square = [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]
    d = [5.0, 5.0, 5.0, 5.0, 5.0 * np.sqrt(2.0)]
    scenario_from_distances(agents(planar=[True] * 4), square, d, q0=np.zeros((4, 3)) + [1, 2, 0])


def test_scenario_from_distances_rejects_unknown_agent():
    with pytest.raises(ValueError, match=r"Formation\.edges\[1\] = \(2, 7\) names agent 7 but "
                                         r"there are only 4 agents"):
        scenario_from_distances(agents(), [[0, 1], [2, 7]], 5.0)


# ------------------------------------------------------------------------------------------
# validate_scenario: connectivity, distance range, realisability, rigidity
# ------------------------------------------------------------------------------------------
TRI = [[0, 1], [0, 2], [1, 2]]
RING4 = [[0, 1], [1, 2], [2, 3], [3, 0]]
SQUARE5 = 5.0 * np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])


def planar_agents(n: int) -> AgentParams:
    return AgentParams(m=np.ones(n), planar=[True] * n, g=0.0, c=1.0, R_d=1.0)


def bare_scenario(n: int, edges, d, q_star=None, name: str = "user") -> Scenario:
    """A user-built Scenario of planar agents (not checked by any preset)."""
    return Scenario(name, planar_agents(n), Formation(edges=edges, d=d, K=1.0),
                    np.zeros((n, 3)), np.zeros((n, 3)), q_star=q_star)


def test_collinear_triangle_is_rejected_as_not_rigid():
    """d = [1, 1, 2] is realisable only collinear (area 0): not infinitesimally rigid."""
    with pytest.raises(ValueError, match=r"not infinitesimally rigid: rank 2 < 3 .*rank "
                                         r"tolerance"):
        scenario_from_distances(planar_agents(3), TRI, [1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"rigid"):
        validate_scenario(bare_scenario(3, TRI, [1.0, 1.0, 2.0]))


@pytest.mark.parametrize("side", [1e-5, 1e-6, 1e5])
def test_tiny_and_huge_equilateral_triangles_are_accepted(side):
    sc = scenario_from_distances(planar_agents(3), TRI, side)
    lengths = np.linalg.norm(sc.q_star[[0, 0, 1]] - sc.q_star[[1, 2, 2]], axis=1)
    np.testing.assert_allclose(lengths, side, rtol=1e-6)
    assert validate_scenario(sc) is sc


@pytest.mark.parametrize(
    ("d", "match"),
    [
        (1e200, r"d\[0\] \(edge \(0, 1\)\) must be in \[1e-06, 100000\] m, got 1e\+200"),
        ([1.0, 1.0, 1e6], r"d\[2\] \(edge \(1, 2\)\) must be in \[1e-06, 100000\] m, got "
                          r"1000000\.0"),
        (1e-7, r"d\[0\] \(edge \(0, 1\)\) must be in \[1e-06, 100000\] m, got 1e-07"),
    ],
)
def test_out_of_range_distances_are_rejected(d, match):
    assert D_RANGE == (1e-6, 1e5)
    with pytest.raises(ValueError, match=match):
        scenario_from_distances(planar_agents(3), TRI, d)
    with pytest.raises(ValueError, match=match):
        validate_scenario(bare_scenario(3, TRI, d))


def test_validate_rejects_flexible_ring():
    """A 4-ring of planar agents flexes (rank 4 < 5), with or without a target shape."""
    match = r"scenario 'user': formation is not infinitesimally rigid: rank 4 < 5 = 8 free"
    with pytest.raises(ValueError, match=match):
        validate_scenario(bare_scenario(4, RING4, 5.0))
    with pytest.raises(ValueError, match=match):
        validate_scenario(bare_scenario(4, RING4, 5.0, q_star=SQUARE5))


def test_validate_rejects_disconnected_graph():
    two = [[0, 1], [0, 2], [1, 2], [3, 4], [3, 5], [4, 5]]
    q = np.vstack([SQUARE5[:3], SQUARE5[:3] + [20.0, 0, 0]])
    d = np.linalg.norm(q[np.array(two)[:, 0]] - q[np.array(two)[:, 1]], axis=1)
    for q_star in (None, q):
        with pytest.raises(ValueError, match=r"graph is not connected: 2 components "
                                             r"\[0, 1, 2\] and \[3, 4, 5\]"):
            validate_scenario(bare_scenario(6, two, d, q_star=q_star))
    with pytest.raises(ValueError, match=r"graph is not connected: 2 components \[0, 1, 2\] and "
                                         r"\[3\]"):
        validate_scenario(bare_scenario(4, TRI, 5.0))


def test_validate_rejects_unrealisable_triangle():
    match = (r"not realizable: triangle inequality fails on agents \(0, 1, 2\): d\[2\] = 5 > "
             r"d\[0\] \+ d\[1\] = 2 m")
    with pytest.raises(ValueError, match=match):
        validate_scenario(bare_scenario(3, TRI, [1.0, 1.0, 5.0]))
    with pytest.raises(ValueError, match=match):
        scenario_from_distances(planar_agents(3), TRI, [1.0, 1.0, 5.0])


def test_validate_rejects_wrong_target_shape():
    bad = SQUARE5.copy()
    bad[2] += [0.5, 0, 0]
    edges = RING4 + [[0, 2]]
    d = [5.0, 5.0, 5.0, 5.0, 5.0 * np.sqrt(2.0)]
    with pytest.raises(ValueError, match=r"q_star does not realise the distances: "
                                         r"\|q\*_2 - q\*_3\| = 5\.5 m but d\[2\] = 5 m"):
        validate_scenario(bare_scenario(4, edges, d, q_star=bad))
    lifted = SQUARE5 + [0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match=r"q_star\[0, 2\] = 1\.0 but agent 0 is planar"):
        validate_scenario(bare_scenario(4, edges, d, q_star=lifted))
    sc = bare_scenario(4, edges, d, q_star=SQUARE5)
    assert validate_scenario(sc) is sc
    with pytest.raises(TypeError, match=r"scenario must be a Scenario, got str"):
        validate_scenario("square")


PRESET_NAMES = ["paper_tetrahedron", "triangle", "square", "hexagon", "octahedron",
                "random_10", "random_40"]


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_pass_validate_scenario(name):
    sc = make_scenario(name)
    assert validate_scenario(sc) is sc
    assert validate_scenario(validate_scenario(sc)) is sc  # idempotent
    assert check_rigid(sc) is sc
    assert validate_scenario(sc.replace(q_star=None)) is not None  # realisable from d alone
    if name in ("paper_tetrahedron", "triangle", "square", "hexagon", "octahedron"):
        best = min(_elapsed(validate_scenario, sc) for _ in range(10))
        assert best < 5e-3, f"validate_scenario({name}) took {best * 1e3:.2f} ms"


def _elapsed(f, *args) -> float:
    t0 = time.perf_counter()
    f(*args)
    return time.perf_counter() - t0


def test_large_random_formation_skips_the_svd():
    """Above 300 agents only the cheap checks run (connectivity, range, q_star distances)."""
    sc = make_scenario("random_400")
    assert min(_elapsed(validate_scenario, sc) for _ in range(3)) < 0.1
    keep = (sc.formation.edges != 399).all(axis=1)
    cut = sc.replace(formation=Formation(edges=sc.formation.edges[keep],
                                         d=sc.formation.d[keep], K=1.0))
    with pytest.raises(ValueError, match=r"graph is not connected: 2 components \[0, 1, 2, .*"
                                         r"\(399 agents\)\] and \[399\]"):
        validate_scenario(cut)


@settings(max_examples=25, deadline=None)
@given(log_s=st.floats(-4.0, 4.0), which=st.sampled_from(["triangle", "paper_tetrahedron"]))
@example(log_s=-4.0, which="paper_tetrahedron")
@example(log_s=-4.0, which="triangle")
@example(log_s=4.0, which="paper_tetrahedron")
def test_scaled_preset_shape_keeps_verdict_and_is_realisable(log_s, which):
    """Scaling a preset's target shape by s in [1e-4, 1e4] changes neither the rigidity verdict
    nor realisability."""
    s = 10.0**log_s
    base = make_scenario(which)
    q = s * base.q_star
    edges, planar = base.formation.edges, base.agents.planar
    r0, r1 = rigidity_report(base.q_star, edges, planar), rigidity_report(q, edges, planar)
    assert (r0.rigid, r0.rank, r0.minimally_rigid) == (r1.rigid, r1.rank, r1.minimally_rigid)
    assert r1.s_rel == pytest.approx(r0.s_rel, rel=1e-9)
    formation = Formation.from_shape(q, edges, K=base.formation.K)
    scaled = base.replace(formation=formation, q0=s * base.q0, q_star=q)
    assert validate_scenario(scaled) is scaled
    assert validate_scenario(scaled.replace(q_star=None)) is not None
    q_r, res = graph.realize(edges, formation.d, planar, base.n_agents, seed=0)
    assert res <= graph.REALIZE_TOL * formation.d.max()
    sc = scenario_from_distances(base.agents, edges, formation.d, K=base.formation.K)
    assert rigidity_report(sc.q_star, edges, planar).rigid == r0.rigid


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan"), float("inf")])
def test_simulate_rejects_bad_record_dt(bad):
    from formation_env.core import paper_tetrahedron, simulate

    with pytest.raises(ValueError, match=r"record_dt must be None or a finite number > 0, got"):
        simulate(paper_tetrahedron(), "zero", t_final=0.01, dt=1e-3, record_dt=bad)
