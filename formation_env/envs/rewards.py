"""Rewards of the formation envs, as pure functions of edge errors and actions.

``reward="bounded"`` (the default from v1 on) is a per-step reward in [R_MIN, R_MAX] = [0, 1]:

.. math::

    s_k = \\frac{1}{1 + (e_k / (\\sigma d_k))^2}, \\qquad
    r_i = (1 - w) \\big[(1 - \\rho)\\,\\overline{s}_{\\text{all}} + \\rho\\,\\overline{s}_{k \\ni i}\\big]
          + w \\big(1 - \\overline{\\|a_j\\|^2 / n_j}\\big),

with :math:`e_k = \\|z_k\\| - d_k`, :math:`\\sigma` = :data:`ERROR_SCALE` (errors measured relative
to each edge's desired distance, so every task has the same scale), :math:`\\rho` = ``local_ratio``
and :math:`w` = ``effort_coef`` (in [0, 1] for this reward). Every term lies in [0, 1]; the
distance term has a heavy tail (a learner far from the formation still sees a gradient). On a
termination (collision, non-finite state) the step's reward is :data:`R_MIN` = 0 and nothing
follows: ending an episode can never score more than continuing to the time limit with any
policy, however bad, from the same state.

``reward="quadratic"`` is the v0 reward, kept by name for comparison:
:math:`r_i = (1 - \\rho)(-\\overline{e^2}) + \\rho(-\\overline{e^2}_{k \\ni i})
- w\\,\\overline{\\|a_j\\|^2}` and ``- collision_penalty`` on a termination. It is unbounded below
(a free agent falling 80 m costs ~1600 per step against a collision penalty of 100), so ending an
episode early can pay.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse

from .options import RewardOptions

if TYPE_CHECKING:
    import scipy.sparse

REWARDS = ("bounded", "quadratic")
R_MIN, R_MAX = 0.0, 1.0
"""Bounds of the ``bounded`` per-step reward."""
ERROR_SCALE = 0.1
"""sigma: the distance error (relative to d_k) at which an edge's score is 1/2."""


def edge_scores(err: np.ndarray, d: np.ndarray) -> np.ndarray:
    """:math:`s_k = 1 / (1 + (e_k / (\\sigma d_k))^2)` in (0, 1], shape of ``err`` (B, E)."""
    x = err / (ERROR_SCALE * d)
    return 1.0 / (1.0 + x * x)


def bounded(err: np.ndarray, d: np.ndarray, incidence: np.ndarray | scipy.sparse.csr_matrix,
            action: np.ndarray, free_mask: np.ndarray, n_free: np.ndarray, local_ratio: float,
            effort_coef: float) -> np.ndarray:
    """Per-agent ``bounded`` rewards (B, N) in [0, 1] of a non-terminated step.

    ``incidence`` (N, E) is the row-normalised incidence (dense or sparse) that averages over an
    agent's edges; ``action`` (B, N, 3) the validated actions (zero-padded).
    """
    s = edge_scores(err, d)
    nb, n = err.shape[0], free_mask.shape[0]
    r = np.empty((nb, n))
    r[...] = (np.add.reduce(s, axis=-1) / s.shape[-1])[:, None]  # the mean, as np.mean sums it
    if local_ratio > 0:
        local = (incidence @ s.T).T
        r = (1.0 - local_ratio) * r + local_ratio * local
    if effort_coef > 0:
        a2 = np.sum(np.where(free_mask, action, 0.0) ** 2, axis=-1) / n_free  # (B, N) in [0, 1]
        r = (1.0 - effort_coef) * r + effort_coef * (1.0 - a2.mean(axis=-1))[:, None]
    return r


def incidence_rows(edges: np.ndarray, n: int, dense: bool) -> np.ndarray | scipy.sparse.csr_matrix:
    """The row-normalised incidence (N, E) ``|B|`` of ``edges`` (E, 2) over ``n`` agents, which
    averages over each agent's edges (the local reward): dense, or sparse (``dense=False``: the
    large formations, where the dense one would not fit, e.g. 1.8 GB for random_10000)."""
    n_edges = edges.shape[0]
    cols = np.concatenate([np.arange(n_edges)] * 2)
    inc = scipy.sparse.csr_matrix((np.ones(2 * n_edges), (edges.T.ravel(), cols)), shape=(n, n_edges))
    inc = scipy.sparse.diags(1.0 / np.maximum(np.asarray(inc.sum(axis=1)).ravel(), 1.0)) @ inc
    return inc.toarray() if dense else inc.tocsr()


class Reward:
    """The reward of one task (``reward``, ``effort_coef``, ``local_ratio``,
    ``collision_penalty``).

    Parameters
    ----------
    options : RewardOptions
        The config's ``rewards`` group.
    d : ndarray (E,)
        The edges' desired distances, m.
    incidence : ndarray or sparse matrix (N, E)
        :func:`incidence_rows` of the formation.
    free_mask : ndarray (N, 3) of bool
        Each agent's free coordinates.
    n_free : ndarray (N,) of int
        Each agent's number of free coordinates.
    team_column : int
        The column of a summary's ``stats`` with :math:`-\\overline{e^2}`
        (``TEAM_REWARD`` of :class:`~formation_env.envs.batch.Stat`).
    """

    def __init__(self, options: RewardOptions, d: np.ndarray,
                 incidence: np.ndarray | scipy.sparse.csr_matrix, free_mask: np.ndarray,
                 n_free: np.ndarray, team_column: int) -> None:
        self.options = options
        self.bounded = options.reward == "bounded"
        """Whether the reward is ``bounded`` (else ``quadratic``)."""
        self.d = d
        self.incidence = incidence
        self.free_mask = free_mask
        self.n_free = n_free
        self.n_agents = int(free_mask.shape[0])
        self.team_column = team_column

    def __call__(self, err: np.ndarray, stats: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Per-agent rewards (B, N) of a non-terminated step from a summary's edge errors ``err``
        (B, E) and ``stats`` (B, 7), and the validated actions (B, N, 3)."""
        opt = self.options
        if self.bounded:
            return bounded(err, self.d, self.incidence, action, self.free_mask, self.n_free,
                           opt.local_ratio, opt.effort_coef)
        team = stats[:, self.team_column]  # -mean_k e_k^2
        r = np.empty((team.shape[0], self.n_agents))
        r[...] = team[:, None]
        if opt.local_ratio > 0:
            local = -(self.incidence @ (err * err).T).T  # (B, N)
            r = (1.0 - opt.local_ratio) * r + opt.local_ratio * local
        if opt.effort_coef > 0:
            eff = np.sum(np.where(self.free_mask, action, 0.0) ** 2, axis=(-2, -1)) / self.n_agents
            r = r - opt.effort_coef * eff[:, None]
        return r

    def end(self, rewards: np.ndarray, terminated: np.ndarray) -> None:
        """The reward of the steps that end their episode (``terminated``, (B,) bool), in place:
        :data:`R_MIN` for ``bounded`` (ending an episode earns nothing more, ever), the step's
        minus ``collision_penalty`` for ``quadratic``."""
        if self.bounded:
            rewards[terminated] = R_MIN
        else:
            rewards[terminated] -= self.options.collision_penalty
