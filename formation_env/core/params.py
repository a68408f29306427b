"""Parameters as data: agents, formation and scenario as frozen dataclasses.

Units are SI throughout: mass in kg, length in m, time in s, force in N.
Every agent lives in :math:`\\mathbb{R}^3`; a *planar* agent is confined to the plane
:math:`z = 0` by the constraint :math:`C_i^\\top v_i = 0`, :math:`C_i = e_z` (pHDAE (11) of the
paper), a *free* agent moves in 3D.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

DAMPING_MODELS = ("paper", "quadratic", "linear", "none")
"""Damping models :math:`R_i(v_i) = \\Theta_i^* \\xi_i(v_i)`, :math:`\\Theta_i^* = \\mathrm{diag}(c_i)`:

- ``"paper"``: :math:`\\xi = \\mathrm{diag}(v_i)` (Table I read literally; force :math:`-c v^2`);
- ``"quadratic"``: :math:`\\xi = \\mathrm{diag}(|v_i|)` (passive quadratic drag);
- ``"linear"``: :math:`\\xi = I` (viscous);
- ``"none"``: no damping.
"""


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def _per_agent_vec3(name: str, value, n: int) -> np.ndarray:
    """Broadcast a scalar, a (3,) vector, an (N,) vector or an (N, 3) array to (N, 3)."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        return np.full((n, 3), float(a))
    if a.shape == (n,):
        return np.repeat(a[:, None], 3, axis=1)
    if a.shape == (3,) and n != 3:
        return np.tile(a, (n, 1))
    if a.shape == (n, 3):
        return a.copy()
    raise ValueError(
        f"{name} must be a scalar, an ({n},) or an ({n}, 3) array, got shape {a.shape}"
    )


def _per_edge(name: str, value, n_e: int) -> np.ndarray:
    """Broadcast a scalar or an (E,) vector to (E,)."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 0 and a.shape != (n_e,):
        raise ValueError(
            f"{name} must be a scalar or an ({n_e},) array (one per edge), got shape {a.shape}"
        )
    return np.broadcast_to(a, (n_e,)).copy()


def _check_finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(f"{name}[{', '.join(map(str, bad))}] must be finite, got {a[tuple(bad)]}")


def _check_positive(name: str, a: np.ndarray, strict: bool = True) -> None:
    _check_finite(name, a)
    bad = a <= 0 if strict else a < 0
    if np.any(bad):
        idx = np.argwhere(bad)[0]
        rel = ">" if strict else ">="
        raise ValueError(
            f"{name}[{', '.join(map(str, idx))}] must be {rel} 0, got {a[tuple(idx)]}"
        )


@dataclass(frozen=True, eq=False)
class AgentParams:
    """Physical parameters of N point-mass agents.

    Parameters
    ----------
    m : (N,) array
        Masses :math:`m_i` in kg, > 0.
    planar : (N,) bool array
        ``True`` for an agent confined to the plane :math:`z = 0`.
    g : (N, 3) array
        Gravity vectors :math:`g_i` in m/s^2; potential :math:`P_i = m_i g_i^\\top q_i`, so the
        gravity force is :math:`-m_i g_i` (Table I: :math:`g_4 = [0, 0, 9.8]`).
    c : (N, 3) array
        Damping coefficients, the diagonal of :math:`\\Theta_i^*` (Table I: :math:`c_i = i`), >= 0.
    R_d : (N, 3) array
        Diagonal of the desired damping :math:`R_{di}` in kg/s, > 0.
    damping : str
        One of :data:`DAMPING_MODELS`.
    names : tuple of str
        Agent names, ``planar_k`` / ``free_k`` by default (k counts within each kind).
    """

    m: np.ndarray
    planar: np.ndarray
    g: np.ndarray
    c: np.ndarray
    R_d: np.ndarray
    damping: str = "quadratic"
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        m = np.atleast_1d(np.asarray(self.m, dtype=np.float64))
        if m.ndim != 1 or m.size == 0:
            raise ValueError(f"AgentParams.m must be a non-empty 1-D array, got shape {m.shape}")
        n = m.size
        _check_positive("AgentParams.m", m)
        planar = np.asarray(self.planar)
        if planar.shape != (n,):
            raise ValueError(f"AgentParams.planar must have shape ({n},), got {planar.shape}")
        if planar.dtype != np.bool_:
            if not np.all(np.isin(planar, (0, 1))):
                raise ValueError(f"AgentParams.planar must be booleans, got {planar!r}")
            planar = planar.astype(bool)
        g = _per_agent_vec3("AgentParams.g", self.g, n)
        _check_finite("AgentParams.g", g)
        c = _per_agent_vec3("AgentParams.c", self.c, n)
        _check_positive("AgentParams.c", c, strict=False)
        R_d = _per_agent_vec3("AgentParams.R_d", self.R_d, n)
        _check_positive("AgentParams.R_d", R_d)
        if self.damping not in DAMPING_MODELS:
            raise ValueError(
                f"AgentParams.damping must be one of {DAMPING_MODELS}, got {self.damping!r}"
            )
        names = tuple(self.names) if self.names else default_names(planar)
        if len(names) != n or len(set(names)) != n:
            raise ValueError(f"AgentParams.names must be {n} distinct names, got {names!r}")
        for k, v in dict(m=m, planar=planar, g=g, c=c, R_d=R_d).items():
            object.__setattr__(self, k, _frozen(v))
        object.__setattr__(self, "names", names)

    @property
    def n_agents(self) -> int:
        return int(self.m.size)

    @property
    def free_mask(self) -> np.ndarray:
        """(N, 3) bool: the coordinates each agent can move in (planar: x, y)."""
        mask = np.ones((self.n_agents, 3), dtype=bool)
        mask[self.planar, 2] = False
        return mask

    @property
    def n_free(self) -> np.ndarray:
        """(N,) int: number of free coordinates :math:`n_i` (2 planar, 3 free)."""
        return np.where(self.planar, 2, 3)

    def replace(self, **changes) -> AgentParams:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


def default_names(planar: np.ndarray) -> tuple[str, ...]:
    """``planar_0, planar_1, ..., free_0, ...`` numbered within each kind, in agent order."""
    counts = {"planar": 0, "free": 0}
    out = []
    for p in np.asarray(planar, dtype=bool):
        kind = "planar" if p else "free"
        out.append(f"{kind}_{counts[kind]}")
        counts[kind] += 1
    return tuple(out)


@dataclass(frozen=True, eq=False)
class Formation:
    """Desired formation: an undirected graph with desired distances and spring gains.

    Edge k joins agents ``edges[k] = (i, j)``; its relative position is
    :math:`z_k = q_i - q_j` (column k of the incidence matrix B has +1 at i and -1 at j).

    Parameters
    ----------
    edges : (E, 2) int array
    d : (E,) array
        Desired distances :math:`d_k` in m, > 0.
    K : (E,) array
        Spring gains :math:`K_k` > 0 (N/m^(2 ell - 1)).
    ell : int
        Exponent :math:`\\ell \\geq 1` of the error :math:`e_k = \\|z_k\\|^\\ell - d_k^\\ell`.
    """

    edges: np.ndarray
    d: np.ndarray
    K: np.ndarray
    ell: int = 2

    def __post_init__(self) -> None:
        edges = np.asarray(self.edges)
        if edges.ndim != 2 or edges.shape[1] != 2 or edges.shape[0] == 0:
            raise ValueError(f"Formation.edges must have shape (E, 2) with E >= 1, got {edges.shape}")
        if not np.issubdtype(edges.dtype, np.integer):
            if not np.all(edges == np.round(edges)):
                raise ValueError(f"Formation.edges must be integers, got {edges.tolist()}")
        edges = edges.astype(np.int64)
        n_e = edges.shape[0]
        for k, (i, j) in enumerate(edges):
            if i < 0 or j < 0:
                raise ValueError(f"Formation.edges[{k}] = ({i}, {j}) names a negative agent index")
            if i == j:
                raise ValueError(f"Formation.edges[{k}] = ({i}, {j}) is a self-loop")
        keys = {tuple(sorted(e)) for e in edges.tolist()}
        if len(keys) != n_e:
            raise ValueError("Formation.edges contains a duplicate edge")
        d = _per_edge("Formation.d", self.d, n_e)
        _check_positive("Formation.d", d)
        K = _per_edge("Formation.K", self.K, n_e)
        _check_positive("Formation.K", K)
        if int(self.ell) != self.ell or self.ell < 1:
            raise ValueError(f"Formation.ell must be an integer >= 1, got {self.ell!r}")
        object.__setattr__(self, "edges", _frozen(edges))
        object.__setattr__(self, "d", _frozen(d))
        object.__setattr__(self, "K", _frozen(K))
        object.__setattr__(self, "ell", int(self.ell))

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def n_agents_min(self) -> int:
        """Smallest number of agents the edges can refer to."""
        return int(self.edges.max()) + 1

    @classmethod
    def from_shape(cls, q_star, edges, K=1.0, ell: int = 2) -> Formation:
        """Desired distances :math:`d_k = \\|q^*_i - q^*_j\\|` read off a target shape ``q_star``."""
        q_star = np.asarray(q_star, dtype=np.float64)
        edges = np.asarray(edges, dtype=np.int64)
        d = np.linalg.norm(q_star[edges[:, 0]] - q_star[edges[:, 1]], axis=-1)
        return cls(edges=edges, d=d, K=K, ell=ell)

    def neighbours(self, n_agents: int) -> tuple[np.ndarray, ...]:
        """For each agent, its neighbours in ascending index order (the observation order)."""
        nb: list[list[int]] = [[] for _ in range(n_agents)]
        for i, j in self.edges.tolist():
            nb[i].append(j)
            nb[j].append(i)
        return tuple(np.array(sorted(x), dtype=np.int64) for x in nb)


@dataclass(frozen=True, eq=False)
class Scenario:
    """A complete problem: agents, formation and an initial condition.

    Parameters
    ----------
    name : str
    agents : AgentParams
    formation : Formation
    q0, p0 : (N, 3) arrays
        Initial positions (m) and momenta (kg m/s). Planar agents need ``q0[i, 2] == 0`` and
        ``p0[i, 2] == 0``.
    q_star : (N, 3) array or None
        A target shape that realises the distances, when one is known (used for plots and checks).
    """

    name: str
    agents: AgentParams
    formation: Formation
    q0: np.ndarray
    p0: np.ndarray
    q_star: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.agents.n_agents
        if self.formation.n_agents_min > n:
            k = int(np.argmax(self.formation.edges.max(axis=1) >= n))
            i, j = self.formation.edges[k]
            raise ValueError(
                f"Formation.edges[{k}] = ({i}, {j}) names agent {max(i, j)} "
                f"but there are only {n} agents"
            )
        q0 = check_initial_state(self.agents, self.q0, self.p0)
        object.__setattr__(self, "q0", _frozen(q0[0]))
        object.__setattr__(self, "p0", _frozen(q0[1]))
        if self.q_star is not None:
            qs = np.asarray(self.q_star, dtype=np.float64)
            if qs.shape != (n, 3):
                raise ValueError(f"Scenario.q_star must have shape ({n}, 3), got {qs.shape}")
            object.__setattr__(self, "q_star", _frozen(qs))

    @property
    def n_agents(self) -> int:
        return self.agents.n_agents

    def replace(self, **changes) -> Scenario:
        return replace(self, **changes)

    def with_damping(self, damping: str) -> Scenario:
        return replace(self, agents=self.agents.replace(damping=damping))


def check_initial_state(agents: AgentParams, q0, p0) -> tuple[np.ndarray, np.ndarray]:
    """Validate initial positions/momenta of shape (..., N, 3); planar agents need z = p_z = 0."""
    n = agents.n_agents
    q0 = np.array(q0, dtype=np.float64)
    p0 = np.array(p0, dtype=np.float64)
    for name, a in (("q0", q0), ("p0", p0)):
        if a.shape[-2:] != (n, 3):
            raise ValueError(f"{name} must have shape (..., {n}, 3), got {a.shape}")
        _check_finite(name, a)
    if q0.shape != p0.shape:
        raise ValueError(f"q0 and p0 must have the same shape, got {q0.shape} and {p0.shape}")
    for name, a in (("q0", q0), ("p0", p0)):
        z = a[..., agents.planar, 2]
        if np.any(z != 0):
            bad = np.argwhere(z != 0)[0]
            idx = np.flatnonzero(agents.planar)[bad[-1]]
            what = "position z" if name == "q0" else "momentum z"
            where = f" (batch element {tuple(int(b) for b in bad[:-1])})" if bad.size > 1 else ""
            raise ValueError(
                f"{name}: planar agent {agents.names[idx]!r} (index {idx}) must start with "
                f"{what} = 0, got {z[tuple(bad)]}{where}"
            )
    return q0, p0
