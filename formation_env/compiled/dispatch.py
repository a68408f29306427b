"""A task's compiled control period (:class:`CompiledPeriod`): its constant arguments, built once,
and the choice between the generic kernels of :mod:`formation_env.compiled.period` and the ones
:mod:`formation_env.compiled.specialise` makes for the task's structure."""

from __future__ import annotations

import numpy as np

from .loop import METHOD_CODE, CompiledLoop
from .observe import Observer
from .period import (
    PeriodPlan,
    control_period,
    control_period_claimed,
    rollout_periods,
    rollout_periods_claimed,
)
from .reduce import PAIRWISE_BLOCK
from .specialise import CACHE_VAR, MIN_BATCH, GenerationError, cache_dir, enabled, load, structure
from .threads import STEP_PARALLEL_MIN_BATCH, n_threads, run_claimed

CLAIM_CHUNK = 128
"""The largest chunk of episodes that a thread claims at a time when a large batch's period runs
on several threads (:func:`~formation_env.compiled.period.control_period_claimed`; smaller batches
get smaller chunks, see
:func:`~formation_env.compiled.threads.run_claimed`): a multiple of the integrator's
:data:`~formation_env.compiled.lanes.LANES`, and small enough that the threads finish close
together when one of them is slowed (~80 us of work each on this package's reference machine)."""


class CompiledPeriod:
    """:func:`~formation_env.compiled.period.control_period` for one task: its constant arguments,
    built once, and the call.

    ``loop`` and ``observer`` hold the packed plant, controller and observation layout;
    ``n_steps`` steps of size ``h`` of ``method`` per period, frames turned (``rot``), the
    controller added to the input (``apply_controller``), actuator time constant ``tau`` (0:
    none), the outcome's thresholds, and ``score_scale`` (E,) = ERROR_SCALE d to score the
    default reward (None: the caller computes the reward; E at most
    :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK`).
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
        self.plan = PeriodPlan.build(
            loop.packed, observer.packed, n_steps=int(n_steps), h=float(h),
            method=METHOD_CODE[method], apply=bool(apply_controller), rot=bool(rot),
            inv_tau=1.0 / tau if tau > 0 else 0.0, state_limit=float(state_limit),
            collision_dist=float(collision_dist), max_steps=int(max_steps), score=self.scored,
            score_scale=scale)
        self.lanes_min = loop.lanes_min  # smaller batches (or larger formations) run rows
        # the module of compiled.specialise, loaded at the first large batch (False: it could not be)
        self._specialised = None

    def kernels_for(self, nb: int):
        """``(control_period, rollout_periods)`` for a batch of ``nb`` episodes: from
        :mod:`formation_env.compiled.specialise` (the same numbers, specialised to this task) for
        batches of at least :data:`~formation_env.compiled.specialise.MIN_BATCH` episodes that run on
        the vectorised integrator, unless ``FORMATION_ENV_SPECIALISE=0``; else this module's.
        If the specialised module cannot be made (e.g. its cache directory cannot be written),
        one warning says why and this task keeps the generic kernels."""
        if (nb < max(MIN_BATCH, self.lanes_min) or self._specialised is False
                or not enabled()):
            return control_period, rollout_periods
        if self._specialised is None:
            try:
                self._specialised = load(structure(
                    self.plan, noiseless=self.noiseless))
            except (OSError, SyntaxError, GenerationError) as err:
                import warnings

                warnings.warn(f"formation_env: no specialised kernel for this task "
                              f"({type(err).__name__}: {err}); using the generic kernels (the "
                              "same numbers, slower at large batches). If the cache directory "
                              f"{cache_dir()} cannot be written, set "
                              f"{CACHE_VAR} to a writable directory",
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
        """One period of a batch (arrays as :func:`~formation_env.compiled.period.control_period`
        takes them, all C-contiguous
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
        if nb < STEP_PARALLEL_MIN_BATCH or n_threads() <= 1:
            (control_period if nb < MIN_BATCH else self.kernels_for(nb)[0])(*args)
        else:
            run_claimed(self.claimed_for(nb)[0], CLAIM_CHUNK, args)
        return u0, lam0, ur0, (reason, terminated, truncated), rewards if self.scored else None

