"""The state of a batch of episodes and what a period returns: :class:`Batch`, :class:`Summary`,
:class:`Transition`, and the columns :class:`Stat` of a summary's ``stats``.

Defined apart from :class:`~formation_env.envs.task.FormationTask` so that its parts
(:mod:`~formation_env.envs.sensing`, :mod:`~formation_env.envs.actuation`,
:mod:`~formation_env.envs.period`) read the same types; :mod:`formation_env.envs.task`
re-exports them under their old names.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import IntEnum

import numpy as np


class Stat(IntEnum):
    """Columns of ``stats`` of :class:`Summary`."""

    KINETIC = 0  # sum_i |p_i|^2 / 2 m_i, J
    SPRING = 1  # H_s, J
    ESTIMATE = 2  # estimate term of V, sum (theta - c)^2 / 2 gamma (adaptive reference), else 0
    GRAVITY = 3  # gravity potential, J
    MIN_DISTANCE = 4  # smallest distance over the collision pairs, m
    MAX_ABS_STATE = 5  # max |entry| of q, p, theta; NaN if any entry is NaN
    TEAM_REWARD = 6  # -mean_k e_k^2, m^2


STATS_FIELDS = tuple(s.name.lower() for s in Stat)
"""Names of the columns of ``stats`` of :class:`Summary`, in order."""
N_STATS = len(STATS_FIELDS)


@dataclass
class Summary:
    """Observations and summaries of a batch: ``obs`` (B, total) float32, ``err`` (B, E) edge
    errors in m, ``stats`` (B, 7) with the columns of :class:`Stat` (:data:`STATS_FIELDS`)."""

    obs: np.ndarray
    err: np.ndarray
    stats: np.ndarray

    def stat(self, name: str | Stat) -> np.ndarray:
        """Column ``name`` (one of :data:`STATS_FIELDS`, or a :class:`Stat`) of ``stats``, (B,)."""
        col = name if isinstance(name, Stat) else Stat[name.upper()]
        return self.stats[:, col]


@dataclass
class Transition:
    """Result of one control period for B episodes."""

    rewards: np.ndarray  # (B, N)
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    reason: np.ndarray  # (B,) int code into REASONS
    u: np.ndarray  # (B, N, 3) applied force at the start of the period
    lam: np.ndarray  # (B, N)
    u_ref: np.ndarray  # (B, N, 3)
    summary: Summary  # of the new state


@dataclass
class Batch:
    """State of B episodes. Arrays have a leading batch dimension.

    ``q, p, theta`` (B, N, 3); ``acc`` (B, 3) running integrals (see
    :mod:`formation_env.core.integrate`); ``m`` (B, N) and ``c`` (B, N, 3) the true plant
    parameters of each episode; ``yaw`` (B, N) each agent's frame; ``steps`` (B,) int; then the
    state of the sensing and actuation models (see :meth:`FormationTask.sense
    <formation_env.envs.task.FormationTask.sense>`).
    """

    q: np.ndarray
    p: np.ndarray
    theta: np.ndarray
    acc: np.ndarray
    m: np.ndarray
    c: np.ndarray
    yaw: np.ndarray
    steps: np.ndarray
    # sensing and actuation state (empty along their second axis when the option is off):
    held: np.ndarray  # (B, P, 4) last received neighbour blocks (agent frame)
    age: np.ndarray  # (B, P) control periods since each neighbour block was received
    valid: np.ndarray  # (B, P) 1 where the neighbour block holds a measurement, else 0
    obs_hist: np.ndarray  # (B, obs_delay, total) measurements not yet delivered, oldest first
    cmd_hist: np.ndarray  # (B, act_delay, N, 3) commands not yet applied, oldest first
    u_lag: np.ndarray  # (B, N, 3) actuator output (world frame, N)
    u_meas: np.ndarray  # (B, N, 3) sampled reference force from the observations (world, N)
    theta_dot_meas: np.ndarray  # (B, N, 3) sampled estimate rate from the observations

    def take(self, idx: np.ndarray | slice | int) -> Batch:
        """A copy of episodes ``idx``."""
        return Batch(**{k: np.array(v[idx], copy=True) for k, v in asdict(self).items()})

    @staticmethod
    def concat(parts: list[Batch]) -> Batch:
        """The episodes of ``parts``, in order, in one batch."""
        return Batch(**{k: np.concatenate([getattr(p, k) for p in parts])
                        for k in Batch.__dataclass_fields__})

    def put(self, idx: np.ndarray | slice | int, other: Batch) -> None:
        """Write ``other``'s episodes into episodes ``idx``, in place."""
        for k, v in asdict(other).items():
            getattr(self, k)[idx] = v
