"""The control period of :class:`~formation_env.envs.task.FormationTask` as one compiled call.

On the compiled path (numba, a reference evaluated inside the integrator) one call of
:func:`control_period` does what ``FormationTask._period`` and the reward do step by step with numpy:
integrate the period (:func:`~formation_env.core.kernels.integrate`), observe the new state
(:func:`~formation_env.core.kernels.observe_batch`), count the step, judge it (the reason codes of
:data:`~formation_env.envs.task.REASONS`, putting back an episode whose state stopped being
finite) and, for the default reward, score it. The numbers are the same bit for bit (the sums in
numpy's order); a step costs one call from Python instead of some forty small numpy operations.
"""

from __future__ import annotations

import numpy as np

from ..core import kernels, specialise
from ..core.kernels import (
    METHOD_CODE,
    CompiledLoop,
    Observer,
    _njit,
    claim,
    integrate,
    observe_batch,
    run_claimed,
)

PAIRWISE_BLOCK = 128
"""Up to this many terms numpy sums a contiguous axis without splitting it (the compiled period
scores the reward of formations with at most this many edges)."""

CLAIM_CHUNK = 128
"""The largest chunk of episodes that a thread claims at a time when a large batch's period runs
on several threads (:func:`control_period_claimed`; smaller batches get smaller chunks, see
:func:`~formation_env.core.kernels.run_claimed`): a multiple of the integrator's
:data:`~formation_env.core.kernels.LANES`, and small enough that the threads finish close
together when one of them is slowed (~80 us of work each on this package's reference machine)."""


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
def row_mean(x):
    """``x.mean(axis=1)`` of a C-contiguous (B, K) float64 array, 1 <= K <= :data:`PAIRWISE_BLOCK`,
    with numpy's bits (``np.add.reduce`` of each row, :func:`block_sum`, divided by K) without
    numpy's per-row reduction overhead on short rows."""
    nb, nk = x.shape
    out = np.empty(nb)
    if nk < 8:  # block_sum's plain loop, written here (a call per row costs more than the sum)
        for b in range(nb):
            res = -0.0
            for k in range(nk):
                res += x[b, k]
            out[b] = (0.0 + res) / nk
        return out
    for b in range(nb):
        out[b] = (0.0 + block_sum(x[b], nk)) / nk
    return out


@_njit
def unpack_columns(a, flat, n):
    """``out = zeros((B, n, 3)); out.reshape(B, -1)[:, flat] = a`` for a (B, K) numeric array
    (the vector env's centralized actions, each entry converted to float64 as numpy does)."""
    nb, nc = a.shape
    out = np.zeros((nb, n * 3))
    for b in range(nb):
        for k in range(nc):
            out[b, flat[k]] = a[b, k]
    return out.reshape(nb, n, 3)


def mean_rows(x: np.ndarray) -> np.ndarray:
    """``x.mean(axis=1)`` of a (B, K) float64 array, by :func:`row_mean` where it applies (numba,
    1 <= K <= :data:`PAIRWISE_BLOCK`), else numpy: the same numbers either way."""
    if (kernels.available() and x.dtype == np.float64 and x.ndim == 2
            and 1 <= x.shape[1] <= PAIRWISE_BLOCK):
        return row_mean(np.ascontiguousarray(x))
    return x.mean(axis=1)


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
    - the outcome: ``reason`` 2 when the largest ``|entry|`` of q, p, theta is not below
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


@_njit
def control_period_claimed(counter, chunk, q, p, th, acc, uext, m, c, cy, sy, u_first,
                           uref_first, lam_first, ulag, nv, nr, obs, err_out, stats, steps,
                           reason, terminated, truncated, rewards, *plan):
    """:func:`control_period` over the batch's chunks of ``chunk`` episodes, claimed one at a
    time from ``counter`` (:func:`~formation_env.core.kernels.claim`) until none is left; threads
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


class CompiledPeriod:
    """:func:`control_period` for one task: its constant arguments, built once, and the call.

    ``loop`` and ``observer`` hold the packed plant, controller and observation layout;
    ``n_steps`` steps of size ``h`` of ``method`` per period, frames turned (``rot``), the
    controller added to the input (``apply_controller``), actuator time constant ``tau`` (0:
    none), the outcome's thresholds, and ``score_scale`` (E,) = ERROR_SCALE d to score the
    default reward (None: the caller computes the reward; E at most :data:`PAIRWISE_BLOCK`).
    ``noiseless``: the task never passes sensor noise (``nv``, ``nr`` are always zeros), which
    lets the specialised kernels add 0.0 instead of reading them.
    """

    def __init__(self, loop: CompiledLoop, observer: Observer, n_steps: int, h: float,
                 method: str, rot: bool, apply_controller: bool, tau: float,
                 state_limit: float, collision_dist: float, max_steps: int,
                 score_scale: np.ndarray | None, noiseless: bool = False):
        self.scored = score_scale is not None
        self.noiseless = bool(noiseless)
        if self.scored and len(score_scale) > PAIRWISE_BLOCK:
            raise ValueError(f"the compiled period scores at most {PAIRWISE_BLOCK} edges")
        scale = np.ones(1) if score_scale is None else np.array(score_scale, np.float64)
        self.plan = (int(n_steps), float(h), METHOD_CODE[method], bool(apply_controller),
                     bool(rot), 1.0 / tau if tau > 0 else 0.0, float(state_limit),
                     float(collision_dist), int(max_steps), self.scored, scale, *loop.packed,
                     *observer.packed)
        self.lanes_min = loop.lanes_min  # smaller batches (or larger formations) run rows
        # the module of core.specialise, loaded at the first large batch (False: it could not be)
        self._specialised = None

    def kernels_for(self, nb: int):
        """``(control_period, rollout_periods)`` for a batch of ``nb`` episodes: from
        :mod:`formation_env.core.specialise` (the same numbers, specialised to this task) for
        batches of at least :data:`~formation_env.core.specialise.MIN_BATCH` episodes that run on
        the vectorised integrator, unless ``FORMATION_ENV_SPECIALISE=0``; else this module's.
        If the specialised module cannot be made (e.g. its cache directory cannot be written),
        one warning says why and this task keeps the generic kernels."""
        if (nb < max(specialise.MIN_BATCH, self.lanes_min) or self._specialised is False
                or not specialise.enabled()):
            return control_period, rollout_periods
        if self._specialised is None:
            try:
                self._specialised = specialise.load(specialise.structure(
                    self.plan, noiseless=self.noiseless))
            except (OSError, SyntaxError, specialise.GenerationError) as err:
                import warnings

                warnings.warn(f"formation_env: no specialised kernel for this task "
                              f"({type(err).__name__}: {err}); using the generic kernels (the "
                              "same numbers, slower at large batches). If the cache directory "
                              f"{specialise.cache_dir()} cannot be written, set "
                              f"{specialise.CACHE_VAR} to a writable directory",
                              RuntimeWarning, stacklevel=3)
                self._specialised = False
                return control_period, rollout_periods
        return self._specialised.control_period, self._specialised.rollout_periods

    def claimed_for(self, nb: int):
        """``(control_period_claimed, rollout_periods_claimed)`` of the module
        :meth:`kernels_for` picks for ``nb``: the drivers that share a batch between threads."""
        if self.kernels_for(nb)[0] is control_period:
            return control_period_claimed, rollout_periods_claimed
        mod = self._specialised
        return mod.control_period_claimed, mod.rollout_periods_claimed

    def __getstate__(self):
        # a module does not pickle: a copy loads it again (from the cache) when it needs it
        state = self.__dict__.copy()
        if state.get("_specialised") is not False:
            state["_specialised"] = None
        return state

    def __call__(self, q, p, theta, acc, steps, u_ext, m, c, cy, sy, u_lag, nv, nr, obs, err,
                 stats):
        """One period of a batch (arrays as :func:`control_period` takes them, all C-contiguous
        of the batch's shapes; with :attr:`noiseless`, ``nv`` and ``nr`` must be zeros: the
        specialised kernels do not read them). Returns ``(u, lam, u_ref, (reason, terminated,
        truncated), rewards)``, the rewards None when not scored."""
        nb, n = q.shape[:2]
        u0 = np.empty_like(q)
        ur0 = np.empty_like(q)
        lam0 = np.empty((nb, n))
        reason = np.empty(nb, dtype=np.int64)
        terminated = np.empty(nb, dtype=np.bool_)
        truncated = np.empty(nb, dtype=np.bool_)
        rewards = np.empty((nb, n))
        args = (q, p, theta, acc, u_ext, m, c, cy, sy, u0, ur0, lam0, u_lag, nv, nr, obs, err,
                stats, steps, reason, terminated, truncated, rewards, *self.plan)
        if nb < kernels.STEP_PARALLEL_MIN_BATCH or kernels.n_threads() <= 1:
            (control_period if nb < specialise.MIN_BATCH else self.kernels_for(nb)[0])(*args)
        else:
            run_claimed(self.claimed_for(nb)[0], CLAIM_CHUNK, args)
        return u0, lam0, ur0, (reason, terminated, truncated), rewards if self.scored else None


@_njit
def _max_abs(x, n):
    """``np.abs(x[:n]).max()`` with numpy's NaN rule (NaN when any entry is NaN)."""
    big = abs(x[0])
    nan_seen = big != big
    for i in range(1, n):
        v = abs(x[i])
        if v != v:
            nan_seen = True
        elif v > big:
            big = v
    return np.nan if nan_seen else big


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
    the last values. All reductions are numpy's (:func:`block_sum`, at most
    :data:`PAIRWISE_BLOCK` edges and agents), so the records have the Python loop's bits.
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
