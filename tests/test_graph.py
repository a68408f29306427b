"""Tests of formation_env.core.graph: incidence, rigidity with mixed dimensions, realisation and
random Henneberg frameworks."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env.core import graph
from formation_env.core.graph import (
    RANK_TOL,
    REALIZE_TOL,
    RigidityReport,
    connected_components,
    edge_vectors,
    free_mask,
    henneberg,
    incidence_matrix,
    is_infinitesimally_rigid,
    is_realizable,
    n_trivial_motions,
    realize,
    rigidity_matrix,
    rigidity_report,
)

K4 = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
MIXED4 = np.array([True, True, True, False])


def tetrahedron(side: float = 5.0) -> np.ndarray:
    """Equilateral triangle of side ``side`` on z = 0 and the apex above its centroid."""
    a = np.pi / 2 + np.arange(3) * 2 * np.pi / 3
    tri = side / np.sqrt(3.0) * np.stack([np.cos(a), np.sin(a), np.zeros(3)], axis=1)
    return np.vstack([tri, [[0.0, 0.0, side * np.sqrt(2.0 / 3.0)]]])


def n_coords(planar) -> int:
    planar = np.asarray(planar, dtype=bool)
    return int(2 * planar.sum() + 3 * (~planar).sum())


def masks(n: int) -> dict[str, np.ndarray]:
    return {
        "planar": np.ones(n, dtype=bool),
        "free": np.zeros(n, dtype=bool),
        "mixed": np.arange(n) % 3 != 2,
    }


# ------------------------------------------------------------------------------------------
# incidence matrix, edge vectors, free mask
# ------------------------------------------------------------------------------------------
def test_incidence_matrix_columns():
    B = incidence_matrix(K4, 4)
    assert B.shape == (4, 6)
    for k, (i, j) in enumerate(K4):
        expected = np.zeros(4)
        expected[i], expected[j] = 1.0, -1.0
        np.testing.assert_array_equal(B[:, k], expected)
    np.testing.assert_array_equal(B.sum(axis=0), np.zeros(6))


def test_incidence_times_q_is_edge_vectors():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 3))
    B = incidence_matrix(K4, 4)
    np.testing.assert_allclose(B.T @ q, edge_vectors(q, K4), atol=1e-14)


def test_edge_vectors_batch_dims():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(2, 5, 4, 3))
    z = edge_vectors(q, K4)
    assert z.shape == (2, 5, 6, 3)
    B = incidence_matrix(K4, 4)
    np.testing.assert_allclose(z, np.einsum("ik,...id->...kd", B, q), atol=1e-14)


def test_free_mask():
    m = free_mask([True, False, True])
    np.testing.assert_array_equal(
        m, [[True, True, False], [True, True, True], [True, True, False]]
    )


# ------------------------------------------------------------------------------------------
# rigidity matrix
# ------------------------------------------------------------------------------------------
def test_rigidity_matrix_is_jacobian_of_half_squared_lengths():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(4, 3))
    q[MIXED4, 2] = 0.0
    R = rigidity_matrix(q, K4, MIXED4)
    assert R.shape == (6, 9)
    fm = free_mask(MIXED4)

    def f(x):
        qq = np.zeros((4, 3))
        qq[fm] = x
        return 0.5 * (edge_vectors(qq, K4) ** 2).sum(axis=1)

    x0, h = q[fm], 1e-6
    J = np.stack([(f(x0 + h * ei) - f(x0 - h * ei)) / (2 * h) for ei in np.eye(9)], axis=1)
    np.testing.assert_allclose(R, J, atol=1e-8)


def test_rigidity_matrix_all_free_is_Dz_T_Bbar_T():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(4, 3))
    z = edge_vectors(q, K4)
    Dz = np.zeros((18, 6))
    for k in range(6):
        Dz[3 * k: 3 * k + 3, k] = z[k]
    Bbar = np.kron(incidence_matrix(K4, 4), np.eye(3))
    np.testing.assert_allclose(rigidity_matrix(q, K4, np.zeros(4, bool)), Dz.T @ Bbar.T)


# ------------------------------------------------------------------------------------------
# trivial motions
# ------------------------------------------------------------------------------------------
TRI = np.array([[0.0, 0, 0], [4, 0, 0], [1, 3, 0]])


@pytest.mark.parametrize(
    ("q", "planar", "expected"),
    [
        pytest.param([[1.0, 2, 3]], [False], 3, id="one-free"),
        pytest.param([[1.0, 2, 0]], [True], 2, id="one-planar"),
        pytest.param([[0.0, 0, 0], [1, 2, 3]], [False, False], 5, id="two-free"),
        pytest.param([[0.0, 0, 0], [3, 1, 0]], [True, True], 3, id="two-planar"),
        pytest.param(TRI, [True] * 3, 3, id="three-planar"),
        pytest.param([[0.0, 0, 0], [1, 1, 0], [2, 2, 0]], [True] * 3, 3, id="collinear-planar"),
        pytest.param([[0.0, 0, 1], [1, 2, 3], [2, 4, 5]], [False] * 3, 5, id="collinear-free"),
        pytest.param(TRI + [0, 0, 2], [False] * 3, 6, id="three-free"),
        pytest.param([[0.0, 0, 0], [1, 2, 3], [-2, 1, 1]], [True, False, False], 5,
                     id="one-planar-two-free"),
        pytest.param([[0.0, 0, 0], [3, 1, 0], [1, 2, 3]], [True, True, False], 4,
                     id="two-planar-one-free"),
        pytest.param(tetrahedron(), MIXED4, 3, id="paper-3-planar-1-free"),
        pytest.param(tetrahedron() + [0, 0, 1], [False] * 4, 6, id="four-free"),
    ],
)
def test_n_trivial_motions(q, planar, expected):
    assert n_trivial_motions(np.array(q, dtype=float), planar) == expected


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 6),
    angle=st.floats(-np.pi, np.pi),
    scale=st.floats(1e-2, 1e2),
)
def test_trivial_motions_and_rigidity_invariant_under_planar_isometries(seed, n, angle, scale):
    """T and rank R are invariant under rotations about e_z, xy shifts and scaling."""
    rng = np.random.default_rng(seed)
    planar = rng.random(n) < 0.5
    q = rng.normal(size=(n, 3))
    q[planar, 2] = 0.0
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=int)
    edges = edges[rng.random(len(edges)) < 0.7].reshape(-1, 2)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    q2 = scale * (q @ rot.T + np.array([rng.normal(), rng.normal(), 0.0]))
    assert n_trivial_motions(q, planar) == n_trivial_motions(q2, planar)
    r1, r2 = rigidity_report(q, edges, planar), rigidity_report(q2, edges, planar)
    assert (r1.rank, r1.rigid) == (r2.rank, r2.rigid)


# ------------------------------------------------------------------------------------------
# rigidity tests
# ------------------------------------------------------------------------------------------
def test_paper_k4_mixed_is_minimally_rigid():
    rep = rigidity_report(tetrahedron(), K4, MIXED4)
    assert isinstance(rep, RigidityReport)
    assert (rep.n_coords, rep.n_trivial, rep.rank, rep.n_edges) == (9, 3, 6, 6)
    assert rep.rigid and rep.minimally_rigid
    assert rep.n_required == 6 and rep.n_flexes == 0 and rep.n_redundant == 0
    assert "9 free coordinates - 3 trivial motions" in rep.message
    assert is_infinitesimally_rigid(tetrahedron(), K4, MIXED4)


def test_k4_all_planar_is_rigid_but_redundant():
    q = np.array([[0.0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]])
    rep = rigidity_report(q, K4, [True] * 4)
    assert (rep.n_coords, rep.n_trivial, rep.rank) == (8, 3, 5)
    assert rep.rigid and not rep.minimally_rigid
    assert "1 redundant edge" in rep.message


SQUARE = 5.0 * np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
RING = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])


def test_square_without_diagonal_is_flexible():
    rep = rigidity_report(SQUARE, RING, [True] * 4)
    assert (rep.rank, rep.n_coords, rep.n_trivial) == (4, 8, 3)
    assert not rep.rigid and not rep.minimally_rigid
    assert not is_infinitesimally_rigid(SQUARE, RING, [True] * 4)
    assert rep.message.startswith(
        "rank 4 < 5 = 8 free coordinates - 3 trivial motions: not infinitesimally rigid"
    )


def test_square_with_diagonal_is_minimally_rigid():
    edges = np.vstack([RING, [[0, 2]]])
    rep = rigidity_report(SQUARE, edges, [True] * 4)
    assert (rep.rank, rep.n_edges) == (5, 5)
    assert rep.rigid and rep.minimally_rigid


def test_degenerate_triangle_is_not_rigid():
    q = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    assert not is_infinitesimally_rigid(q, [[0, 1], [1, 2], [0, 2]], [True] * 3)


def test_k4_mixed_flattened_is_not_rigid():
    """Agent 4 in the plane of the others: its vertical motion is a flex."""
    q = tetrahedron()
    q[3, 2] = 0.0
    rep = rigidity_report(q, K4, MIXED4)
    assert not rep.rigid and rep.rank == 5 and rep.n_flexes == 1


# ------------------------------------------------------------------------------------------
# realisation
# ------------------------------------------------------------------------------------------
def test_k4_all_planar_d5_is_unrealizable():
    q, res = realize(K4, np.full(6, 5.0), [True] * 4, 4, seed=0)
    assert res > 0.1
    np.testing.assert_array_equal(q[:, 2], 0.0)
    assert not is_realizable(K4, np.full(6, 5.0), [True] * 4, 4)


def test_k4_mixed_d5_is_realizable_as_tetrahedron():
    q, res = realize(K4, np.full(6, 5.0), MIXED4, 4, seed=0)
    assert res < 1e-6 * 5.0
    np.testing.assert_array_equal(q[:3, 2], 0.0)
    assert abs(q[3, 2]) == pytest.approx(5.0 * np.sqrt(2.0 / 3.0), rel=1e-6)
    np.testing.assert_allclose(np.linalg.norm(edge_vectors(q, K4), axis=1), 5.0, rtol=1e-6)
    assert is_realizable(K4, 5.0, MIXED4, 4)


def test_realize_recovers_random_framework_and_is_seeded():
    q0, edges = henneberg(7, np.arange(7) % 2 == 0, seed=3)
    d = np.linalg.norm(edge_vectors(q0, edges), axis=1)
    q1, res1 = realize(edges, d, np.arange(7) % 2 == 0, 7, seed=5)
    q2, res2 = realize(edges, d, np.arange(7) % 2 == 0, 7, seed=5)
    assert res1 < 1e-6 * d.max()
    np.testing.assert_array_equal(q1, q2)
    assert res1 == res2


# ------------------------------------------------------------------------------------------
# tolerances: rank test vs realisation, scale invariance
# ------------------------------------------------------------------------------------------
TRI_EDGES = np.array([[0, 1], [0, 2], [1, 2]])


def test_rank_tolerance_is_at_least_the_realisation_tolerance():
    assert RANK_TOL >= REALIZE_TOL


def test_collinear_triangle_realisation_is_not_rigid():
    """d = [1, 1, 2] is realisable only collinear: the realised shape must not count as rigid."""
    q, res = realize(TRI_EDGES, [1.0, 1.0, 2.0], [True] * 3, 3, seed=0)
    assert res <= REALIZE_TOL * 2.0
    rep = rigidity_report(q, TRI_EDGES, [True] * 3)
    assert not rep.rigid and not rep.minimally_rigid
    assert rep.rank == 2 and rep.n_flexes == 1
    assert rep.s_rel < RANK_TOL
    assert "not infinitesimally rigid" in rep.message
    assert "rank tolerance" in rep.message
    assert not is_infinitesimally_rigid(q, TRI_EDGES, [True] * 3)


@pytest.mark.parametrize("side", [1e-5, 1e-6, 1.0, 1e5, 1e200])
def test_realize_is_scale_invariant(side):
    """The solver works on d / max(d): tiny and huge (even 1e200) equilateral triangles."""
    q, res = realize(TRI_EDGES, side, [True] * 3, 3, seed=0)
    assert np.isfinite(q).all()
    assert res <= REALIZE_TOL * side
    np.testing.assert_allclose(np.linalg.norm(edge_vectors(q / side, TRI_EDGES), axis=1), 1.0,
                               rtol=REALIZE_TOL)
    np.testing.assert_array_equal(q[:, 2], 0.0)
    assert is_realizable(TRI_EDGES, side, [True] * 3, 3)
    assert rigidity_report(q, TRI_EDGES, [True] * 3).minimally_rigid


def test_connected_components():
    two = [[0, 1], [1, 2], [0, 2], [3, 4], [4, 5], [3, 5]]
    comps = connected_components(two, 6)
    assert [c.tolist() for c in comps] == [[0, 1, 2], [3, 4, 5]]
    comps = connected_components([[4, 2], [0, 3]], 5)
    assert [c.tolist() for c in comps] == [[0, 3], [1], [2, 4]]
    assert [c.tolist() for c in connected_components(K4, 4)] == [[0, 1, 2, 3]]


# ------------------------------------------------------------------------------------------
# Henneberg frameworks
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["planar", "free", "mixed"])
@pytest.mark.parametrize("n", [5, 12, 30])
def test_henneberg_minimally_rigid_and_seeded(kind, n):
    planar = masks(n)[kind]
    frameworks = []
    for seed in range(5):
        q, edges = henneberg(n, planar, seed=seed)
        assert q.shape == (n, 3) and edges.shape[1] == 2
        assert np.issubdtype(edges.dtype, np.integer)
        np.testing.assert_array_equal(q[planar, 2], 0.0)
        assert (q[~planar, 2] >= 1.0).all()
        assert (edges[:, 0] < edges[:, 1]).all()
        assert np.array_equal(edges, edges[np.lexsort((edges[:, 1], edges[:, 0]))])
        assert len({tuple(e) for e in edges}) == len(edges)
        rep = rigidity_report(q, edges, planar)
        assert rep.rigid and rep.minimally_rigid, rep.message
        assert rep.n_edges == n_coords(planar) - n_trivial_motions(q, planar)
        dist = np.linalg.norm(q[:, None] - q[None], axis=-1)[np.triu_indices(n, 1)]
        assert dist.min() >= 0.5
        q2, edges2 = henneberg(n, planar, seed=seed)
        np.testing.assert_array_equal(q, q2)
        np.testing.assert_array_equal(edges, edges2)
        frameworks.append(q)
    for a in range(5):
        for b in range(a + 1, 5):
            assert not np.allclose(frameworks[a], frameworks[b])


@pytest.mark.parametrize(
    "planar",
    [[False, True, True, True], [True, False, True, False, True], [False, False, True, True, True],
     [True], [False], [True, False], [False, True, True, True, True, True]],
    ids=str,
)
def test_henneberg_awkward_orders(planar):
    """Vertex additions where the edge count differs from n_i (e.g. FPPP needs 3 edges)."""
    planar = np.array(planar)
    q, edges = henneberg(len(planar), planar, seed=1)
    rep = rigidity_report(q, edges, planar)
    assert rep.minimally_rigid, rep.message
    assert rep.n_edges == n_coords(planar) - n_trivial_motions(q, planar)


def test_henneberg_fpp_p_is_k4():
    _, edges = henneberg(4, [False, True, True, True], seed=0)
    np.testing.assert_array_equal(edges, K4)


def test_henneberg_1000_mixed_is_fast_and_counts_edges():
    n = 1000
    planar = masks(n)["mixed"]
    t0 = time.perf_counter()
    q, edges = henneberg(n, planar, seed=0, check=False)
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0
    assert edges.shape == (n_coords(planar) - n_trivial_motions(q, planar), 2)
    assert edges.shape[0] == 2 * 667 + 3 * 333 - 3
    lengths = np.linalg.norm(edge_vectors(q, edges), axis=1)
    assert lengths.max() < 10.0  # edges are local
    assert len({tuple(e) for e in edges}) == len(edges)


def test_henneberg_box_sets_scale():
    q, _ = henneberg(10, np.ones(10, bool), seed=0, box=100.0)
    assert np.ptp(q[:, :2]) > 10.0


# ------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edges", "match"),
    [
        ([[0, 1], [1, 2], [2, 3], [2, 7]], r"edges\[3\] = \(2, 7\) names agent 7 but there are "
                                           r"only 4 agents"),
        ([[0, 1], [-1, 2]], r"edges\[1\] = \(-1, 2\) names agent -1"),
        ([[0, 1], [1, 1]], r"edges\[1\] = \(1, 1\) is a self-loop"),
        ([[0, 1], [1, 2], [1, 0]], r"edges\[2\] = \(1, 0\) duplicates edges\[0\] = \(0, 1\)"),
        ([[0, 1], [0, 1]], r"edges\[1\] = \(0, 1\) duplicates edges\[0\]"),
        ([[0, 1, 2]], r"edges must have shape \(E, 2\), got shape \(1, 3\)"),
        ([[0.0, 1.0]], r"edges must be an integer array, got dtype float64"),
    ],
)
def test_bad_edges(edges, match):
    with pytest.raises(ValueError, match=match):
        incidence_matrix(edges, 4)
    with pytest.raises(ValueError, match=match):
        rigidity_matrix(tetrahedron(), edges, MIXED4)


def test_bad_distances():
    with pytest.raises(ValueError, match=r"d\[2\] = 0\.0: desired distances must be"):
        realize(K4, [5, 5, 0, 5, 5, 5], MIXED4, 4)
    with pytest.raises(ValueError, match=r"d\[0\] = -1\.0"):
        is_realizable(K4, [-1, 5, 5, 5, 5, 5], MIXED4, 4)
    with pytest.raises(ValueError, match=r"d must have shape \(6,\) \(one per edge\), got shape "
                                         r"\(5,\)"):
        realize(K4, np.full(5, 5.0), MIXED4, 4)


def test_bad_positions_and_masks():
    with pytest.raises(ValueError, match=r"q must have shape \(N, 3\).*got shape \(4, 2\)"):
        rigidity_matrix(np.zeros((4, 2)), K4, MIXED4)
    with pytest.raises(ValueError, match=r"planar has length 3 but q has 4 rows"):
        n_trivial_motions(tetrahedron(), [True, True, True])
    q = tetrahedron()
    q[1, 2] = 0.25
    with pytest.raises(ValueError, match=r"q\[1, 2\] = 0\.25 but agent 1 is planar"):
        rigidity_report(q, K4, MIXED4)
    with pytest.raises(ValueError, match=r"planar must be a bool array, got planar\[1\] = 2"):
        free_mask([0, 2, 1])
    with pytest.raises(ValueError, match=r"planar has length 3 but there are 4 agents"):
        realize(K4, 5.0, [True] * 3, 4)
    with pytest.raises(ValueError, match=r"edges\[0\] = \(0, 1\) names agent 1 but there is "
                                         r"only 1 agent"):
        edge_vectors(np.zeros((1, 3)), [[0, 1]])


def test_bad_scalars():
    with pytest.raises(ValueError, match=r"n_agents must be >= 1, got 0"):
        incidence_matrix(np.zeros((0, 2), int), 0)
    with pytest.raises(ValueError, match=r"n_agents must be an integer, got 2\.5"):
        henneberg(2.5, [True, True])
    with pytest.raises(ValueError, match=r"box must be finite and > 0, got -1"):
        henneberg(3, [True] * 3, box=-1.0)
    with pytest.raises(ValueError, match=r"n_starts must be an integer >= 1, got 0"):
        realize(K4, 5.0, MIXED4, 4, n_starts=0)


def test_empty_edge_set():
    B = incidence_matrix([], 3)
    assert B.shape == (3, 0)
    rep = rigidity_report(TRI, np.zeros((0, 2), int), [True] * 3)
    assert rep.rank == 0 and not rep.rigid
    assert rigidity_report([[1.0, 2.0, 0.0]], [], [True]).minimally_rigid


def test_module_exports():
    for name in graph.__all__:
        assert hasattr(graph, name)
