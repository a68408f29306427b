"""The control period of :class:`~formation_env.envs.task.FormationTask` as one compiled call.

On the compiled path (numba, a reference evaluated inside the integrator) one call of
:func:`control_period` does what ``FormationTask._period`` and the reward do step by step with numpy:
integrate the period (:func:`~formation_env.compiled.loop.integrate`), observe the new state
(:func:`~formation_env.compiled.observe.observe_batch`), count the step, judge it (the reason codes of
:data:`~formation_env.envs.task.REASONS`, putting back an episode whose state stopped being
finite) and, for the default reward, score it. The numbers are the same bit for bit (the sums in
numpy's order); a step costs one call from Python instead of some forty small numpy operations.
:func:`rollout_periods` runs whole episodes of a constant input the same way.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .jit import _njit
from .loop import LoopPack, integrate
from .observe import ObsPack, observe_batch
from .reduce import _max_abs, block_sum
from .threads import claim


class PeriodPlan(NamedTuple):
    """The constant arguments of :func:`control_period` (after ``rewards``), by their parameter
    names: what :class:`~formation_env.compiled.dispatch.CompiledPeriod` builds once per task
    and passes as ``*plan`` (a tuple, so the call is positional), and what
    :func:`~formation_env.compiled.specialise.structure` reads by name. The integrator's part is
    a :class:`~formation_env.compiled.loop.LoopPack`, the observer's (``o_``...) an
    :class:`~formation_env.compiled.observe.ObsPack`; :meth:`build` puts them together.
    ``tests/test_compiled_period.py`` holds the fields to the kernels' signatures."""

    n_steps: int
    h: float
    method: int
    apply: bool
    rot: bool
    inv_tau: float
    state_limit: float
    collision_dist: float
    max_steps: int
    score: bool
    score_scale: np.ndarray
    planar: np.ndarray
    vec: np.ndarray
    scal: np.ndarray
    edge_idx: np.ndarray
    edge_val: np.ndarray
    damp: int
    kind: int
    creg: int
    ell: int
    has_sat: bool
    lanes_min: int
    o_agent: np.ndarray | None = None
    o_agent_vec: np.ndarray | None = None
    o_pair: np.ndarray | None = None
    o_pair_d: np.ndarray | None = None
    o_pair_start: np.ndarray | None = None
    o_edge_idx: np.ndarray | None = None
    o_edge_val: np.ndarray | None = None
    o_ell: int | None = None
    adaptive: bool | None = None
    coll: np.ndarray | None = None

    @classmethod
    def build(cls, loop: LoopPack, obs: ObsPack | None = None, **head) -> PeriodPlan:
        """The plan of the head fields ``n_steps`` ... ``score_scale`` (keywords), the
        integrator's ``loop`` and the observer's ``obs`` (None: no observer fields, a plan only
        :func:`~formation_env.compiled.specialise.structure` reads)."""
        fields = {**head, **loop._asdict()}
        if obs is not None:
            fields.update({_OBS_FIELD[k]: v for k, v in obs._asdict().items()})
        return cls(**fields)


_OBS_FIELD = {name: name if name in ("adaptive", "coll") else f"o_{name}"
              for name in ObsPack._fields}
""":class:`~formation_env.compiled.observe.ObsPack`'s fields by their :class:`PeriodPlan` names."""


@_njit
def control_period(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                   nv, nr, obs, err_out, stats, steps, reason, terminated, truncated, rewards,
                   n_steps, h, method, apply, rot, inv_tau, state_limit, collision_dist,
                   max_steps, score, score_scale,
                   planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat,
                   lanes_min, o_agent, o_agent_vec, o_pair, o_pair_d, o_pair_start, o_edge_idx,
                   o_edge_val, o_ell, adaptive, coll):
    """One control period of a batch of episodes (the arguments of
    :func:`~formation_env.compiled.loop.integrate`, then those of
    :func:`~formation_env.compiled.observe.observe_batch`, in place), then per episode:

    - ``steps += 1``;
    - the outcome: ``reason`` 2 when the largest ``|entry|`` of q, p, theta is not below
      ``state_limit`` (NaN included: the episode's q, p, theta, acc are put back to their values
      at the start; ``obs, err, stats`` keep the summary of the state that blew up), else 1 when
      the smallest distance is below ``collision_dist``, else 3 when ``steps`` reached
      ``max_steps``, else 0; ``terminated`` = reason 1 or 2, ``truncated`` = reason 3;
    - with ``score``: ``rewards`` (B, N) = the mean edge score
      :func:`~formation_env.envs.rewards.edge_scores` with ``score_scale`` = ERROR_SCALE d (the
      ``bounded`` reward without local or effort terms, before a termination zeroes it; at most
      :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK` edges).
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


@_njit
def control_period_claimed(counter, chunk, q, p, th, acc, uext, m, c, cy, sy, u_first,
                           uref_first, lam_first, ulag, nv, nr, obs, err_out, stats, steps,
                           reason, terminated, truncated, rewards, *plan):
    """:func:`control_period` over the batch's chunks of ``chunk`` episodes, claimed one at a
    time from ``counter`` (:func:`~formation_env.compiled.threads.claim`) until none is left; threads
    that call it at once with the same arguments share the batch. ``plan``: the period's constant
    arguments (``CompiledPeriod.plan``). Every episode is computed alone, so the numbers do
    not depend on the chunks or on which thread ran them."""
    nb = q.shape[0]
    while True:
        lo = claim(counter) * chunk
        if lo >= nb:
            return
        hi = min(nb, lo + chunk)
        control_period(q[lo:hi], p[lo:hi], th[lo:hi], acc[lo:hi], uext[lo:hi], m[lo:hi],
                       c[lo:hi], cy[lo:hi], sy[lo:hi], u_first[lo:hi], uref_first[lo:hi],
                       lam_first[lo:hi], ulag[lo:hi], nv[lo:hi], nr[lo:hi], obs[lo:hi],
                       err_out[lo:hi], stats[lo:hi], steps[lo:hi], reason[lo:hi],
                       terminated[lo:hi], truncated[lo:hi], rewards[lo:hi], *plan)


@_njit
def rollout_periods_claimed(counter, chunk, q, p, th, acc, steps, uext, m, c, cy, sy, ulag, nv,
                            nr, max_err, rms_err, peak_lam, effort, ep_return, reason_out, alive,
                            q_first, n_periods, obs_total, r_min, *plan):
    """:func:`rollout_periods` over the batch's chunks of ``chunk`` episodes, claimed as in
    :func:`control_period_claimed` (the chunk holding row 0 records ``q_first``)."""
    nb = q.shape[0]
    while True:
        lo = claim(counter) * chunk
        if lo >= nb:
            return
        hi = min(nb, lo + chunk)
        rollout_periods(q[lo:hi], p[lo:hi], th[lo:hi], acc[lo:hi], steps[lo:hi], uext[lo:hi],
                        m[lo:hi], c[lo:hi], cy[lo:hi], sy[lo:hi], ulag[lo:hi], nv[lo:hi],
                        nr[lo:hi], max_err[lo:hi], rms_err[lo:hi], peak_lam[lo:hi],
                        effort[lo:hi], ep_return[lo:hi], reason_out[lo:hi], alive[lo:hi],
                        q_first, lo == 0, n_periods, obs_total, r_min, *plan)


@_njit
def rollout_periods(q, p, th, acc, steps, uext, m, c, cy, sy, ulag, nv, nr,
                    max_err, rms_err, peak_lam, effort, ep_return, reason_out, alive,
                    q_first, first, n_periods, obs_total, r_min,
                    n_steps, h, method, apply, rot, inv_tau, state_limit, collision_dist,
                    max_steps, score, score_scale,
                    planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat,
                    lanes_min, o_agent, o_agent_vec, o_pair, o_pair_d, o_pair_start, o_edge_idx,
                    o_edge_val, o_ell, adaptive, coll):
    """``n_periods`` control periods of a batch under a constant input ``uext``, recording what
    :func:`formation_env.evaluation.rollout` records after every period, in place:
    ``max_err, rms_err`` (B, S+1) (column 0 filled by the caller: column k+1 after period k),
    ``peak_lam, effort, ep_return, reason_out, alive`` (B,), and, with ``first`` (row 0 of this
    batch is the rollout's first seed), ``q_first`` (S+1, N, 3) (row 0 filled by the caller).

    Each period is :func:`control_period` (the arguments after ``r_min`` are its constant ones,
    ``CompiledPeriod.plan``), then what :meth:`FormationTask.transition
    <formation_env.envs.task.FormationTask.transition>` adds on the default reward: a put-back
    (non-finite) episode is observed again at its restored state, a terminated one earns
    ``r_min``. Values are recorded while an episode is ``alive`` and held after it ended (it keeps
    stepping, as in the Python loop); once every episode has ended the remaining columns hold
    the last values. All reductions are numpy's (:func:`~formation_env.compiled.reduce.block_sum`, at most
    :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK` edges and agents), so the records have the Python loop's bits.
    """
    nb, n = q.shape[0], q.shape[1]
    ne = o_edge_idx.shape[1]
    obs = np.empty((nb, obs_total), dtype=np.float32)
    err = np.empty((nb, ne))
    stats = np.empty((nb, 7))
    u0 = np.empty_like(q)
    ur0 = np.empty_like(q)
    lam0 = np.empty((nb, n))
    reason = np.empty(nb, dtype=np.int64)
    terminated = np.empty(nb, dtype=np.bool_)
    truncated = np.empty(nb, dtype=np.bool_)
    rewards = np.empty((nb, n))
    sq = np.empty(ne)
    row = np.empty(n)
    n_alive = 0
    for b in range(nb):
        if alive[b]:
            n_alive += 1
    if n_alive == 0:
        return
    for k in range(n_periods):
        control_period(q, p, th, acc, uext, m, c, cy, sy, u0, ur0, lam0, ulag,
                       nv, nr, obs, err, stats, steps, reason, terminated, truncated, rewards,
                       n_steps, h, method, apply, rot, inv_tau, state_limit, collision_dist,
                       max_steps, score, score_scale,
                       planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat,
                       lanes_min, o_agent, o_agent_vec, o_pair, o_pair_d, o_pair_start,
                       o_edge_idx, o_edge_val, o_ell, adaptive, coll)
        put_back = False
        for b in range(nb):
            if reason[b] == 2:
                put_back = True
        if put_back:  # summarise the restored state (the others' rows come out unchanged)
            observe_batch(q, p, th, c, m, cy, sy, nv, nr, obs, err, stats,
                          rot, o_agent, o_agent_vec, o_pair, o_pair_d, o_pair_start, o_edge_idx,
                          o_edge_val, o_ell, adaptive, coll)
        if first:
            if alive[0]:
                q_first[k + 1] = q[0]
            else:
                q_first[k + 1] = q_first[k]
        for b in range(nb):
            if not alive[b]:
                max_err[b, k + 1] = max_err[b, k]
                rms_err[b, k + 1] = rms_err[b, k]
                continue
            max_err[b, k + 1] = _max_abs(err[b], ne)
            for j in range(ne):
                sq[j] = err[b, j] * err[b, j]
            rms_err[b, k + 1] = np.sqrt((0.0 + block_sum(sq, ne)) / ne)
            lm = _max_abs(lam0[b], n)
            pk = peak_lam[b]
            peak_lam[b] = np.nan if (pk != pk or lm != lm) else max(pk, lm)
            effort[b] = acc[b, 2]
            for a in range(n):
                row[a] = r_min if terminated[b] else rewards[b, a]
            ep_return[b] += (0.0 + block_sum(row, n)) / n
            reason_out[b] = reason[b]
            if terminated[b] or truncated[b]:
                alive[b] = False
                n_alive -= 1
        if n_alive == 0:  # every episode has ended: hold the last values
            for j in range(k + 2, n_periods + 1):
                for b in range(nb):
                    max_err[b, j] = max_err[b, k + 1]
                    rms_err[b, j] = rms_err[b, k + 1]
                if first:
                    q_first[j] = q_first[k + 1]
            return
