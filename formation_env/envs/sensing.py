"""The sensing model of :class:`~formation_env.envs.task.FormationTask`: from a measurement of the
state to what the agents observe.

A measurement (:meth:`FormationTask.summarize <formation_env.envs.task.FormationTask.summarize>`)
carries the sensor noise ``obs_noise`` (:meth:`Sensing.noise`, drawn from the episodes'
generators). Then :meth:`FormationTask.sense <formation_env.envs.task.FormationTask.sense>`
applies, in this order: the neighbour model (:meth:`Sensing.links`: ``sense_radius``, ``dropout``,
the link blocks of ``obs_links``), the observation delay ``obs_delay`` (:meth:`Sensing.delay`) and
the own-state blocks that are not measurements (:meth:`Sensing.fill_own_blocks`: ``obs_theta``,
``obs_u_ref``, ``obs_time``; the optional blocks of
:data:`~formation_env.envs.layout.OPTIONAL_BLOCKS`).
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np

from .batch import Batch
from .layout import LINK_SIZE, NBR_SIZE, OPTIONAL_BLOCKS, ObsLayout
from .options import SensingOptions

Rng = np.random.Generator | Sequence[np.random.Generator] | None
"""One generator for a whole batch, one per episode, or None (no draws)."""


class Sensing:
    """The sensing model of one task.

    Parameters
    ----------
    options : SensingOptions
        The config's ``sensing`` group.
    layout : ObsLayout
        The task's observation layout (where every block goes).
    pair_i, pair_j : ndarray (P,) of int
        The neighbour pairs ``(i, j)`` in observation order.
    free_mask : ndarray (N, 3) of bool
        Each agent's free coordinates (its velocity noise is zero on the others).
    rotate : bool
        Whether observations are in each agent's frame (``frame="local"``).
    max_steps : int
        The episode length, periods (the ``time_left`` block).
    """

    def __init__(self, options: SensingOptions, layout: ObsLayout, pair_i: np.ndarray,
                 pair_j: np.ndarray, free_mask: np.ndarray, rotate: bool, max_steps: int) -> None:
        self.options = options
        self.sigma = options.obs_noise
        """``obs_noise``: the sensor noise's standard deviation (m, m/s)."""
        self.model = options.model
        """Whether the neighbour blocks go through :meth:`links` (dropout, a sensing radius or
        the link blocks)."""
        self.needs_rng = options.needs_rng
        """Whether the sensor model draws random numbers (noise, dropout) at every step."""
        self.delay_periods = options.obs_delay
        """``obs_delay``: periods between a measurement and its delivery (0: none)."""
        self.pair_i, self.pair_j = pair_i, pair_j
        self.n_agents = int(free_mask.shape[0])
        self.free_mask = free_mask
        self.rotate = rotate
        self.max_steps = max_steps
        self.nbr_cols = layout.neighbour_starts()[:, None] + np.arange(NBR_SIZE)
        """Flat columns (P, 4) of every neighbour block, in pair order."""
        self.link_cols = layout.link_starts()[:, None] + np.arange(LINK_SIZE)
        """Flat columns (P, 2) of every link block (``valid``, ``age``); (0, 2) without them."""
        self.own_blocks = {name: layout.scatter(name) for flag, name, _ in OPTIONAL_BLOCKS
                           if getattr(options, flag)}
        """The optional own-state blocks that are on: name -> ``(agent, entry, column)``
        (:meth:`ObsLayout.scatter <formation_env.envs.layout.ObsLayout.scatter>`)."""
        self._zeros: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # -- the measurement's noise ----------------------------------------------------------------
    def noise(self, nb: int, rng: Rng) -> tuple[np.ndarray, np.ndarray] | None:
        """Sensor noise on velocities (B, N, 3) and relative positions (B, P, 3), world frame;
        None without noise (or without a generator).

        ``rng`` is one generator for the whole batch or a sequence of one per element (then
        element b draws exactly what a single env with that generator draws).
        """
        sigma = self.sigma
        if sigma <= 0 or rng is None:
            return None
        n, n_pairs = self.n_agents, self.pair_i.size
        if isinstance(rng, np.random.Generator):
            rngs, shape_v, shape_r = [rng], (nb, n, 3), (nb, n_pairs, 3)
        else:
            rngs, shape_v, shape_r = list(rng), (1, n, 3), (1, n_pairs, 3)
        nv, nr = [], []
        for g in rngs:
            nv.append(sigma * g.standard_normal(shape_v) * self.free_mask)
            nr.append(sigma * g.standard_normal(shape_r))
        return np.concatenate(nv), np.concatenate(nr)

    def kernel_inputs(self, yaw: np.ndarray, rng: Rng
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The compiled kernels' sensor noise ``nv`` (B, N, 3), ``nr`` (B, P, 3) (drawn from
        ``rng``, see :meth:`noise`) and the frames' ``cos, sin`` of ``yaw`` (B, N); zeros for what
        is off (cached per batch size: the kernels only read them)."""
        nb = yaw.shape[0]
        zeros = self._zeros.get(nb)
        if zeros is None:
            zeros = self._zeros[nb] = (np.zeros((nb, self.n_agents, 3)),
                                       np.zeros((nb, self.pair_i.size, 3)),
                                       np.zeros((nb, self.n_agents)))
        noise = self.noise(nb, rng)
        nv, nr = zeros[:2] if noise is None else noise
        if self.rotate:
            return nv, nr, np.cos(yaw), np.sin(yaw)
        return nv, nr, zeros[2], zeros[2]

    # -- the neighbour model --------------------------------------------------------------------
    @staticmethod
    def uniform(nb: int, k: int, rng: Rng) -> np.ndarray:
        """(B, k) uniform draws: from one generator, or one row from each of ``rng``'s."""
        if rng is None:
            raise RuntimeError("the sensor model draws random numbers: pass the episodes' "
                               "generators")
        if isinstance(rng, np.random.Generator):
            return rng.random((nb, k))
        return np.stack([g.random(k) for g in rng])

    def links(self, b: Batch, obs: np.ndarray, rng: Rng, first: bool) -> None:
        """The neighbour model on fresh measurements ``obs`` (B, total), in place: a neighbour
        beyond ``sense_radius`` (true distance) is not measured (its block is zero, its
        ``valid`` entry 0); one within range is lost with probability ``dropout`` (drawn from
        ``rng``): its last received block is held and its ``age`` grows by one period. The link
        blocks (``obs_links``) get ``valid`` and ``age``. ``first``: an episode start (no earlier
        measurement: lost neighbours are masked)."""
        opt = self.options
        nb, n_pairs = obs.shape[0], self.pair_i.size
        block = obs[:, self.nbr_cols].astype(np.float64)  # (B, P, 4)
        if opt.sense_radius is not None:
            z = b.q[:, self.pair_j] - b.q[:, self.pair_i]
            in_range = np.sum(z * z, axis=-1) <= opt.sense_radius ** 2
        else:
            in_range = np.ones((nb, n_pairs), dtype=bool)
        got = in_range
        if opt.dropout > 0:
            got = in_range & (self.uniform(nb, n_pairs, rng) >= opt.dropout)
        if first:
            b.age[...] = 0.0
            b.valid[...] = got
        else:
            b.age += 1.0
            b.age[got] = 0.0
            b.valid[...] = in_range & (got | (b.valid > 0))
        b.held[got] = block[got]
        obs[:, self.nbr_cols] = np.where(b.valid[..., None] > 0, b.held, 0.0)
        if opt.obs_links:
            obs[:, self.link_cols[:, 0]] = b.valid
            obs[:, self.link_cols[:, 1]] = b.age

    # -- the delay line ---------------------------------------------------------------------------
    def delay(self, b: Batch, obs: np.ndarray, first: bool) -> None:
        """``obs_delay`` k: replace ``obs`` (B, total) in place by the observation taken k
        periods earlier (``obs`` joins the line ``b.obs_hist``; ``first``: an episode start,
        the line is filled with it). The own-state blocks are then stale: the caller fills them
        again (:meth:`fill_own_blocks`)."""
        if first:
            b.obs_hist[...] = obs[:, None]
        delivered = b.obs_hist[:, 0].copy()
        b.obs_hist[:, :-1] = b.obs_hist[:, 1:]
        b.obs_hist[:, -1] = obs
        obs[...] = delivered

    # -- the own-state blocks ---------------------------------------------------------------------
    def own_values(self, name: str, b: Batch, u_ref: np.ndarray | None) -> np.ndarray:
        """Per-agent values (B, N, k) of optional block ``name`` (the fill code of
        :data:`~formation_env.envs.layout.OPTIONAL_BLOCKS`); ``u_ref`` is the u_ref block's
        values (agent frame)."""
        if name == "theta":
            return b.theta
        if name == "u_ref":  # the reference force in the agent's frame
            if u_ref is None:
                raise ValueError("the u_ref block needs the reference force")
            return u_ref
        if name == "time_left":
            t_left = (self.max_steps - b.steps) / self.max_steps
            return np.broadcast_to(t_left[:, None, None], (t_left.shape[0], self.n_agents, 1))
        raise NotImplementedError(f"observation block {name!r} has no fill code in "
                                  "Sensing.own_values")

    def fill_own_blocks(self, obs: np.ndarray, b: Batch, u_ref: np.ndarray | None,
                        skip: Collection[str] = ()) -> None:
        """Write the optional own-state blocks that are on (but those named in ``skip``) into
        ``obs`` (B, total), in place; ``u_ref`` is the u_ref block's values (agent frame)."""
        # a state that is about to be rolled back (non_finite) may not fit in float32
        with np.errstate(over="ignore", invalid="ignore"):
            for name, (agent, entry, col) in self.own_blocks.items():
                if name not in skip:
                    obs[:, col] = self.own_values(name, b, u_ref)[:, agent, entry]
