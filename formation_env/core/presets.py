"""Scenario presets: the paper's Section V and a few classic rigid formations.

Every preset returns a :class:`~formation_env.core.params.Scenario` that has passed
:func:`validate_scenario`: connected graph, sane distances realised by the target shape (planar
agents on z = 0) and infinitesimal rigidity there.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import graph
from .params import AgentParams, Formation, Scenario

G_EARTH = 9.8
"""Gravity used by the paper (Table I), m/s^2."""

D_RANGE = (1e-6, 1e5)
"""Accepted desired distances :math:`d_k` in m (inclusive). The upper bound keeps a formation an
order of magnitude inside the env's state limit (episodes end once any :math:`|q|, |p| \\ge 10^6`)
and :math:`d^2`, :math:`d^{2\\ell}` far from overflow; the lower bound keeps
:math:`\\|z_k\\| = \\|q_i - q_j\\|` resolvable in double precision (rounding error below
1e-9 relative for agents within 1 m of the origin) and well above the solver's resolution."""

_FULL_CHECK_MAX_AGENTS = graph._CHECK_MAX_AGENTS
"""Above this many agents :func:`validate_scenario` skips the SVD-based checks (see there)."""


def _gravity(planar: np.ndarray, g: float) -> np.ndarray:
    out = np.zeros((planar.size, 3))
    out[~planar, 2] = g
    return out


def _fail(name: str, reason: str) -> ValueError:
    return ValueError(f"scenario {name!r}: {reason}")


def _check_tol(tol: float) -> None:
    if isinstance(tol, bool) or not (np.isfinite(tol) and 0 < tol < 1):
        raise ValueError(f"tol must be a finite number in (0, 1), got {tol!r}")


def _check_distance_range(name: str, formation: Formation) -> None:
    lo, hi = D_RANGE
    d = formation.d
    bad = np.flatnonzero(~((d >= lo) & (d <= hi)))
    if bad.size:
        k = int(bad[0])
        i, j = (int(v) for v in formation.edges[k])
        raise _fail(name, f"d[{k}] (edge ({i}, {j})) must be in [{lo:g}, {hi:g}] m, "
                          f"got {float(d[k])!r}")


def _components_text(components: list[np.ndarray], max_shown: int = 4,
                     max_agents: int = 12) -> str:
    def one(c: np.ndarray) -> str:
        items = [str(int(a)) for a in c[:max_agents]]
        if c.size > max_agents:
            items.append(f"... ({c.size} agents)")
        return "[" + ", ".join(items) + "]"

    shown = [one(c) for c in components[:max_shown]]
    if len(components) > max_shown:
        shown.append(f"{len(components) - max_shown} more")
    return ", ".join(shown[:-1]) + " and " + shown[-1]


def _check_graph(name: str, formation: Formation, n: int) -> np.ndarray:
    try:
        edges = graph._as_edges(formation.edges, n)
    except ValueError as exc:
        raise _fail(name, f"Formation.{exc}") from None
    comps = graph.connected_components(edges, n)
    if len(comps) > 1:
        raise _fail(name, f"graph is not connected: {len(comps)} components "
                          f"{_components_text(comps)}")
    return edges


def _check_triangles(name: str, edges: np.ndarray, d: np.ndarray, tol: float) -> None:
    """Every 3-cycle of the graph must satisfy the triangle inequality (to ``tol * max(d)``)."""
    slack = tol * float(d.max())
    index = {}
    nbrs: dict[int, set[int]] = {}
    for k, (i, j) in enumerate(edges.tolist()):
        index[(i, j)] = index[(j, i)] = k
        nbrs.setdefault(i, set()).add(j)
        nbrs.setdefault(j, set()).add(i)
    for (i, j), k in index.items():
        if i > j:
            continue
        for m in sorted(nbrs[i] & nbrs[j]):
            k1, k2 = index[(i, m)], index[(j, m)]
            if d[k] > d[k1] + d[k2] + slack:
                a, b, c = sorted((i, j, m))
                raise _fail(
                    name,
                    f"distances are not realizable: triangle inequality fails on agents "
                    f"({a}, {b}, {c}): d[{k}] = {float(d[k]):.6g} > d[{k1}] + d[{k2}] = "
                    f"{float(d[k1] + d[k2]):.6g} m",
                )


def _check_shape(name: str, q_star: np.ndarray, edges: np.ndarray, d: np.ndarray,
                 planar: np.ndarray, tol: float) -> np.ndarray:
    """``q_star`` must realise ``d`` to ``tol * max(d)`` with planar agents on z = 0."""
    q = np.array(q_star, dtype=np.float64)
    slack = tol * float(d.max())
    if not np.isfinite(q).all():
        raise _fail(name, "q_star must be finite")
    off = np.flatnonzero(planar & ~(np.abs(q[:, 2]) <= slack))
    if off.size:
        i = int(off[0])
        raise _fail(name, f"q_star[{i}, 2] = {float(q[i, 2])!r} but agent {i} is planar "
                          f"(needs z = 0)")
    q[planar, 2] = 0.0
    lengths = np.linalg.norm(q[edges[:, 0]] - q[edges[:, 1]], axis=1)
    err = np.abs(lengths - d)
    k = int(np.argmax(err))
    if not err[k] <= slack:
        i, j = (int(v) for v in edges[k])
        raise _fail(
            name,
            f"q_star does not realise the distances: |q*_{i} - q*_{j}| = {float(lengths[k]):.6g}"
            f" m but d[{k}] = {float(d[k]):.6g} m (error {float(err[k]):.3g} m > tol * max(d) = "
            f"{slack:.3g} m)",
        )
    return q


def _realise(name: str, edges: np.ndarray, d: np.ndarray, planar: np.ndarray, n: int,
             tol: float, seed: int, q_init=None) -> np.ndarray:
    _check_triangles(name, edges, d, tol)
    q, residual = graph.realize(edges, d, planar, n, seed=seed, tol=tol, q_init=q_init)
    if not residual <= tol * float(d.max()):
        raise _fail(
            name,
            f"distances d = {d.tolist() if d.size <= 12 else '...'} with planar = "
            f"{planar.tolist() if planar.size <= 12 else '...'} are not realizable: best "
            f"residual {residual:.3g} m (> tol * max(d) = {tol * float(d.max()):.3g} m)",
        )
    return q


def _validate(name: str, agents: AgentParams, formation: Formation, q_star, *,
              tol: float, seed: int, full: bool | None, q_init=None) -> np.ndarray | None:
    """The checks of :func:`validate_scenario`; returns the shape used (None if skipped)."""
    _check_tol(tol)
    n = agents.n_agents
    planar = agents.planar
    edges = _check_graph(name, formation, n)
    _check_distance_range(name, formation)
    d = formation.d
    if full is None:
        full = n <= _FULL_CHECK_MAX_AGENTS
    if q_star is not None:
        q = _check_shape(name, q_star, edges, d, planar, tol)
    elif full:
        q = _realise(name, edges, d, planar, n, tol, seed, q_init)
    else:
        _check_triangles(name, edges, d, tol)
        return None
    if full:
        rep = graph.rigidity_report(q, edges, planar, tol=max(tol, graph.RANK_TOL))
        if not rep.rigid:
            hint = "" if q_star is not None else (
                " (at the shape found by graph.realize; pass q_star if another realisation of "
                "these distances is meant)")
            raise _fail(name, f"formation is not infinitesimally rigid: {rep.message}{hint}")
    return q


def validate_scenario(scenario: Scenario, *, tol: float = graph.REALIZE_TOL, seed: int = 0,
                      full: bool | None = None) -> Scenario:
    """Check that a scenario's formation is well posed; return the scenario itself unchanged.

    Every preset and :func:`scenario_from_distances` go through this function. It raises
    ``ValueError("scenario '<name>': <reason>")`` unless

    1. every edge names a valid agent (no self-loops, no duplicates) and the graph connects all
       agents (``graph is not connected: 2 components [0, 1, 2] and [3, 4, 5]``);
    2. every desired distance lies in :data:`D_RANGE` (``d[k] (edge (i, j)) must be in ...``);
    3. the distances are realisable with planar agents on z = 0: if ``scenario.q_star`` is
       given, :math:`|\\|q^*_i - q^*_j\\| - d_k| \\le` ``tol * max(d)`` for every edge and
       planar agents have :math:`|q^*_{i,z}| \\le` ``tol * max(d)``; otherwise the triangle
       inequality must hold on every 3-cycle and :func:`graph.realize` (seeded by ``seed``) must
       reach a residual of at most ``tol * max(d)`` (``not realizable: ...``);
    4. the formation is infinitesimally rigid at that shape (:func:`graph.rigidity_report` with
       rank tolerance ``max(tol, graph.RANK_TOL)``, so the rank test is never stricter than the
       realisation; ``not infinitesimally rigid: ...``).

    All tolerances are relative, so the verdict does not depend on the length unit.

    Without ``q_star`` the realisation starts from ``scenario.q0`` first, then from seeded
    random starts; the verdict concerns the shape found (distances can have several
    realisations: those of the regular octahedron also fit folded, flexible shapes), so pass
    ``q_star`` when the intended shape is known. The realisation is numerical: ``not
    realizable`` means that no start converged.

    Cost: for the presets (up to 6 agents, ``q_star`` given) about 0.5 ms. Steps 3 and 4 need
    an SVD (and, without ``q_star``, a least-squares realisation, ~0.1 s for 40 agents when
    ``q0`` is near a realisation, seconds when it is not), so with ``full=None`` they run only
    up to 300 agents; above that (e.g. ``random_1000``) only steps 1 and 2 and the ``q_star``
    distance check (or, without ``q_star``, the triangle inequalities) run. ``full=True``
    forces, ``full=False`` skips the expensive checks. The function has no side effects, so
    calling it again on its result is the same check (idempotent); without ``q_star`` the
    realised shape is not stored (use :func:`scenario_from_distances` for that).

    Parameters
    ----------
    scenario : Scenario
    tol : float
        Relative realisation tolerance (and lower bound of the rank tolerance), in (0, 1).
    seed : int
        Seed of :func:`graph.realize` when ``scenario.q_star`` is None.
    full : bool, optional
        Run the SVD-based checks; default: when the scenario has at most 300 agents.

    Returns
    -------
    Scenario
        ``scenario`` itself.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    _validate(scenario.name, scenario.agents, scenario.formation, scenario.q_star, tol=tol,
              seed=seed, full=full, q_init=scenario.q0)
    return scenario


def check_rigid(scenario: Scenario, q=None) -> Scenario:
    """:func:`validate_scenario` with all checks, at ``q`` (which must realise d) or q_star.

    Raises ``ValueError`` unless the formation is connected, realised by ``q`` (default
    ``scenario.q_star``; realised with :func:`graph.realize` if both are None) and
    infinitesimally rigid there, whatever the number of agents.
    """
    if q is None:
        return validate_scenario(scenario, full=True)
    _validate(scenario.name, scenario.agents, scenario.formation, q, tol=graph.REALIZE_TOL,
              seed=0, full=True)
    return scenario


def paper_tetrahedron(damping: str = "paper") -> Scenario:
    """Section V of the paper: 3 planar agents and one free agent under gravity, K4, d = 5.

    Masses 1..4 kg, damping coefficients :math:`c_i = i`, :math:`R_{di} = i I`, gains
    K = [1..6], :math:`\\ell = 2`, edges (1,2) (1,3) (1,4) (2,3) (2,4) (3,4) (0-based here) and the
    initial condition of Table I. ``damping="paper"`` is Table I read literally (see
    :data:`~formation_env.core.params.DAMPING_MODELS`).
    """
    planar = np.array([True, True, True, False])
    agents = AgentParams(
        m=[1.0, 2.0, 3.0, 4.0],
        planar=planar,
        g=_gravity(planar, G_EARTH),
        c=[1.0, 2.0, 3.0, 4.0],
        R_d=[1.0, 2.0, 3.0, 4.0],
        damping=damping,
    )
    edges = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    formation = Formation(edges=edges, d=5.0, K=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], ell=2)
    q0 = np.array([[0.0, 0, 0], [3, 4, 0], [4, 3, 0], [3, 1, 3]])
    p0 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]])
    return validate_scenario(
        Scenario("paper_tetrahedron", agents, formation, q0, p0, q_star=regular_tetrahedron(5.0))
    )


def regular_tetrahedron(side: float) -> np.ndarray:
    """Three vertices on z = 0 (equilateral triangle) and the apex above the centroid."""
    tri = side / np.sqrt(3.0) * np.array(
        [[np.cos(a), np.sin(a), 0.0] for a in (np.pi / 2, np.pi / 2 + 2 * np.pi / 3,
                                               np.pi / 2 + 4 * np.pi / 3)]
    )
    apex = np.array([[0.0, 0.0, side * np.sqrt(2.0 / 3.0)]])
    return np.vstack([tri, apex])


def _from_shape(name, q_star, edges, planar, damping, *, m=1.0, c=1.0, R_d=1.0, K=1.0,
                perturb=0.5, seed=0, g=G_EARTH, check: bool | None = True) -> Scenario:
    planar = np.asarray(planar, dtype=bool)
    n = planar.size
    agents = AgentParams(m=np.full(n, m) if np.ndim(m) == 0 else m, planar=planar,
                         g=_gravity(planar, g), c=c, R_d=R_d, damping=damping)
    formation = Formation.from_shape(q_star, edges, K=K)
    rng = np.random.default_rng(seed)
    q0 = q_star + perturb * rng.uniform(-1.0, 1.0, size=(n, 3))
    q0[planar, 2] = 0.0
    scenario = Scenario(name, agents, formation, q0, np.zeros((n, 3)), q_star=q_star)
    return validate_scenario(scenario, full=check)


def triangle(damping: str = "quadratic") -> Scenario:
    """Three planar agents on an equilateral triangle of side 5 m."""
    q_star = regular_tetrahedron(5.0)[:3]
    return _from_shape("triangle", q_star, [[0, 1], [0, 2], [1, 2]], [True] * 3, damping)


def square(damping: str = "quadratic") -> Scenario:
    """Four planar agents on a square of side 5 m with one diagonal (minimally rigid)."""
    q_star = 5.0 * np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    edges = [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]
    return _from_shape("square", q_star, edges, [True] * 4, damping)


def hexagon(damping: str = "quadratic") -> Scenario:
    """Six planar agents on a regular hexagon of radius 5 m; ring plus three chords from agent 0."""
    a = np.arange(6) * np.pi / 3
    q_star = 5.0 * np.stack([np.cos(a), np.sin(a), np.zeros(6)], axis=-1)
    edges = [[k, (k + 1) % 6] for k in range(6)] + [[0, 2], [0, 3], [0, 4]]
    return _from_shape("hexagon", q_star, edges, [True] * 6, damping)


def octahedron(damping: str = "quadratic") -> Scenario:
    """Six free agents under gravity on a regular octahedron (12 edges), centred 5 m up."""
    s = 5.0 / np.sqrt(2.0)
    q_star = s * np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    q_star[:, 2] += 5.0
    opposite = {(0, 1), (2, 3), (4, 5)}
    edges = [[i, j] for i in range(6) for j in range(i + 1, 6) if (i, j) not in opposite]
    return _from_shape("octahedron", q_star, edges, [False] * 6, damping)


def random_formation(n_agents: int = 10, n_planar: int | None = None, seed: int = 0,
                     damping: str = "quadratic", check: bool | None = None) -> Scenario:
    """A seeded random minimally rigid framework (Henneberg 0-extensions).

    ``n_planar`` planar agents come first (default: all but one third of the agents), the rest are
    free. The target shape is the random framework itself; the initial condition is a seeded
    perturbation of it. The scenario goes through :func:`validate_scenario`; its rigidity check
    costs one SVD and is skipped above 300 agents unless ``check=True`` (``check=False`` skips
    it at any size; connectivity, distance range and the target-shape distances are always
    checked).
    """
    if n_agents < 2:
        raise ValueError(f"n_agents must be >= 2, got {n_agents}")
    if n_planar is None:
        n_planar = n_agents - n_agents // 3
    if not 0 <= n_planar <= n_agents:
        raise ValueError(f"n_planar must be in [0, {n_agents}], got {n_planar}")
    planar = np.arange(n_agents) < n_planar
    q_star, edges = graph.henneberg(n_agents, planar, seed=seed, check=False)
    return _from_shape(f"random_{n_agents}", q_star, edges, planar, damping, perturb=0.1,
                       seed=seed, check=check)


def scenario_from_distances(agents: AgentParams, edges, d, K=1.0, q0=None, p0=None,
                            seed: int = 0, *, ell: int = 2, name: str = "from_distances",
                            tol: float = graph.REALIZE_TOL) -> Scenario:
    """A scenario from desired distances alone, checked like :func:`validate_scenario`.

    :func:`graph.realize` (seeded by ``seed``) looks for a target shape :math:`q^*` with
    :math:`\\|q^*_i - q^*_j\\| = d_k` that keeps the planar agents on :math:`z = 0`; the formation
    must be connected, the distances in :data:`D_RANGE` and the formation infinitesimally rigid
    at :math:`q^*` (:func:`graph.rigidity_report` with rank tolerance
    ``max(tol, graph.RANK_TOL)``). The realisation always runs, at any size.

    Parameters
    ----------
    agents : AgentParams
    edges : (E, 2) int array
    d, K : scalar or (E,)
        Desired distances :math:`d_k` (m, in :data:`D_RANGE`) and gains :math:`K_k`.
    q0, p0 : (N, 3), optional
        Initial condition; default: at rest on the realised shape.
    seed : int
        Seed of the realisation's random starts.
    ell : int
        Exponent of the distance error.
    tol : float
        Relative realisation tolerance: the residual :math:`\\max_k |\\|z_k\\| - d_k|` must be
        at most ``tol * max(d)``.

    Raises
    ------
    ValueError
        If the graph is not connected (``graph is not connected: ...``), a distance is out of
        range (``d[k] (edge (i, j)) must be in [1e-06, 100000] m, got ...``), the distances
        have no realisation (``not realizable: triangle inequality fails ...`` or
        ``... not realizable: best residual ... m``) or the formation is not infinitesimally
        rigid there (``... not infinitesimally rigid: ...``).
    """
    formation = Formation(edges=edges, d=d, K=K, ell=ell)
    n = agents.n_agents
    if formation.n_agents_min > n:
        k = int(np.argmax(formation.edges.max(axis=1) >= n))
        i, j = formation.edges[k]
        raise ValueError(f"Formation.edges[{k}] = ({i}, {j}) names agent {max(i, j)} "
                         f"but there are only {n} agents")
    _check_tol(tol)
    e = _check_graph(name, formation, n)
    _check_distance_range(name, formation)
    q_star = _realise(name, e, formation.d, agents.planar, n, tol, seed)
    q0 = q_star if q0 is None else q0
    p0 = np.zeros((n, 3)) if p0 is None else p0
    return validate_scenario(Scenario(name, agents, formation, q0, p0, q_star=q_star), tol=tol,
                             seed=seed, full=True)


PRESETS: dict[str, Callable[..., Scenario]] = {
    "paper_tetrahedron": paper_tetrahedron,
    "triangle": triangle,
    "square": square,
    "hexagon": hexagon,
    "octahedron": octahedron,
}
"""The scenario presets by name, name -> function building the :class:`~formation_env.core.params.Scenario`
(``random_<N>`` is made by :func:`make_scenario`)."""


def make_scenario(name: str, damping: str | None = None, **kwargs) -> Scenario:
    """Build a preset by name (``random_<N>`` gives :func:`random_formation` with N agents)."""
    if name.startswith("random_"):
        try:
            n = int(name.split("_", 1)[1])
        except ValueError:
            raise ValueError(f"scenario {name!r}: expected random_<N> with an integer N") from None
        if damping is not None:
            kwargs["damping"] = damping
        return random_formation(n, **kwargs)
    if name not in PRESETS:
        raise ValueError(
            f"scenario must be one of {sorted(PRESETS)} or random_<N>, got {name!r}"
        )
    if damping is not None:
        kwargs["damping"] = damping
    return PRESETS[name](**kwargs)
