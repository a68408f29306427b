"""One control period of :class:`~formation_env.envs.task.FormationTask`, behind one interface.

A period takes the batch ``b`` and the command ``u_ext`` (B, N, 3, world frame, N) held over it
(after the action delay) and, in place: integrates the plant, updates the actuator's output,
counts the step, measures the new state (with sensor noise drawn from ``rng``) and judges it
(the reason codes of :data:`~formation_env.envs.task.REASONS`; an episode whose state stopped
being finite is put back to its state at the start). It returns :data:`PeriodResult`: ``(u, lam,
u_ref, summary, (reason, terminated, truncated), rewards)``, ``rewards`` being the default
reward when the backend scores it, else None (the task scores it).

Two backends:

- :class:`SteppedPeriod` (numpy, and the sampled reference of ``reference_input="measured"``,
  which updates the estimate between the integration and the measurement): the steps one by one.
- :class:`FusedPeriod` (numba with the reference inside the integrator): the whole period in one
  compiled call, :class:`~formation_env.compiled.dispatch.CompiledPeriod`, which also scores the
  default reward. The same numbers, bit for bit.

The task picks the backend when it is built (numba and the reference inside the integrator: fused;
else stepped) and keeps it as :attr:`FormationTask.period
<formation_env.envs.task.FormationTask>`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from ..compiled import PAIRWISE_BLOCK, CompiledPeriod
from .actuation import Actuation
from .batch import Batch, Stat, Summary
from .options import Episode
from .sensing import Rng, Sensing

Outcome = tuple[np.ndarray, np.ndarray, np.ndarray]
"""``(reason, terminated, truncated)`` (B,) of a period."""
PeriodResult = tuple[np.ndarray, np.ndarray, np.ndarray, Summary, Outcome, np.ndarray | None]
"""``(u, lam, u_ref, summary, outcome, rewards)``: the applied force, the multipliers and the
reference force at the period's start (B, N, 3), (B, N), (B, N, 3); the summary of the new state;
the outcome; the default reward (B, N) when the backend scores it, else None."""


class Period(Protocol):
    """The interface of a control period's backend."""

    fused: bool
    """Whether the period is one compiled call (:class:`FusedPeriod`)."""

    def __call__(self, b: Batch, u_ext: np.ndarray, rng: Rng) -> PeriodResult:
        """Run one control period of ``b`` under the held command ``u_ext``, in place."""
        ...


class SteppedPeriod:
    """The control period step by step: integrate (``advance``), update the actuator's output,
    update a sampled estimate (``theta_rate_dt``), count the step, measure the new state
    (``summarize``) and judge it.

    Parameters
    ----------
    advance : callable ``(b, u_ext) -> (u, lam, u_ref)``
        Integrates one period in place (:meth:`FormationTask.advance
        <formation_env.envs.task.FormationTask.advance>`).
    summarize : callable ``(b, rng) -> Summary``
        Measures a state (:meth:`FormationTask.summarize
        <formation_env.envs.task.FormationTask.summarize>`).
    actuation : Actuation
        The actuation model (its lag's output at the period's end).
    episode : Episode
        The config's ``episode`` group (collision distance, episode length).
    state_limit : float
        The largest magnitude of a finite state (:data:`~formation_env.envs.task.STATE_LIMIT`).
    theta_rate_dt : float or None
        With a sampled adaptive reference, the period ``dt`` over which the sampled estimate rate
        ``b.theta_dot_meas`` is held; else None.
    compiled_advance : bool
        Whether ``advance`` is compiled (then its floating-point warnings are not silenced).
    """

    fused = False

    def __init__(self, advance: Callable[[Batch, np.ndarray], tuple[Any, Any, Any]],
                 summarize: Callable[[Batch, Rng], Summary], actuation: Actuation,
                 episode: Episode, state_limit: float, theta_rate_dt: float | None,
                 compiled_advance: bool) -> None:
        self.advance = advance
        self.summarize = summarize
        self.actuation = actuation
        self.collision_dist = episode.collision_dist
        self.max_steps = episode.max_steps
        self.state_limit = state_limit
        self.theta_rate_dt = theta_rate_dt
        self.compiled_advance = compiled_advance
        self._max_abs, self._min_dist = int(Stat.MAX_ABS_STATE), int(Stat.MIN_DISTANCE)

    def __call__(self, b: Batch, u_ext: np.ndarray, rng: Rng) -> PeriodResult:
        """One period (see the class); the summary of a put-back episode is still that of the
        state that blew up (the task measures it again)."""
        before = (b.q.copy(), b.p.copy(), b.theta.copy(), b.acc.copy())
        if self.compiled_advance:
            u, lam, u_ref = self.advance(b, u_ext)
        else:
            with np.errstate(all="ignore"):
                u, lam, u_ref = self.advance(b, u_ext)
        self.actuation.output(b, u_ext)
        if self.theta_rate_dt is not None:  # the estimate, sampled and held
            b.theta += self.theta_rate_dt * b.theta_dot_meas
        b.steps += 1
        # a state that blew up in this period may overflow float32 or a product while it is
        # summarised; it is detected just below and rolled back, so those warnings are noise
        with np.errstate(over="ignore", invalid="ignore"):
            summary = self.summarize(b, rng)
        bad = ~(summary.stats[:, self._max_abs] < self.state_limit)
        if bad.any():
            for dst, src in zip((b.q, b.p, b.theta, b.acc), before, strict=True):
                dst[bad] = src[bad]
        collided = summary.stats[:, self._min_dist] < self.collision_dist
        reason = np.where(bad, 2, np.where(collided, 1, 0))
        terminated = reason > 0
        truncated = ~terminated & (b.steps >= self.max_steps)
        reason[truncated] = 3
        return u, lam, u_ref, summary, (reason, terminated, truncated), None


class FusedPeriod:
    """The control period as one compiled call
    (:class:`~formation_env.compiled.dispatch.CompiledPeriod`): the sensor noise is drawn first
    (nothing else draws in between), then the call integrates, observes, judges and
    (``kernel.scored``) scores; the actuator's output and the own-state blocks of the new state
    (its step counted) follow.

    Parameters
    ----------
    kernel : CompiledPeriod
        The compiled period with this task's constants.
    sensing : Sensing
        The sensing model (the kernels' noise and frames).
    actuation : Actuation
        The actuation model (its lag's output at the period's end).
    summary_arrays : callable ``nb -> (obs, err, stats)``
        Fresh output arrays of a measurement of ``nb`` episodes.
    own_blocks : callable ``(obs, b) -> None`` or None
        Fills the own-state blocks of the new state (None: none is on).
    """

    fused = True

    def __init__(self, kernel: CompiledPeriod, sensing: Sensing, actuation: Actuation,
                 summary_arrays: Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]],
                 own_blocks: Callable[[np.ndarray, Batch], None] | None) -> None:
        self.kernel = kernel
        """The compiled period (its ``plan``, ``kernels_for``, ``claimed_for``)."""
        self.sensing = sensing
        self.actuation = actuation
        self.summary_arrays = summary_arrays
        self.own_blocks = own_blocks

    def __call__(self, b: Batch, u_ext: np.ndarray, rng: Rng) -> PeriodResult:
        """One period (see the class)."""
        nv, nr, cy, sy = self.sensing.kernel_inputs(b.yaw, rng)
        obs, err, stats = self.summary_arrays(b.q.shape[0])
        u, lam, u_ref, outcome, rewards = self.kernel(
            b.q, b.p, b.theta, b.acc, b.steps, np.ascontiguousarray(u_ext), b.m, b.c, cy, sy,
            b.u_lag, nv, nr, obs, err, stats)
        self.actuation.output(b, u_ext)
        if self.own_blocks is not None:  # the own-state blocks of the new state
            with np.errstate(over="ignore", invalid="ignore"):
                self.own_blocks(obs, b)
        return u, lam, u_ref, Summary(obs, err, stats), outcome, rewards


def scores_default_reward(reward: str, local_ratio: float, effort_coef: float,
                          n_edges: int) -> bool:
    """Whether the compiled period can score the reward: the default ``bounded`` reward without
    a local share or an effort term, on at most :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK`
    edges."""
    return reward == "bounded" and not local_ratio and not effort_coef and n_edges <= PAIRWISE_BLOCK


def fits_pairwise_block(n: int) -> bool:
    """Whether ``n`` terms are summed by the compiled kernels in numpy's order (at most
    :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK`)."""
    return n <= PAIRWISE_BLOCK

