"""The observation pass after a step (:func:`observe_batch`) and its packed constants
(:class:`Observer`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .jit import _njit, _own
from .threads import run_split

OBS_AGENT = ("planar", "n_free", "v_col")
"""Rows of Observer's (3, N) int pack (the arguments of :func:`observe_batch` by these names)."""
OBS_AGENT_VEC = ("g", "gamma")
"""Rows of Observer's (2, N, 3) pack."""
OBS_PAIR = ("pair_i", "pair_j", "nbr_col")
"""Rows of Observer's (3, P) int pack."""


@_njit
def observe_batch(q, p, theta, c, m, cy, sy, nv, nr, obs, err_out, stats,
                  rot, agent, agent_vec, pair, pair_d, pair_start, edge_idx, edge_val, ell,
                  adaptive, coll):
    """Observations and summaries of a batch after a step, in one pass.

    Writes each agent's own velocity (``n_free[i]`` entries from column ``v_col[i]``) and, per
    neighbour pair k, the relative position and its distance error (4 entries from column
    ``nbr_col[k]``) into ``obs`` (B, total), columns from
    :class:`~formation_env.envs.layout.ObsLayout` (noise ``nv`` (B, N, 3), ``nr`` (B, P, 3) is
    added in the world frame first, then vectors are turned into the agent's frame).
    ``err_out`` (B, E) gets :math:`\\|z_k\\| - d_k`; ``stats`` (B, 7) gets the columns of
    :class:`~formation_env.envs.task.Stat`, in order: kinetic energy, H_s, estimate term of V,
    gravity potential, min distance over the pairs (pi, pj), max |entry| of q, p, theta (NaN if
    any is NaN), -mean_k (\\|z_k\\| - d_k)^2.

    The constant arrays come stacked by the index they run over (:class:`Observer` builds them
    once): ``agent`` (3, N) holds :data:`OBS_AGENT`, ``agent_vec`` (2, N, 3)
    :data:`OBS_AGENT_VEC`, ``pair`` (3, P) :data:`OBS_PAIR`, ``edge_idx`` (2, E) ``ei, ej``,
    ``edge_val`` (2, E) ``d, K``, ``coll`` (2, C) the collision pairs ``pi, pj``.
    """
    planar, n_free, v_col = agent[0], agent[1], agent[2]
    g, gamma = agent_vec[0], agent_vec[1]
    pair_i, pair_j, nbr_col = pair[0], pair[1], pair[2]
    ei, ej = edge_idx[0], edge_idx[1]
    d, K = edge_val[0], edge_val[1]
    pi, pj = coll[0], coll[1]
    nb = q.shape[0]
    n = q.shape[1]
    ne = ei.shape[0]
    for b in range(nb):
        kin = 0.0
        pot = 0.0
        est = 0.0
        for a in range(n):
            base = v_col[a]
            vx = p[b, a, 0] / m[b, a] + nv[b, a, 0]
            vy = p[b, a, 1] / m[b, a] + nv[b, a, 1]
            vz = 0.0 if planar[a] else p[b, a, 2] / m[b, a] + nv[b, a, 2]
            if rot:
                ox = cy[b, a] * vx + sy[b, a] * vy
                oy = -sy[b, a] * vx + cy[b, a] * vy
            else:
                ox = vx
                oy = vy
            obs[b, base] = ox
            obs[b, base + 1] = oy
            if n_free[a] == 3:
                obs[b, base + 2] = vz
            for k in range(pair_start[a], pair_start[a + 1]):
                off = nbr_col[k]
                i = pair_i[k]
                j = pair_j[k]
                rx = q[b, j, 0] - q[b, i, 0] + nr[b, k, 0]
                ry = q[b, j, 1] - q[b, i, 1] + nr[b, k, 1]
                rz = q[b, j, 2] - q[b, i, 2] + nr[b, k, 2]
                if rot:
                    tx = cy[b, i] * rx + sy[b, i] * ry
                    ty = -sy[b, i] * rx + cy[b, i] * ry
                    rx = tx
                    ry = ty
                obs[b, off] = rx
                obs[b, off + 1] = ry
                obs[b, off + 2] = rz
                obs[b, off + 3] = np.sqrt(rx * rx + ry * ry + rz * rz) - pair_d[k]
            for x in range(3):
                kin += 0.5 * p[b, a, x] * p[b, a, x] / m[b, a]
                pot += m[b, a] * g[a, x] * q[b, a, x]
                if adaptive:
                    dth = theta[b, a, x] - c[b, a, x]
                    est += dth * dth / (2.0 * gamma[a, x])
        big = 0.0
        nan_seen = False
        for a in range(n):
            for x in range(3):
                qx = q[b, a, x]
                px = p[b, a, x]
                tx = theta[b, a, x]
                if qx != qx or px != px or tx != tx:
                    nan_seen = True  # kept apart: a later finite entry must not hide it
                av = max(abs(qx), abs(px), abs(tx))
                if av > big:
                    big = av
        if nan_seen:
            big = np.nan  # NaN anywhere makes the state non-finite
        hs = 0.0
        sq_err = 0.0
        for k in range(ne):
            z0 = q[b, ei[k], 0] - q[b, ej[k], 0]
            z1 = q[b, ei[k], 1] - q[b, ej[k], 1]
            z2 = q[b, ei[k], 2] - q[b, ej[k], 2]
            r = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
            err_out[b, k] = r - d[k]
            sq_err += (r - d[k]) * (r - d[k])
            if ell == 2:
                e = z0 * z0 + z1 * z1 + z2 * z2 - d[k] * d[k]
            else:
                fe = float(ell)
                e = r**fe - d[k] ** fe
            hs += K[k] * e * e
        dmin = np.inf
        for k in range(pi.shape[0]):
            z0 = q[b, pi[k], 0] - q[b, pj[k], 0]
            z1 = q[b, pi[k], 1] - q[b, pj[k], 1]
            z2 = q[b, pi[k], 2] - q[b, pj[k], 2]
            r2 = z0 * z0 + z1 * z1 + z2 * z2
            if r2 < dmin or r2 != r2:  # a NaN distance must not be skipped
                dmin = r2
                if r2 != r2:
                    break
        stats[b, 0] = kin
        stats[b, 1] = hs / (2.0 * ell)
        stats[b, 2] = est
        stats[b, 3] = pot
        stats[b, 4] = np.sqrt(dmin)
        stats[b, 5] = big
        stats[b, 6] = -sq_err / ne


class ObsPack(NamedTuple):
    """The constant arguments of :func:`observe_batch` after ``rot``, by their parameter names
    (``Observer.packed``)."""

    agent: np.ndarray  # (3, N) OBS_AGENT
    agent_vec: np.ndarray  # (2, N, 3) OBS_AGENT_VEC
    pair: np.ndarray  # (3, P) OBS_PAIR
    pair_d: np.ndarray
    pair_start: np.ndarray
    edge_idx: np.ndarray
    edge_val: np.ndarray
    ell: int
    adaptive: bool
    coll: np.ndarray


class Observer:
    """The constant arrays of :func:`observe_batch` for one observation layout, packed once.

    Arguments by the names of :func:`observe_batch` (``ei, ej, d, K, ell``: the formation whose
    edge errors and spring energy are summarised; ``pi, pj``: the collision pairs).
    """

    def __init__(self, planar, n_free, v_col, g, gamma, adaptive, pair_i, pair_j, nbr_col,
                 pair_d, pair_start, ei, ej, d, K, ell, pi, pj):
        i64, f64 = np.int64, np.float64
        self.packed = ObsPack(
            _own(np.stack([planar, n_free, v_col]), i64), _own(np.stack([g, gamma]), f64),
            _own(np.stack([pair_i, pair_j, nbr_col]), i64), _own(pair_d, f64),
            _own(pair_start, i64), _own(np.stack([ei, ej]), i64), _own(np.stack([d, K]), f64),
            int(ell), bool(adaptive), _own(np.stack([pi, pj]), i64))

    def observe(self, q, p, theta, c, m, cy, sy, rot: bool, nv, nr, obs, err, stats) -> None:
        """Write the observations, edge errors and statistics of a batch into ``obs``, ``err``,
        ``stats`` (see :func:`observe_batch`)."""
        run_split(observe_batch, (q, p, theta, c, m, cy, sy, nv, nr, obs, err, stats),
                  (rot, *self.packed))
