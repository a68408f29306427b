"""Scenario presets: the paper's Section V and a few classic rigid formations.

Every preset returns a validated :class:`~formation_env.core.params.Scenario` whose formation
has been checked for infinitesimal rigidity at its target shape.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import graph
from .params import AgentParams, Formation, Scenario

G_EARTH = 9.8
"""Gravity used by the paper (Table I), m/s^2."""


def _gravity(planar: np.ndarray, g: float) -> np.ndarray:
    out = np.zeros((planar.size, 3))
    out[~planar, 2] = g
    return out


def check_rigid(scenario: Scenario, q=None) -> Scenario:
    """Raise ``ValueError`` unless the formation is infinitesimally rigid at ``q`` (or q_star)."""
    q = scenario.q_star if q is None else q
    rep = graph.rigidity_report(q, scenario.formation.edges, scenario.agents.planar)
    if not rep.rigid:
        raise ValueError(f"scenario {scenario.name!r}: {rep.message}")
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
    return check_rigid(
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
                perturb=0.5, seed=0, g=G_EARTH, check=True) -> Scenario:
    planar = np.asarray(planar, dtype=bool)
    n = planar.size
    agents = AgentParams(m=np.full(n, m) if np.ndim(m) == 0 else m, planar=planar,
                         g=_gravity(planar, g), c=c, R_d=R_d, damping=damping)
    formation = Formation.from_shape(q_star, edges, K=K)
    rng = np.random.default_rng(seed)
    q0 = q_star + perturb * rng.uniform(-1.0, 1.0, size=(n, 3))
    q0[planar, 2] = 0.0
    scenario = Scenario(name, agents, formation, q0, np.zeros((n, 3)), q_star=q_star)
    return check_rigid(scenario) if check else scenario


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
    perturbation of it. The rigidity check costs one SVD and is skipped above 300 agents unless
    ``check=True``.
    """
    if n_agents < 2:
        raise ValueError(f"n_agents must be >= 2, got {n_agents}")
    if n_planar is None:
        n_planar = n_agents - n_agents // 3
    if not 0 <= n_planar <= n_agents:
        raise ValueError(f"n_planar must be in [0, {n_agents}], got {n_planar}")
    planar = np.arange(n_agents) < n_planar
    if check is None:
        check = n_agents <= 300
    q_star, edges = graph.henneberg(n_agents, planar, seed=seed, check=False)
    return _from_shape(f"random_{n_agents}", q_star, edges, planar, damping, perturb=0.1,
                       seed=seed, check=check)


def scenario_from_distances(agents: AgentParams, edges, d, K=1.0, q0=None, p0=None,
                            seed: int = 0, *, ell: int = 2, name: str = "from_distances",
                            tol: float = 1e-6) -> Scenario:
    """A scenario from desired distances alone, checked for realisability and rigidity.

    :func:`graph.realize` (seeded by ``seed``) looks for a target shape :math:`q^*` with
    :math:`\\|q^*_i - q^*_j\\| = d_k` that keeps the planar agents on :math:`z = 0`; the formation
    must then be infinitesimally rigid at :math:`q^*` (:func:`graph.rigidity_report`).

    Parameters
    ----------
    agents : AgentParams
    edges : (E, 2) int array
    d, K : scalar or (E,)
        Desired distances :math:`d_k` (m) and gains :math:`K_k`.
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
        If the distances have no realisation (``... not realizable: best residual ... m``) or the
        formation is not infinitesimally rigid there (``... not infinitesimally rigid: ...``).
    """
    formation = Formation(edges=edges, d=d, K=K, ell=ell)
    n = agents.n_agents
    if formation.n_agents_min > n:
        k = int(np.argmax(formation.edges.max(axis=1) >= n))
        i, j = formation.edges[k]
        raise ValueError(f"Formation.edges[{k}] = ({i}, {j}) names agent {max(i, j)} "
                         f"but there are only {n} agents")
    q_star, residual = graph.realize(formation.edges, formation.d, agents.planar, n, seed=seed,
                                     tol=tol)
    if residual > tol * float(formation.d.max()):
        raise ValueError(
            f"scenario {name!r}: distances d = {formation.d.tolist()} with planar = "
            f"{agents.planar.tolist()} are not realizable: best residual {residual:.3g} m"
        )
    rep = graph.rigidity_report(q_star, formation.edges, agents.planar)
    if not rep.rigid:
        raise ValueError(
            f"scenario {name!r}: formation is not infinitesimally rigid: {rep.message}"
        )
    q0 = q_star if q0 is None else q0
    p0 = np.zeros((n, 3)) if p0 is None else p0
    return Scenario(name, agents, formation, q0, p0, q_star=q_star)


PRESETS: dict[str, Callable[..., Scenario]] = {
    "paper_tetrahedron": paper_tetrahedron,
    "triangle": triangle,
    "square": square,
    "hexagon": hexagon,
    "octahedron": octahedron,
}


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
