"""Port-Hamiltonian point masses with planar constraints: energies, forces, right-hand side.

All functions are pure and batch-first: positions ``q`` and momenta ``p`` have shape
``(..., N, 3)``; per-agent parameters come from :class:`~formation_env.core.params.AgentParams`
(shape ``(N,)`` or ``(N, 3)``) and broadcast over the leading dimensions.

Agent i obeys (``docs/model.md``; paper eqs. (1), (11))

.. math::

    \\dot q_i = v_i = p_i / m_i, \\qquad
    \\dot p_i = -\\nabla P_i - R_i(v_i) v_i + u_i + C_i \\lambda_i,

with :math:`P_i = m_i g_i^\\top q_i`, :math:`C_i = e_z` for a planar agent and :math:`\\lambda_i`
the constraint force that keeps :math:`\\dot q_{iz} = 0`:
:math:`\\lambda_i = -e_z^\\top(-\\nabla P_i - R_i v_i + u_i)`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .params import AgentParams, Formation

# Above this many incidence entries the edge scatter uses a sparse matrix (O(|E|)).
_DENSE_LIMIT = 4096


class EdgeOps:
    """Gather node quantities onto edges and scatter edge quantities back, in O(E) for E edges.

    ``gather(q)`` gives :math:`z = \\bar B^\\top q` (shape ``(..., E, 3)``) and ``scatter(f)`` gives
    :math:`\\bar B f` (shape ``(..., N, 3)``). Small graphs use a dense incidence matrix (fastest
    for a handful of agents), large ones a CSR matrix.
    """

    def __init__(self, edges: np.ndarray, n_agents: int):
        edges = np.asarray(edges, dtype=np.int64)
        self.i = edges[:, 0].copy()
        self.j = edges[:, 1].copy()
        self.n_agents = int(n_agents)
        self.n_edges = int(edges.shape[0])
        cols = np.arange(self.n_edges)
        data = np.concatenate([np.ones(self.n_edges), -np.ones(self.n_edges)])
        rows = np.concatenate([self.i, self.j])
        B = sp.csr_matrix((data, (rows, np.concatenate([cols, cols]))),
                          shape=(self.n_agents, self.n_edges))
        self.dense = self.n_agents * self.n_edges <= _DENSE_LIMIT
        self.B = B.toarray() if self.dense else B

    def gather(self, q: np.ndarray) -> np.ndarray:
        return q[..., self.i, :] - q[..., self.j, :]

    def scatter(self, f: np.ndarray) -> np.ndarray:
        if self.dense:
            return self.B @ f
        lead = f.shape[:-2]
        flat = np.moveaxis(f, -2, 0).reshape(self.n_edges, -1)
        out = np.asarray(self.B @ flat).reshape((self.n_agents,) + lead + (3,))
        return np.moveaxis(out, 0, -2)


def velocity(p: np.ndarray, m: np.ndarray) -> np.ndarray:
    """:math:`v_i = p_i / m_i`."""
    return p / m[..., None]


def to_body(v: np.ndarray, yaw: np.ndarray | None, inverse: bool = False) -> np.ndarray:
    """Rotate world vectors ``v`` (..., N, 3) into each agent's body frame (yaw ``psi_i`` about z).

    ``inverse=True`` rotates body vectors back to the world frame. ``yaw=None`` is the identity.
    """
    if yaw is None:
        return v
    c, s = np.cos(yaw), np.sin(yaw)
    if inverse:
        s = -s
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 0] = c * v[..., 0] + s * v[..., 1]
    out[..., 1] = -s * v[..., 0] + c * v[..., 1]
    return out


def kinetic_energy(p: np.ndarray, m: np.ndarray) -> np.ndarray:
    """:math:`\\sum_i \\|p_i\\|^2 / (2 m_i)`, shape ``(...,)``."""
    return 0.5 * np.sum(p * p / m[..., None], axis=(-2, -1))


def potential_energy(q: np.ndarray, agents: AgentParams) -> np.ndarray:
    """:math:`\\sum_i m_i g_i^\\top q_i`, shape ``(...,)``."""
    return np.sum(agents.m[..., None] * agents.g * q, axis=(-2, -1))


def hamiltonian(q: np.ndarray, p: np.ndarray, agents: AgentParams) -> np.ndarray:
    """Plant Hamiltonian :math:`H = \\sum_i \\|p_i\\|^2/(2m_i) + P_i(q_i)` (paper eq. (2))."""
    return kinetic_energy(p, agents.m) + potential_energy(q, agents)


def edge_lengths(q: np.ndarray, ops: EdgeOps) -> np.ndarray:
    """:math:`\\|z_k\\|`, shape ``(..., E)``."""
    z = ops.gather(q)
    return np.sqrt(np.sum(z * z, axis=-1))


def distance_errors(q: np.ndarray, formation: Formation, ops: EdgeOps) -> np.ndarray:
    """:math:`e_k = \\|z_k\\|^\\ell - d_k^\\ell`, shape ``(..., E)``."""
    r = edge_lengths(q, ops)
    return r**formation.ell - formation.d**formation.ell


def spring_energy(q: np.ndarray, formation: Formation, ops: EdgeOps) -> np.ndarray:
    """:math:`H_s = \\frac{1}{2\\ell} \\sum_k K_k e_k^2` (paper eq. (4)), shape ``(...,)``."""
    e = distance_errors(q, formation, ops)
    return np.sum(formation.K * e * e, axis=-1) / (2.0 * formation.ell)


def grad_spring_energy(q: np.ndarray, formation: Formation, ops: EdgeOps) -> np.ndarray:
    """:math:`\\nabla_{q_i} H_s = \\sum_k B_{ik} K_k e_k \\|z_k\\|^{\\ell-2} z_k`, shape ``(..., N, 3)``.

    Computed edge-wise: one gather, one scatter.
    """
    z = ops.gather(q)
    r2 = np.sum(z * z, axis=-1)
    ell = formation.ell
    if ell == 2:
        coef = formation.K * (r2 - formation.d**2)
    else:
        r = np.sqrt(r2)
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = formation.K * (r**ell - formation.d**ell) * r ** (ell - 2)
        # ell = 1 at coincident agents: the direction z / |z| is undefined; take 0 (a subgradient)
        coef = np.where(r2 > 0, coef, 0.0)
    return ops.scatter(coef[..., None] * z)


def damping_regressor(v: np.ndarray, model: str) -> np.ndarray:
    """Diagonal of the regressor :math:`\\xi_i(v_i)` with :math:`R_i = \\Theta_i^* \\xi_i(v_i)`."""
    if model == "paper":
        return v
    if model == "quadratic":
        return np.abs(v)
    if model == "linear":
        return np.ones_like(v)
    if model == "none":
        return np.zeros_like(v)
    raise ValueError(f"damping model must be one of paper, quadratic, linear, none; got {model!r}")


def damping_force(v: np.ndarray, c: np.ndarray, model: str, yaw=None) -> np.ndarray:
    """:math:`R_i(v_i) v_i = \\mathrm{diag}(c_i)\\, \\xi_i(v_i)\\, v_i` (the force is its negative).

    The damping acts along each agent's body axes: with ``yaw`` (..., N) given, ``v`` is turned into
    the body frame, damped axis-wise, and the force turned back (``None``: body = world axes).
    """
    if yaw is None:
        return c * damping_regressor(v, model) * v
    vb = to_body(v, yaw)
    return to_body(c * damping_regressor(vb, model) * vb, yaw, inverse=True)


def plant_acceleration(
    q: np.ndarray, p: np.ndarray, u: np.ndarray, agents: AgentParams, yaw=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-hand side of the constrained plant for a given total input ``u``.

    ``agents`` may carry batch-shaped ``m`` (..., N) and ``c`` (..., N, 3) (any object with the
    fields of :class:`AgentParams`); ``yaw`` (..., N) turns the damping axes (see
    :func:`damping_force`).

    Returns
    -------
    qdot : (..., N, 3)
        :math:`v_i`, with the z-component of planar agents exactly 0.
    pdot : (..., N, 3)
        :math:`-\\nabla P_i - R_i v_i + u_i + C_i\\lambda_i`; z of planar agents exactly 0.
    lam : (..., N)
        Constraint force :math:`\\lambda_i` (0 for free agents).
    """
    v = velocity(p, agents.m)
    f = u - agents.m[..., None] * agents.g - damping_force(v, agents.c, agents.damping, yaw)
    planar = agents.planar
    lam = np.where(planar, -f[..., 2], 0.0)
    f[..., planar, 2] = 0.0
    v[..., planar, 2] = 0.0
    return v, f, lam


def constraint_force(q: np.ndarray, p: np.ndarray, u: np.ndarray, agents: AgentParams) -> np.ndarray:
    """:math:`\\lambda_i`, shape ``(..., N)``: the ground reaction on each planar agent."""
    return plant_acceleration(q, p, u, agents)[2]
