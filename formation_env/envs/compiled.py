"""The control period of :class:`~formation_env.envs.task.FormationTask` as one compiled call.

On the compiled path (numba, a reference evaluated inside the integrator) one call of
:func:`control_period` does what :meth:`FormationTask._period
<formation_env.envs.task.FormationTask._period>` and the reward do step by step with numpy:
integrate the period (:func:`~formation_env.core.kernels.integrate`), observe the new state
(:func:`~formation_env.core.kernels.observe_batch`), count the step, judge it (the reason codes of
:data:`~formation_env.envs.task.REASONS`, putting back an episode whose state stopped being
finite) and, for the default reward, score it. The numbers are the same bit for bit (the sums in
numpy's order); a step costs one call from Python instead of some forty small numpy operations.
"""

from __future__ import annotations

import numpy as np

from ..core.kernels import (
    METHOD_CODE,
    CompiledLoop,
    Observer,
    _njit,
    integrate,
    observe_batch,
    run_split,
)

PAIRWISE_BLOCK = 128
"""Up to this many terms numpy sums a contiguous axis without splitting it (the compiled period
scores the reward of formations with at most this many edges)."""


@_njit
def block_sum(x, n):
    """``x[:n].sum()`` for ``n <= PAIRWISE_BLOCK`` in numpy's order, so with numpy's bits:
    ``np.add.reduce`` along a contiguous axis of that length is ``0.0 +`` this (``pairwise_sum``
    in numpy's ``_core/src/umath/loops_utils.h.src``: a plain loop below 8 terms, else 8
    interleaved partial sums)."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += x[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    i = 8
    while i < n - n % 8:
        r0 += x[i]
        r1 += x[i + 1]
        r2 += x[i + 2]
        r3 += x[i + 3]
        r4 += x[i + 4]
        r5 += x[i + 5]
        r6 += x[i + 6]
        r7 += x[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += x[i]
        i += 1
    return res


@_njit
def control_period(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                   nv, nr, obs, err_out, stats, steps, reason, terminated, truncated, rewards,
                   n_steps, h, method, apply, rot, inv_tau, state_limit, collision_dist,
                   max_steps, score, score_scale,
                   planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat,
                   lanes_min, o_agent, o_agent_vec, o_pair, o_pair_d, o_pair_start, o_edge_idx,
                   o_edge_val, o_ell, adaptive, coll):
    """One control period of a batch of episodes (the arguments of
    :func:`~formation_env.core.kernels.integrate`, then those of
    :func:`~formation_env.core.kernels.observe_batch`, in place), then per episode:

    - ``steps += 1``;
    - the outcome: ``reason`` 2 when the largest |entry| of q, p, theta is not below
      ``state_limit`` (NaN included: the episode's q, p, theta, acc are put back to their values
      at the start; ``obs, err, stats`` keep the summary of the state that blew up), else 1 when
      the smallest distance is below ``collision_dist``, else 3 when ``steps`` reached
      ``max_steps``, else 0; ``terminated`` = reason 1 or 2, ``truncated`` = reason 3;
    - with ``score``: ``rewards`` (B, N) = the mean edge score
      :func:`~formation_env.envs.rewards.edge_scores` with ``score_scale`` = ERROR_SCALE d (the
      ``bounded`` reward without local or effort terms, before a termination zeroes it; at most
      :data:`PAIRWISE_BLOCK` edges).
    """
    q0 = q.copy()
    p0 = p.copy()
    th0 = th.copy()
    acc0 = acc.copy()
    integrate(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
              n_steps, h, method, apply, rot, inv_tau,
              planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat,
              lanes_min)
    observe_batch(q, p, th, c, m, cy, sy, nv, nr, obs, err_out, stats,
                  rot, o_agent, o_agent_vec, o_pair, o_pair_d, o_pair_start, o_edge_idx,
                  o_edge_val, o_ell, adaptive, coll)
    ne = err_out.shape[1]
    s = np.empty(ne)
    for b in range(q.shape[0]):
        steps[b] += 1
        if not stats[b, 5] < state_limit:  # max |entry| of the state (Stat.MAX_ABS_STATE)
            code = 2
            q[b] = q0[b]
            p[b] = p0[b]
            th[b] = th0[b]
            acc[b] = acc0[b]
        elif stats[b, 4] < collision_dist:  # min distance (Stat.MIN_DISTANCE)
            code = 1
        elif steps[b] >= max_steps:
            code = 3
        else:
            code = 0
        reason[b] = code
        terminated[b] = code == 1 or code == 2
        truncated[b] = code == 3
        if score:
            for k in range(ne):
                x = err_out[b, k] / score_scale[k]
                s[k] = 1.0 / (1.0 + x * x)
            r = (0.0 + block_sum(s, ne)) / ne
            for a in range(rewards.shape[1]):
                rewards[b, a] = r


class CompiledPeriod:
    """:func:`control_period` for one task: its constant arguments, built once, and the call.

    ``loop`` and ``observer`` hold the packed plant, controller and observation layout;
    ``n_steps`` steps of size ``h`` of ``method`` per period, frames turned (``rot``), the
    controller added to the input (``apply_controller``), actuator time constant ``tau`` (0:
    none), the outcome's thresholds, and ``score_scale`` (E,) = ERROR_SCALE d to score the
    default reward (None: the caller computes the reward; E at most :data:`PAIRWISE_BLOCK`).
    """

    def __init__(self, loop: CompiledLoop, observer: Observer, n_steps: int, h: float,
                 method: str, rot: bool, apply_controller: bool, tau: float,
                 state_limit: float, collision_dist: float, max_steps: int,
                 score_scale: np.ndarray | None):
        self.scored = score_scale is not None
        if self.scored and len(score_scale) > PAIRWISE_BLOCK:
            raise ValueError(f"the compiled period scores at most {PAIRWISE_BLOCK} edges")
        scale = np.ones(1) if score_scale is None else np.array(score_scale, np.float64)
        self.plan = (int(n_steps), float(h), METHOD_CODE[method], bool(apply_controller),
                     bool(rot), 1.0 / tau if tau > 0 else 0.0, float(state_limit),
                     float(collision_dist), int(max_steps), self.scored, scale, *loop.packed,
                     *observer.packed)

    def __call__(self, q, p, theta, acc, steps, u_ext, m, c, cy, sy, u_lag, nv, nr, obs, err,
                 stats):
        """One period of a batch (arrays as :func:`control_period` takes them, all C-contiguous
        of the batch's shapes). Returns ``(u, lam, u_ref, (reason, terminated, truncated),
        rewards)``, the rewards None when not scored."""
        nb, n = q.shape[:2]
        u0 = np.empty_like(q)
        ur0 = np.empty_like(q)
        lam0 = np.empty((nb, n))
        reason = np.empty(nb, dtype=np.int64)
        terminated = np.empty(nb, dtype=np.bool_)
        truncated = np.empty(nb, dtype=np.bool_)
        rewards = np.empty((nb, n))
        run_split(control_period,
                  (q, p, theta, acc, u_ext, m, c, cy, sy, u0, ur0, lam0, u_lag, nv, nr, obs, err,
                   stats, steps, reason, terminated, truncated, rewards), self.plan)
        return u0, lam0, ur0, (reason, terminated, truncated), rewards if self.scored else None
