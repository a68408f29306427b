"""One batched stepper: B episodes of one task with per-episode generators and reset masks.

:class:`BatchedEpisodes` is what every batched consumer drives: the Gymnasium vector env
(:mod:`formation_env.envs.vector`), the Stable-Baselines3 adapter (:mod:`formation_env.envs.sb3`)
and the evaluation harness. Episode b draws everything random (initial state, plant parameters,
frames, sensor noise) from its own generator, so with seed ``s + b`` it is bit for bit the single
env reset with seed ``s + b``, through any number of resets.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium.utils import seeding

from ..core import checks
from .task import Batch, FormationTask, Summary, Transition

MAX_NUM_ENVS = 2**20
"""The most episodes one batched stepper holds (each has its own generator, built in a Python
loop, and its own state)."""


class BatchedEpisodes:
    """B episodes of ``task``, stepped as one batch.

    ``batch`` holds the state (None before the first :meth:`reset`); ``summary`` the observations,
    edge errors and statistics of the current state of every episode.
    """

    def __init__(self, task: FormationTask, num_envs: int) -> None:
        self.task = task
        self.num_envs = checks.integer("num_envs", num_envs, 1, MAX_NUM_ENVS)
        self.rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self.batch: Batch | None = None
        self.summary: Summary | None = None

    def seed(self, seeds: int | Sequence[int | None] | np.ndarray | None,
             mask: np.ndarray | None = None) -> None:
        """New generators: ``seeds`` is one int (episode b gets ``seed + b``) or one per episode
        (``None`` keeps that episode's generator).

        ``mask`` (B,) bool: only the episodes where it is True take their seed, the others keep
        their generators (a reset by mask, as Gymnasium's ``SyncVectorEnv`` resets only the
        masked envs, env b with ``seed + b`` or ``seeds[b]``)."""
        if seeds is None:
            return
        if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, (bool, np.bool_)):
            first = checks.seed("seed", seeds, self.num_envs)
            seeds = [first + b for b in range(self.num_envs)]
        elif isinstance(seeds, (list, tuple, range)) or (isinstance(seeds, np.ndarray)
                                                         and seeds.ndim == 1):
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds, got "
                                 f"{len(seeds)}")
            seeds = [None if s is None else checks.seed(f"seed[{b}]", s)
                     for b, s in enumerate(seeds)]
        else:
            raise TypeError(f"seed must be None, an int >= 0 or a list of {self.num_envs} seeds "
                            f"(None keeps that env's generator), got {type(seeds).__name__} "
                            f"{seeds!r}")
        for b, s in enumerate(seeds):
            if s is not None and (mask is None or mask[b]):
                self.rngs[b] = seeding.np_random(s)[0]

    def noise_rngs(self, idx: Sequence[int] | np.ndarray | None = None
                   ) -> list[np.random.Generator] | None:
        """The generators that draw the sensor model's random numbers (noise, dropout) of
        episodes ``idx`` (None: when the sensor model draws none)."""
        if not self.task.needs_rng:
            return None
        return self.rngs if idx is None else [self.rngs[b] for b in idx]

    def reset(self, mask: np.ndarray | None = None) -> Summary:
        """Start new episodes: all of them (``mask=None``) or those where ``mask`` (B,) is True.

        Returns the summary of the whole batch: a new one, with fresh rows for the reset
        episodes (arrays this stepper returned before are never written to, so a caller may hand
        them out without copying).
        """
        task = self.task
        if mask is None or self.batch is None:
            self.batch = Batch.concat([task.sample(g, 1) for g in self.rngs])
            self.summary = task.reset_observation(self.batch, self.noise_rngs())
            return self.summary
        idx = np.flatnonzero(mask)
        if idx.size:
            fresh_batch = Batch.concat([task.sample(self.rngs[b], 1) for b in idx])
            fresh = task.reset_observation(fresh_batch, self.noise_rngs(idx))
            self.batch.put(idx, fresh_batch)
            s = self.summary = _copy(self.summary)  # type: ignore[arg-type]  # (set with batch)
            s.obs[idx], s.err[idx], s.stats[idx] = fresh.obs, fresh.err, fresh.stats
        return self.summary  # type: ignore[return-value]

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> Transition:
        """One control period for every episode (or those where ``active`` (B,) is True; the
        others keep their state and draw nothing). ``actions`` (B, N, 3) are validated."""
        if self.batch is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        task = self.task
        if active is None or active.all():
            tr = task.transition(self.batch, actions, self.noise_rngs())
            self.summary = tr.summary
            return tr
        idx = np.flatnonzero(active)
        nb, n = self.num_envs, task.n_agents
        if idx.size == 0:
            z3 = np.zeros((nb, n, 3))
            no = np.zeros(nb, dtype=bool)
            return Transition(np.zeros((nb, n)), no, no.copy(), np.zeros(nb, dtype=np.int64), z3,
                              np.zeros((nb, n)), z3.copy(),
                              _copy(self.summary))  # type: ignore[arg-type]  # (set with batch)
        sub = self.batch.take(idx)
        part = task.transition(sub, actions[idx], self.noise_rngs(idx))
        self.batch.put(idx, sub)
        s = self.summary = _copy(self.summary)  # type: ignore[arg-type]  # (set with batch)
        s.obs[idx], s.err[idx], s.stats[idx] = part.summary.obs, part.summary.err, \
            part.summary.stats
        return _expand(part, idx, nb, s)


def _copy(s: Summary) -> Summary:
    return Summary(s.obs.copy(), s.err.copy(), s.stats.copy())


def _expand(part: Transition, idx: np.ndarray, nb: int, summary: Summary) -> Transition:
    """A transition of episodes ``idx`` spread over the whole batch (zeros elsewhere)."""
    def put(x: np.ndarray, fill: int = 0) -> np.ndarray:
        out = np.full((nb, *x.shape[1:]), fill, dtype=x.dtype)
        out[idx] = x
        return out

    return Transition(put(part.rewards), put(part.terminated), put(part.truncated),
                      put(part.reason), put(part.u), put(part.lam), put(part.u_ref), summary)
