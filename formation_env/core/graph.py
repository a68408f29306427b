"""Graph and rigidity maths for formations of planar and free point-mass agents.

Notation follows the paper (Rosa & Jayawardhana, L-CSS 2023) and ``docs/model.md``:

* ``N`` agents with positions :math:`q_i \\in \\mathbb{R}^3`, stacked as ``q`` of shape
  ``(N, 3)``. A *planar* agent lives in the plane :math:`z = 0` and has :math:`n_i = 2` free
  coordinates (x, y); a *free* agent has :math:`n_i = 3`.
* An undirected graph with ``E`` edges given as an int array ``edges`` of shape ``(E, 2)``; edge
  ``k = (i, j)`` defines the relative position :math:`z_k = q_i - q_j`, i.e. column ``k`` of the
  incidence matrix :math:`B` has ``+1`` at ``i`` and ``-1`` at ``j``.
* The rigidity matrix :math:`R(z) = D_z^T \\bar B^T` restricted to the agents' free coordinates,
  the number :math:`T` of trivial motions (infinitesimal rigid motions that keep every planar
  agent in its plane) and the rank test :math:`\\operatorname{rank} R = \\sum_i n_i - T`.
* Desired distances :math:`d_k > 0`, one per edge.

Everything here is a pure numpy function; invalid input raises ``ValueError`` naming the argument
and the offending value.

Tolerances are relative and scale-invariant: :func:`realize` solves the problem for the
normalised distances :math:`d / \\max d` and :func:`rigidity_report` works on centred positions
divided by their RMS spread. The rank test counts singular values above
``RANK_TOL * s_max``; ``RANK_TOL`` equals the default realisation tolerance ``REALIZE_TOL``, so a
shape that is only degenerate-to-within-tolerance (e.g. a "triangle" with d = [1, 1, 2]) is not
reported as rigid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

__all__ = [
    "RANK_TOL",
    "REALIZE_TOL",
    "RigidityReport",
    "connected_components",
    "edge_vectors",
    "free_mask",
    "henneberg",
    "incidence_matrix",
    "is_infinitesimally_rigid",
    "is_realizable",
    "n_trivial_motions",
    "realize",
    "rigidity_matrix",
    "rigidity_report",
]

_E_Z = np.array([0.0, 0.0, 1.0])
_PLANAR_Z_TOL = 1e-9
"""Planar agents must satisfy ``|q[i, 2]| <= _PLANAR_Z_TOL * max(1, max|q|)``."""
_CHECK_MAX_AGENTS = 300
""":func:`henneberg` verifies its result with a full SVD only up to this many agents."""
_MOTION_TOL = 1e-9
REALIZE_TOL = 1e-6
"""Default relative realisation tolerance: ``max_k abs(|z_k| - d_k) <= REALIZE_TOL * max(d)``."""
RANK_TOL = REALIZE_TOL
"""Default relative rank tolerance of :func:`rigidity_report`: singular values of the rigidity
matrix (of the scale-normalised positions) above ``RANK_TOL * s_max`` count. It is as loose as
:data:`REALIZE_TOL` so that a realisation that is degenerate to within the realisation tolerance
(collinear, coplanar) is rejected rather than reported rigid; random Henneberg frameworks of up
to 300 agents have ``s_min / s_max`` above 1e-4."""
_PICK_MARGIN = 0.4
"""Least sine between a new edge row and the span of the rows chosen before it."""
_N_NEAR = 24
"""Nearest earlier agents considered as neighbours of a new agent in :func:`henneberg`."""


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------
def _agents_word(n: int) -> str:
    return f"is only {n} agent" if n == 1 else f"are only {n} agents"


def _as_n_agents(n_agents: int) -> int:
    if isinstance(n_agents, bool | np.bool_) or not isinstance(n_agents, int | np.integer):
        raise ValueError(f"n_agents must be an integer, got {n_agents!r}")
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    return int(n_agents)


def _as_edges(edges: ArrayLike, n_agents: int) -> NDArray[np.intp]:
    """Validate ``edges`` against ``n_agents`` and return it as an ``(E, 2)`` intp array."""
    e = np.asarray(edges)
    if e.size == 0 and e.ndim <= 2 and (e.ndim < 2 or e.shape[-1] in (0, 2)):
        return np.zeros((0, 2), dtype=np.intp)
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"edges must have shape (E, 2), got shape {e.shape}")
    if e.dtype == np.bool_ or not np.issubdtype(e.dtype, np.integer):
        raise ValueError(f"edges must be an integer array, got dtype {e.dtype}")
    e = e.astype(np.intp, copy=False)
    bad = np.flatnonzero(((e < 0) | (e >= n_agents)).any(axis=1))
    if bad.size:
        k = int(bad[0])
        i, j = (int(v) for v in e[k])
        a = i if not 0 <= i < n_agents else j
        if a < 0:
            raise ValueError(
                f"edges[{k}] = ({i}, {j}) names agent {a}; agent indices must lie in "
                f"[0, {n_agents})"
            )
        raise ValueError(
            f"edges[{k}] = ({i}, {j}) names agent {a} but there {_agents_word(n_agents)}"
        )
    loops = np.flatnonzero(e[:, 0] == e[:, 1])
    if loops.size:
        k = int(loops[0])
        raise ValueError(f"edges[{k}] = ({e[k, 0]}, {e[k, 1]}) is a self-loop (i == j)")
    key = np.minimum(e[:, 0], e[:, 1]) * n_agents + np.maximum(e[:, 0], e[:, 1])
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    dup = np.flatnonzero(first[inverse.ravel()] != np.arange(e.shape[0]))
    if dup.size:
        k = int(dup[0])
        k0 = int(first[inverse.ravel()[k]])
        raise ValueError(
            f"edges[{k}] = ({e[k, 0]}, {e[k, 1]}) duplicates edges[{k0}] = "
            f"({e[k0, 0]}, {e[k0, 1]}) (edges are undirected)"
        )
    return e


def _as_planar(planar: ArrayLike, n_agents: int | None = None) -> NDArray[np.bool_]:
    p = np.asarray(planar)
    if p.ndim != 1:
        raise ValueError(f"planar must be a 1-D bool array of shape (N,), got shape {p.shape}")
    if p.dtype != np.bool_:
        if p.size and not np.issubdtype(p.dtype, np.integer):
            raise ValueError(f"planar must be a bool array, got dtype {p.dtype}")
        bad = np.flatnonzero((p != 0) & (p != 1))
        if bad.size:
            raise ValueError(
                f"planar must be a bool array, got planar[{bad[0]}] = {p[bad[0]].item()!r}"
            )
        p = p.astype(bool)
    if n_agents is not None and p.shape[0] != n_agents:
        raise ValueError(f"planar has length {p.shape[0]} but there are {n_agents} agents")
    if p.shape[0] == 0:
        raise ValueError("planar is empty: a framework needs at least one agent")
    return p


def _as_q_planar(q: ArrayLike, planar: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Validate positions ``q`` (N, 3) and the planar mask (N,), including planar z == 0."""
    qa = np.asarray(q, dtype=float)
    if qa.ndim != 2 or qa.shape[1] != 3 or qa.shape[0] == 0:
        raise ValueError(f"q must have shape (N, 3) with N >= 1, got shape {qa.shape}")
    if not np.isfinite(qa).all():
        raise ValueError("q must be finite, got non-finite entries")
    p = _as_planar(planar)
    if p.shape[0] != qa.shape[0]:
        raise ValueError(
            f"planar has length {p.shape[0]} but q has {qa.shape[0]} rows (shape {qa.shape})"
        )
    tol = _PLANAR_Z_TOL * max(1.0, float(np.abs(qa).max()))
    off = np.flatnonzero(p & (np.abs(qa[:, 2]) > tol))
    if off.size:
        i = int(off[0])
        raise ValueError(
            f"q[{i}, 2] = {float(qa[i, 2])!r} but agent {i} is planar (needs z = 0)"
        )
    return qa, p


def _as_distances(d: ArrayLike, n_edges: int) -> NDArray[np.float64]:
    da = np.asarray(d, dtype=float)
    if da.ndim == 0:
        da = np.full(n_edges, float(da))
    if da.shape != (n_edges,):
        raise ValueError(f"d must have shape ({n_edges},) (one per edge), got shape {da.shape}")
    bad = np.flatnonzero(~(np.isfinite(da) & (da > 0)))
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f"d[{k}] = {float(da[k])!r}: desired distances must be finite and > 0"
        )
    return da


def _normalise(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Centre ``q`` and divide by its RMS spread (a no-op on the spread if all points coincide)."""
    qn = q - q.mean(axis=0)
    big = float(np.abs(qn).max(initial=0.0))
    if not big > 0:
        return qn
    if not 1e-150 < big < 1e150:
        qn = qn / big  # to O(1) first, so that the squares below neither overflow nor underflow
    return qn / float(np.sqrt((qn**2).sum(axis=1).mean()))


def _rank(a: NDArray[np.float64], tol: float | None = None) -> int:
    """SVD rank: singular values above ``tol * s_max`` (default ``max(a.shape) * eps``)."""
    if a.size == 0:
        return 0
    s = np.linalg.svd(a, compute_uv=False)
    if s[0] == 0.0:
        return 0
    rtol = max(a.shape) * np.finfo(float).eps if tol is None else tol
    return int(np.count_nonzero(s > rtol * s[0]))


# --------------------------------------------------------------------------------------------
# graph maps
# --------------------------------------------------------------------------------------------
def incidence_matrix(edges: ArrayLike, n_agents: int) -> NDArray[np.float64]:
    """Incidence matrix :math:`B` of the oriented graph.

    Parameters
    ----------
    edges : array_like of int, shape (E, 2)
        Edge ``k = (i, j)`` with ``i != j``; no duplicates (in either orientation).
    n_agents : int
        Number of agents ``N``.

    Returns
    -------
    B : ndarray, shape (N, E)
        ``B[i, k] = +1``, ``B[j, k] = -1``, zero elsewhere, so that :math:`z = B^T q`.
    """
    n = _as_n_agents(n_agents)
    e = _as_edges(edges, n)
    B = np.zeros((n, e.shape[0]))
    cols = np.arange(e.shape[0])
    B[e[:, 0], cols] = 1.0
    B[e[:, 1], cols] = -1.0
    return B


def edge_vectors(q: ArrayLike, edges: ArrayLike) -> NDArray[np.float64]:
    """Relative positions :math:`z_k = q_i - q_j` of every edge.

    Parameters
    ----------
    q : array_like, shape (..., N, 3)
        Positions, with any leading batch dimensions.
    edges : array_like of int, shape (E, 2)

    Returns
    -------
    z : ndarray, shape (..., E, 3)
    """
    qa = np.asarray(q, dtype=float)
    if qa.ndim < 2 or qa.shape[-1] != 3 or qa.shape[-2] == 0:
        raise ValueError(f"q must have shape (..., N, 3) with N >= 1, got shape {qa.shape}")
    e = _as_edges(edges, qa.shape[-2])
    return qa[..., e[:, 0], :] - qa[..., e[:, 1], :]


def free_mask(planar: ArrayLike) -> NDArray[np.bool_]:
    """Which ambient coordinates of each agent are free.

    Parameters
    ----------
    planar : array_like of bool, shape (N,)

    Returns
    -------
    mask : ndarray of bool, shape (N, 3)
        ``[True, True, False]`` for a planar agent, ``[True, True, True]`` for a free one.
        ``q[mask]`` lists the free coordinates in the column order of :func:`rigidity_matrix`.
    """
    p = _as_planar(planar)
    mask = np.ones((p.shape[0], 3), dtype=bool)
    mask[:, 2] = ~p
    return mask


def rigidity_matrix(q: ArrayLike, edges: ArrayLike, planar: ArrayLike) -> NDArray[np.float64]:
    """Rigidity matrix :math:`R(z) = D_z^T \\bar B^T` restricted to the free coordinates.

    Row ``k`` is the gradient of :math:`\\tfrac12 \\|z_k\\|^2` with respect to the free
    coordinates: :math:`z_k^T` in agent ``i``'s columns and :math:`-z_k^T` in agent ``j``'s
    (planar agents drop their z column).

    Parameters
    ----------
    q : array_like, shape (N, 3)
        Positions; planar agents must have ``q[i, 2] == 0``.
    edges : array_like of int, shape (E, 2)
    planar : array_like of bool, shape (N,)

    Returns
    -------
    R : ndarray, shape (E, sum_i n_i)
        Columns are the agents' free coordinates in agent order (x, y for a planar agent,
        x, y, z for a free one), i.e. the order of ``q[free_mask(planar)]``.
    """
    qa, p = _as_q_planar(q, planar)
    e = _as_edges(edges, qa.shape[0])
    return _rigidity_matrix(qa, e, p)


def _rigidity_matrix(q: NDArray, e: NDArray, planar: NDArray) -> NDArray[np.float64]:
    fm = free_mask(planar)
    col = np.full(fm.shape, -1, dtype=np.intp)
    col[fm] = np.arange(int(fm.sum()))
    z = q[e[:, 0]] - q[e[:, 1]]
    R = np.zeros((e.shape[0], int(fm.sum())))
    rows = np.arange(e.shape[0])
    for end, sign in ((0, 1.0), (1, -1.0)):
        for axis in range(3):
            c = col[e[:, end], axis]
            ok = c >= 0
            R[rows[ok], c[ok]] = sign * z[ok, axis]
    return R


# --------------------------------------------------------------------------------------------
# trivial motions
# --------------------------------------------------------------------------------------------
def _constraint_rows(q: NDArray, planar: NDArray) -> NDArray[np.float64]:
    """Rows ``[e_z, q_i x e_z]`` of :math:`e_z \\cdot (v + w \\times q_i) = 0`, planar i."""
    qp = q[planar]
    rows = np.zeros((qp.shape[0], 6))
    rows[:, 2] = 1.0
    rows[:, 3] = qp[:, 1]
    rows[:, 4] = -qp[:, 0]
    return rows


def _null_space(a: NDArray, tol: float) -> tuple[NDArray[np.float64], int]:
    """Orthonormal basis (columns) of the null space of ``a`` (k x 6) and the rank of ``a``."""
    if a.shape[0] == 0:
        return np.eye(a.shape[1]), 0
    _, s, vt = np.linalg.svd(a)
    r = int(np.count_nonzero(s > tol * s[0])) if s[0] > 0 else 0
    return vt[r:].T, r


def _point_velocities(Z: NDArray, q: NDArray) -> NDArray[np.float64]:
    """Velocities ``v + w x q_i`` of rigid motions ``Z[:, c] = (v, w)``: shape (N, 3, c)."""
    v, w = Z[:3].T, Z[3:].T  # (c, 3)
    return (v[None, :, :] + np.cross(w[None, :, :], q[:, None, :])).transpose(0, 2, 1)


def _motion_counts(q: NDArray, planar: NDArray, tol: float) -> tuple[int, int]:
    """``(T, rank C)`` for validated ``q``, ``planar`` (see :func:`n_trivial_motions`)."""
    # The space of velocity fields is invariant under translation and scaling of the points
    # ((v, w) is just reparametrised), so normalise for a scale-free tolerance.
    qn = _normalise(q)
    Z, rank_c = _null_space(_constraint_rows(qn, planar), tol)
    vel = _point_velocities(Z, qn).reshape(-1, Z.shape[1])
    s = np.linalg.svd(vel, compute_uv=False)
    return int(np.count_nonzero(s > tol * s[0])), rank_c


def n_trivial_motions(q: ArrayLike, planar: ArrayLike, tol: float = _MOTION_TOL) -> int:
    """Number :math:`T` of independent trivial (rigid-body) motions of a mixed framework.

    :math:`T` is the dimension of the space of agent velocity fields
    :math:`\\dot q_i = v + w \\times q_i` generated by infinitesimal rigid motions
    :math:`(v, w) \\in \\mathbb{R}^6` that keep every planar agent in its plane,
    :math:`e_z \\cdot (v + w \\times q_i) = 0`. It is computed as the rank of the velocity map
    restricted to the null space of these constraints, so degenerate point sets are handled
    exactly: one free point 3, one planar point 2, two planar points 3, three or more
    non-collinear planar points 3, no planar agent and three non-collinear points 6, one planar
    and two free agents in general position 5.

    Parameters
    ----------
    q : array_like, shape (N, 3)
    planar : array_like of bool, shape (N,)
    tol : float, optional
        Relative singular-value tolerance (the points are centred and scaled first).

    Returns
    -------
    T : int
    """
    qa, p = _as_q_planar(q, planar)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be finite and > 0, got {tol}")
    return _motion_counts(qa, p, tol)[0]


# --------------------------------------------------------------------------------------------
# rigidity tests
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigidityReport:
    """Outcome of the mixed-dimension rank test :math:`\\operatorname{rank} R = \\sum n_i - T`.

    Attributes
    ----------
    n_coords : int
        :math:`\\sum_i n_i`, the number of free coordinates.
    n_trivial : int
        :math:`T`, see :func:`n_trivial_motions`.
    rank : int
        Numerical rank of :math:`R(z)`.
    n_edges : int
        :math:`|E|`.
    rigid : bool
        Infinitesimally rigid: ``rank == n_coords - n_trivial``.
    minimally_rigid : bool
        Rigid and every edge is needed: ``rigid and n_edges == rank``.
    message : str
        Human-readable summary of the test.
    s_rel : float
        Margin of the test: the ``n_required``-th singular value of :math:`R` over the largest
        (``1.0`` if nothing is required, ``0.0`` if :math:`R` has fewer singular values). The
        framework is rigid iff ``s_rel > tol``.
    tol : float
        The relative rank tolerance used.
    """

    n_coords: int
    n_trivial: int
    rank: int
    n_edges: int
    rigid: bool
    minimally_rigid: bool
    message: str
    s_rel: float = float("nan")
    tol: float = RANK_TOL

    @property
    def n_required(self) -> int:
        """Rank needed for rigidity, :math:`\\sum_i n_i - T`."""
        return self.n_coords - self.n_trivial

    @property
    def n_flexes(self) -> int:
        """Number of independent non-trivial infinitesimal motions (0 iff rigid)."""
        return self.n_required - self.rank

    @property
    def n_redundant(self) -> int:
        """Edges beyond the rank (``n_edges - rank``)."""
        return self.n_edges - self.rank


def _as_tol(tol: float | None) -> float:
    if tol is None:
        return RANK_TOL
    if isinstance(tol, bool) or not (np.isfinite(tol) and 0 < tol < 1):
        raise ValueError(f"tol must be a finite number in (0, 1), got {tol!r}")
    return float(tol)


def rigidity_report(q: ArrayLike, edges: ArrayLike, planar: ArrayLike,
                    tol: float | None = None) -> RigidityReport:
    """Run the mixed-dimension infinitesimal rigidity test and explain the result.

    The positions are centred and divided by their RMS spread first, so the verdict is
    invariant under translation and scaling. :math:`\\operatorname{rank} R` counts the singular
    values above ``tol * s_max``.

    Parameters
    ----------
    q : array_like, shape (N, 3)
    edges : array_like of int, shape (E, 2)
    planar : array_like of bool, shape (N,)
    tol : float, optional
        Relative SVD tolerance for the rank of :math:`R`; default :data:`RANK_TOL` (``1e-6``,
        the default realisation tolerance :data:`REALIZE_TOL`). It should be at least as loose as
        the tolerance to which ``q`` realises the desired distances: a shape that is degenerate
        to within that tolerance (a collinear triangle, a flattened tetrahedron) has a singular
        value of about that size and is reported as not rigid.

    Returns
    -------
    RigidityReport
    """
    qa, p = _as_q_planar(q, planar)
    e = _as_edges(edges, qa.shape[0])
    rtol = _as_tol(tol)
    qn = _normalise(qa)
    n_coords = int(2 * p.sum() + 3 * (~p).sum())
    T = _motion_counts(qa, p, _MOTION_TOL)[0]
    R = _rigidity_matrix(qn, e, p)
    required = n_coords - T
    if R.size:
        sv = np.linalg.svd(R, compute_uv=False)
        sv = sv / sv[0] if sv[0] > 0 else sv
    else:
        sv = np.zeros(0)
    rank = int(np.count_nonzero(sv > rtol))
    if required <= 0:
        s_rel = 1.0
    else:
        s_rel = float(sv[required - 1]) if required <= sv.size else 0.0
    n_edges = int(e.shape[0])
    rigid = rank == required
    minimal = rigid and n_edges == rank
    cmp = "=" if rigid else ("<" if rank < required else ">")
    head = (
        f"rank {rank} {cmp} {required} = {n_coords} free coordinates - {T} trivial motions: "
    )
    if not rigid:
        tail = "not infinitesimally rigid"
        if rank < required:
            tail += f" ({required - rank} non-trivial infinitesimal motion"
            tail += "s)" if required - rank > 1 else ")"
            if required <= sv.size and s_rel > 0:
                tail += (
                    f"; singular value {required} of R is {s_rel:.3g} x the largest, not above "
                    f"the rank tolerance {rtol:.3g} (the shape is degenerate to within "
                    f"tolerance, e.g. collinear or coplanar)"
                )
            elif required > sv.size:
                tail += f"; only {n_edges} edge{'s' if n_edges != 1 else ''} for rank {required}"
    elif minimal:
        tail = f"infinitesimally rigid, minimally ({n_edges} edges)"
    else:
        extra = n_edges - rank
        tail = f"infinitesimally rigid, {extra} redundant edge{'s' if extra > 1 else ''}"
    return RigidityReport(n_coords, T, rank, n_edges, rigid, minimal, head + tail, s_rel, rtol)


def is_infinitesimally_rigid(q: ArrayLike, edges: ArrayLike, planar: ArrayLike,
                             tol: float | None = None) -> bool:
    """Whether :math:`\\operatorname{rank} R(z) = \\sum_i n_i - T`.

    Parameters
    ----------
    q : array_like, shape (N, 3)
    edges : array_like of int, shape (E, 2)
    planar : array_like of bool, shape (N,)
    tol : float, optional
        Relative SVD tolerance: singular values of the rigidity matrix of the scale-normalised
        positions above ``tol * s_max`` count; default :data:`RANK_TOL`
        (see :func:`rigidity_report`).

    Returns
    -------
    bool
    """
    return rigidity_report(q, edges, planar, tol=tol).rigid


def connected_components(edges: ArrayLike, n_agents: int) -> list[NDArray[np.intp]]:
    """Connected components of the undirected graph on agents ``0 .. n_agents - 1``.

    Parameters
    ----------
    edges : array_like of int, shape (E, 2)
    n_agents : int

    Returns
    -------
    components : list of ndarray of intp
        Each component's agents in ascending order; components ordered by their smallest agent.
        An agent without edges is a component of its own.
    """
    n = _as_n_agents(n_agents)
    e = _as_edges(edges, n)
    parent = np.arange(n)

    def find(a: int) -> int:
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:  # path compression
            parent[a], a = root, parent[a]
        return root

    for i, j in e.tolist():
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(a) for a in range(n)], dtype=np.intp)
    order = np.argsort(roots, kind="stable")
    splits = np.flatnonzero(np.diff(roots[order])) + 1
    return [c.astype(np.intp) for c in np.split(order, splits)]


# --------------------------------------------------------------------------------------------
# realisation of desired distances
# --------------------------------------------------------------------------------------------
def realize(edges: ArrayLike, d: ArrayLike, planar: ArrayLike, n_agents: int, seed: int = 0,
            n_starts: int = 8, tol: float = REALIZE_TOL, q_init: ArrayLike | None = None,
            ) -> tuple[NDArray[np.float64], float]:
    """Find positions whose edge lengths match the desired distances :math:`d`.

    Minimises the stress :math:`\\sum_k (\\|z_k\\|^2 - \\hat d_k^2)^2` of the normalised
    distances :math:`\\hat d = d / \\max d` over the free coordinates only (planar agents keep
    :math:`z = 0`) with :func:`scipy.optimize.least_squares` (analytic Jacobian :math:`2R(z)`)
    from ``n_starts`` random starts drawn from ``np.random.default_rng(seed)``, then scales the
    result back by :math:`\\max d`; so the solver's absolute tolerances do not depend on the
    units and any finite :math:`d > 0` works. x, y and the z of free agents start uniform in
    :math:`[-s, s]`, :math:`s = \\bar{\\hat d} \\max(1, (N/4)^{1/3})`, so non-planar
    realisations are reachable. A given ``q_init`` is tried first, before the random starts.
    Stops early once a start reaches ``tol * max(d)``.

    Parameters
    ----------
    edges : array_like of int, shape (E, 2)
    d : array_like, shape (E,) or scalar
        Desired distances, finite and > 0.
    planar : array_like of bool, shape (N,)
    n_agents : int
    seed : int
    n_starts : int, >= 1
    tol : float
        Relative success tolerance (on ``max |\\|z_k\\| - d_k| / max(d)``).
    q_init : array_like, shape (N, 3), optional
        An extra first start (e.g. an initial condition near the intended shape); the z of
        planar agents is ignored. It does not change the random starts.

    Returns
    -------
    q : ndarray, shape (N, 3)
        Best positions found (smallest residual), in the units of ``d``.
    residual : float
        :math:`\\max_k |\\|z_k\\| - d_k|` at ``q``.
    """
    n = _as_n_agents(n_agents)
    p = _as_planar(planar, n)
    e = _as_edges(edges, n)
    dk = _as_distances(d, e.shape[0])
    if isinstance(n_starts, bool) or not isinstance(n_starts, int | np.integer) or n_starts < 1:
        raise ValueError(f"n_starts must be an integer >= 1, got {n_starts!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be finite and > 0, got {tol}")
    rng = np.random.default_rng(seed)
    fm = free_mask(p)
    scale = float(dk.max()) if dk.size else 1.0
    starts: list[NDArray | None] = [None] * int(n_starts)
    if q_init is not None:
        qi = np.asarray(q_init, dtype=float)
        if qi.shape != (n, 3) or not np.isfinite(qi).all():
            raise ValueError(f"q_init must be a finite ({n}, 3) array, got shape {qi.shape}")
        qi = qi.copy()
        qi[:, :2] -= qi[:, :2].mean(axis=0)  # shifting x, y keeps the planar agents planar
        starts.insert(0, qi[fm] / scale)
    dn = dk / scale
    d2 = dn**2
    s = (float(dn.mean()) if dn.size else 1.0) * max(1.0, (n / 4.0) ** (1.0 / 3.0))

    def unpack(x: NDArray) -> NDArray:
        q = np.zeros((n, 3))
        q[fm] = x
        return q

    def fun(x: NDArray) -> NDArray:
        z = edge_vectors(unpack(x), e)
        return (z**2).sum(axis=1) - d2

    def jac(x: NDArray) -> NDArray:
        return 2.0 * _rigidity_matrix(unpack(x), e, p)

    best_q, best_res = None, np.inf
    for x_given in starts:
        x0 = rng.uniform(-s, s, size=int(fm.sum())) if x_given is None else x_given
        if e.shape[0]:
            sol = least_squares(fun, x0, jac=jac, method="trf", ftol=1e-15, xtol=1e-15,
                                gtol=1e-15, max_nfev=200 * max(x0.size, 10))
            x = sol.x
        else:
            x = x0
        q = unpack(x)
        res = float(np.abs(np.linalg.norm(edge_vectors(q, e), axis=1) - dn).max(initial=0.0))
        if res < best_res:
            best_q, best_res = q, res
        if best_res <= tol:
            break
    assert best_q is not None
    # the residual in the units of d, computed on the normalised problem (no overflow of z^2)
    return best_q * scale, best_res * scale


def is_realizable(edges: ArrayLike, d: ArrayLike, planar: ArrayLike, n_agents: int,
                  seed: int = 0, n_starts: int = 8, tol: float = REALIZE_TOL) -> bool:
    """Whether :func:`realize` finds positions with ``residual <= tol * max(d)``.

    A numerical test: ``False`` means no start of :func:`realize` converged (e.g. K4 with all
    :math:`d_k = 5` has no planar realisation but has one with a free agent).

    Parameters
    ----------
    edges, d, planar, n_agents, seed, n_starts, tol
        As in :func:`realize`.

    Returns
    -------
    bool
    """
    _, res = realize(edges, d, planar, n_agents, seed=seed, n_starts=n_starts, tol=tol)
    dk = _as_distances(d, _as_edges(edges, _as_n_agents(n_agents)).shape[0])
    return bool(res <= tol * (float(dk.max()) if dk.size else 1.0))


# --------------------------------------------------------------------------------------------
# random minimally rigid frameworks
# --------------------------------------------------------------------------------------------
def _pick_neighbours(q_old: NDArray, p: NDArray, is_planar: bool, B_S: NDArray, k: int,
                     thr: float, n_near: int) -> list[int] | None:
    """Greedy nearest-first choice of ``k`` old agents whose edges to ``p`` add rank ``k``.

    The old framework is rigid, so its kernel is its trivial motions; a new row for edge
    (new, j) is independent of the old row space iff its reduced form
    ``[-z^T B_S, P_new z]`` is, where ``B_S`` spans the velocities at ``p`` of the old trivial
    motions and ``P_new`` keeps the new agent's free coordinates (``z = p - q_j``).
    """
    if k == 0:
        return []
    if k > q_old.shape[0]:
        return None
    dist2 = ((q_old - p) ** 2).sum(axis=1)
    m = min(n_near, dist2.size)
    if m < dist2.size:
        near = np.argpartition(dist2, m - 1)[:m]
        order = near[np.argsort(dist2[near], kind="stable")]
    else:
        order = np.argsort(dist2, kind="stable")
    z = p - q_old[order]
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    rows = np.concatenate([-z @ B_S, z[:, :2] if is_planar else z], axis=1)
    rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-300)
    basis: list[NDArray] = []
    chosen: list[int] = []
    for idx, r in zip(order, rows, strict=True):
        res = r.copy()
        for b in basis:
            res -= (res @ b) * b
        nr = float(np.linalg.norm(res))
        if nr >= thr:
            basis.append(res / nr)
            chosen.append(int(idx))
            if len(chosen) == k:
                return chosen
    return None


def henneberg(n_agents: int, planar: ArrayLike, seed: int = 0, box: float | None = None,
              check: bool = True, min_dist: float = 0.5,
              ) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Seeded random minimally infinitesimally rigid framework by Henneberg vertex additions.

    Agents are added in index order. Random positions are drawn first (x, y uniform in
    ``[0, L]``; planar z = 0; free z uniform in ``[1, 1 + H]``; all pairs at least ``min_dist``
    apart) and handed out, separately for planar and free agents, in order of distance from the
    centre of the box, so that the framework grows outwards and its edges stay local. Agent
    ``i`` is joined to
    :math:`k_i = (\\sum_{j \\le i} n_j - T_{\\le i}) - (\\sum_{j < i} n_j - T_{< i})` earlier
    agents, :math:`T_{\\le i}` being :func:`n_trivial_motions` of agents ``0..i``. The
    neighbours are the nearest earlier agents whose edges raise the rank of :math:`R` by
    exactly :math:`k_i` (checked on a small reduced matrix built from the old framework's
    trivial motions, with a conditioning margin), so by induction every prefix is minimally
    rigid and the total edge count is :math:`\\sum_i n_i - T`. This is a 0-extension in the
    usual all-planar and all-free cases; in mixed frameworks :math:`k_i` can exceed
    :math:`n_i` (e.g. a third planar agent after a free one needs 3 edges), which is handled
    the same way. Should a position admit no well-conditioned choice, it is jittered and
    retried. Cost is about linear in ``N`` (under a second for ``N = 1000``).

    Parameters
    ----------
    n_agents : int
    planar : array_like of bool, shape (N,)
        Any mix of planar and free agents.
    seed : int
        Seed for ``np.random.default_rng``; the result is a pure function of the arguments.
    box : float, optional
        Side ``L`` of the horizontal square. Default
        ``max(sqrt(2 N_planar), (2 N_free)^(1/3), 2)``, so the density stays bounded; the free
        agents' slab has height ``H = max(2, 2 N_free / L^2)``.
    check : bool
        Verify the result with :func:`rigidity_report` (one SVD) when ``N <= 300``; larger
        frameworks are never checked (cubic cost). Raises ``RuntimeError`` on failure.
    min_dist : float
        Minimum distance between any two agents.

    Returns
    -------
    q : ndarray, shape (N, 3)
    edges : ndarray of intp, shape (E, 2)
        Each row ``(i, j)`` has ``i < j``; rows sorted lexicographically.
    """
    n = _as_n_agents(n_agents)
    pl = _as_planar(planar, n)
    if box is not None and not (np.isfinite(box) and box > 0):
        raise ValueError(f"box must be finite and > 0, got {box}")
    if not (np.isfinite(min_dist) and min_dist > 0):
        raise ValueError(f"min_dist must be finite and > 0, got {min_dist}")
    rng = np.random.default_rng(seed)
    n_planar = int(pl.sum())
    n_free = n - n_planar
    L = float(box) if box is not None else max(np.sqrt(2.0 * n_planar),
                                               (2.0 * n_free) ** (1.0 / 3.0), 2.0)
    H = max(2.0, 2.0 * n_free / L**2)
    md2 = float(min_dist) ** 2
    centre = np.array([L / 2.0, L / 2.0, 1.0 + H / 2.0])

    def sample(is_planar: bool) -> NDArray[np.float64]:
        z = 0.0 if is_planar else rng.uniform(1.0, 1.0 + H)
        return np.array([rng.uniform(0.0, L), rng.uniform(0.0, L), z])

    # Pre-sample the planar and the free positions (min_dist apart) and hand them out in order
    # of distance from the centre, so the framework grows outwards and the nearest earlier
    # agents, hence the edges, stay local at every stage.
    pool = np.zeros((n, 3))
    for m in range(n):
        for _ in range(1000):
            cand = sample(bool(pl[m]))
            if m == 0 or ((pool[:m] - cand) ** 2).sum(axis=1).min() >= md2:
                break
        else:
            raise RuntimeError(
                f"henneberg: cannot fit {n} agents {min_dist} apart in box={L}; use a larger box"
            )
        pool[m] = cand
    planar_pool = pool[pl]
    free_pool = pool[~pl]
    planar_pool = planar_pool[np.argsort(
        np.linalg.norm(planar_pool[:, :2] - centre[:2], axis=1), kind="stable")]
    free_pool = free_pool[np.argsort(np.linalg.norm(free_pool - centre, axis=1), kind="stable")]
    next_planar = iter(planar_pool)
    next_free = iter(free_pool)

    q = np.zeros((n, 3))
    new_edges: list[tuple[int, int]] = []
    c_rows = np.zeros((0, 6))  # independent planar-constraint rows so far (at most 3)
    T_old = 0
    stable = False  # once T == 6 - rank C it only changes through rank C
    max_tries = 200
    for i in range(n):
        n_i = 2 if pl[i] else 3
        Z_old, _ = _null_space(c_rows, _MOTION_TOL)
        preferred = next(next_planar if pl[i] else next_free)
        for attempt in range(max_tries):
            # the pre-sampled position first, then ever wider jitters of it if it is unusable
            pos = preferred
            if attempt:
                pos = preferred + rng.normal(0.0, 0.5 * (1.0 + attempt / 20.0), size=3)
                pos[2] = 0.0 if pl[i] else np.clip(pos[2], 1.0, 1.0 + H)
            if i and ((q[:i] - pos) ** 2).sum(axis=1).min() < md2:
                continue
            c_new = c_rows
            if pl[i]:
                c_new = np.vstack([c_rows, _constraint_rows(pos[None], np.array([True]))])
            if stable:
                rank_c = _rank(c_new / np.linalg.norm(c_new, axis=1, keepdims=True),
                               _MOTION_TOL) if c_new.shape[0] else 0
                T_new = 6 - rank_c
            else:
                qq = np.vstack([q[:i], pos[None]])
                T_new, rank_c = _motion_counts(qq, pl[: i + 1], _MOTION_TOL)
            k = n_i - (T_new - T_old)
            if k < 0:
                continue
            vel = _point_velocities(Z_old, pos[None])[0]  # (3, dim Z)
            u, s, _ = np.linalg.svd(vel, full_matrices=False)
            B_S = u[:, : int(np.count_nonzero(s > _MOTION_TOL * s[0]))]
            thr = _PICK_MARGIN if attempt < max_tries // 2 else 1e-3
            # local candidates first; all earlier agents only once jittering did not help
            n_near = _N_NEAR if attempt < max_tries // 4 else i
            chosen = _pick_neighbours(q[:i], pos, bool(pl[i]), B_S, k, thr, n_near)
            if chosen is not None:
                break
        else:
            raise RuntimeError(
                f"henneberg: could not place agent {i} after {max_tries} tries "
                f"(box={L}, min_dist={min_dist}); use a larger box"
            )
        q[i] = pos
        new_edges.extend((j, i) for j in chosen)
        if pl[i] and c_rows.shape[0] < 3:
            # keep only independent constraint rows (the row space has dimension <= 3)
            cand = np.vstack([c_rows, c_new[-1:]])
            if _rank(cand / np.linalg.norm(cand, axis=1, keepdims=True), _MOTION_TOL) > \
                    c_rows.shape[0]:
                c_rows = cand
        T_old = T_new
        stable = stable or T_new == 6 - rank_c
    edges = np.array(new_edges, dtype=np.intp).reshape(-1, 2)
    edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))]
    if check and n <= _CHECK_MAX_AGENTS:
        rep = rigidity_report(q, edges, pl)
        if not rep.minimally_rigid:
            raise RuntimeError(f"henneberg produced a non-minimally-rigid framework: {rep.message}")
    return q, edges
