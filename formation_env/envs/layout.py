"""The layout of every agent's observation, declared once.

Agent i's observation is a sequence of named blocks, in this order:

| block | size | meaning |
|---|---|---|
| ``v`` | n_i | own velocity (free coordinates) |
| ``nbr:<name>`` per neighbour (ascending index) | 4 | r_ij = q_j - q_i (3) and the distance error \\|r_ij\\| - d_ij |
| ``pad:nbr<k>`` per padding slot (option ``obs_pad``) | 4 | zeros: no neighbour in slot k |
| then the optional blocks of :data:`OPTIONAL_BLOCKS` whose option is on | | |
| ``link:<name>`` per neighbour (option ``obs_links``) | 2 | ``valid``, ``age`` |
| ``pad:link<k>`` per padding slot (option ``obs_pad``) | 2 | zeros (``valid`` 0) |

With ``obs_pad`` every agent has as many neighbour slots as the largest degree among the agents
of its kind (planar or free: the agents with its number of free coordinates), its own neighbours
first, then padding slots; so all agents of one kind have one observation shape. A padding slot's
blocks are never written (always zero); its link block's ``valid`` 0 tells it from a neighbour at
zero offset (``obs_pad`` turns ``obs_links`` on).

:class:`ObsLayout` holds, per agent, its blocks with their offsets inside the agent's observation,
the agent's offset in the flat (B, total) observation of a batch, its size, and the names of its
entries. :class:`~formation_env.envs.task.FormationTask` builds it once; everything that writes or
reads observations (the compiled kernel and its numpy twin, the optional blocks, the policies, the
envs' spaces and ``obs_layout``) takes offsets from it.

Adding an observation block: its entry in :data:`OPTIONAL_BLOCKS`, its option (a bool field of
:class:`~formation_env.envs.task.EnvConfig` and of its group
:class:`~formation_env.envs.options.SensingOptions`), its values in
:meth:`Sensing.own_values <formation_env.envs.sensing.Sensing.own_values>`, and its test.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .task import EnvConfig

AXES = "xyz"
NBR = "nbr:"
"""Prefix of the neighbour blocks' names (``nbr:<neighbour's name>``)."""
NBR_SIZE = 4
"""Size of a neighbour block: r_ij (x, y, z) and the distance error."""

OPTIONAL_BLOCKS: tuple[tuple[str, str, Callable[[int], int]], ...] = (
    # (option flag, block name, size as a function of the agent's free coordinates n_i)
    ("obs_theta", "theta", lambda n_free: 3),  # own adaptive estimate
    ("obs_u_ref", "u_ref", lambda n_free: n_free),  # reference force, agent frame (N)
    ("obs_time", "time_left", lambda n_free: 1),  # (max_steps - step) / max_steps
)
"""The optional blocks, in observation order (after the neighbour blocks)."""

LINK = "link:"
"""Prefix of the per-neighbour link blocks (``link:<neighbour's name>``, option ``obs_links``):
``valid`` (1 when the neighbour block holds a measurement, 0 when it is masked: out of
``sense_radius`` or never received) and ``age`` (control periods since it was last received)."""
LINK_SIZE = 2
"""Entries of a link block (``valid``, ``age``)."""

PAD_NBR = "pad:nbr"
"""Prefix of a padding slot's neighbour block (``pad:nbr<k>``, slot k, option ``obs_pad``):
:data:`NBR_SIZE` zeros after the agent's own neighbour blocks."""
PAD_LINK = "pad:link"
"""Prefix of a padding slot's link block (``pad:link<k>``): :data:`LINK_SIZE` zeros (``valid``
0) after the agent's own link blocks."""

OBS_OPTIONS: tuple[str, ...] = (*(flag for flag, _, _ in OPTIONAL_BLOCKS), "obs_links", "obs_pad")
"""The env options (bool) that switch the optional blocks on (``obs_links``: the link blocks,
one per neighbour, after the other optional blocks; ``obs_pad``: the padding slots)."""


@dataclass(frozen=True)
class Block:
    """A named block of one agent's observation: entries ``offset .. offset + size - 1``."""

    name: str
    size: int
    offset: int

    @property
    def stop(self) -> int:
        return self.offset + self.size

    @property
    def entries(self) -> tuple[str, ...]:
        """Names of the block's entries: ``r_<j>_x, r_<j>_y, r_<j>_z, err_<j>`` for a neighbour
        block, the block's name for a block of one entry, else ``<name>_x``, ``<name>_y`` ..."""
        if self.name.startswith((NBR, PAD_NBR)):
            nm = (self.name[len(NBR):] if self.name.startswith(NBR)
                  else f"pad{self.name[len(PAD_NBR):]}")
            return (f"r_{nm}_x", f"r_{nm}_y", f"r_{nm}_z", f"err_{nm}")
        if self.name.startswith((LINK, PAD_LINK)):
            nm = (self.name[len(LINK):] if self.name.startswith(LINK)
                  else f"pad{self.name[len(PAD_LINK):]}")
            return (f"valid_{nm}", f"age_{nm}")
        if self.size == 1:
            return (self.name,)
        if self.size <= len(AXES):
            return tuple(f"{self.name}_{ax}" for ax in AXES[:self.size])
        return tuple(f"{self.name}_{k}" for k in range(self.size))


@dataclass(frozen=True)
class ObsLayout:
    """Blocks of every agent's observation and where each agent sits in the flat observation.

    ``blocks[i]`` agent i's blocks in order, ``offset[i]`` its first column in the flat (B, total)
    observation, ``dims[i]`` its size, ``total`` the flat size.
    """

    blocks: tuple[tuple[Block, ...], ...]
    offset: tuple[int, ...]
    dims: tuple[int, ...]
    total: int

    @classmethod
    def build(cls, names: Sequence[str], n_free: Sequence[int] | np.ndarray,
              neighbours: Sequence[Sequence[int] | np.ndarray],
              options: EnvConfig) -> ObsLayout:
        """The layout of agents ``names`` with ``n_free[i]`` free coordinates and neighbours
        ``neighbours[i]`` (indices, in observation order); ``options`` has the bool attributes of
        :data:`OBS_OPTIONS` (an :class:`~formation_env.envs.task.EnvConfig`). With ``obs_pad``
        agent i has :meth:`ObsLayout.slots` neighbour slots, its neighbours' then padding ones."""
        optional = [(name, size) for flag, name, size in OPTIONAL_BLOCKS if getattr(options, flag)]
        links = bool(getattr(options, "obs_links", False))
        slots = cls.slots(n_free, neighbours, bool(getattr(options, "obs_pad", False)))
        blocks: list[tuple[Block, ...]] = []
        offset: list[int] = []
        dims: list[int] = []
        start = 0
        for i, nf in enumerate(n_free):
            nf = int(nf)
            pads = range(len(neighbours[i]), slots[i])
            sizes = [("v", nf)] + [(f"{NBR}{names[j]}", NBR_SIZE) for j in neighbours[i]]
            sizes += [(f"{PAD_NBR}{k}", NBR_SIZE) for k in pads]
            sizes += [(name, int(size(nf))) for name, size in optional]
            if links:
                sizes += [(f"{LINK}{names[j]}", LINK_SIZE) for j in neighbours[i]]
                sizes += [(f"{PAD_LINK}{k}", LINK_SIZE) for k in pads]
            own: list[Block] = []
            k = 0
            for name, size in sizes:
                own.append(Block(name, size, k))
                k += size
            blocks.append(tuple(own))
            offset.append(start)
            dims.append(k)
            start += k
        return cls(tuple(blocks), tuple(offset), tuple(dims), start)

    @staticmethod
    def slots(n_free: Sequence[int] | np.ndarray, neighbours: Sequence[Sequence[int] | np.ndarray],
              pad: bool) -> list[int]:
        """Neighbour slots of every agent: its degree, or with ``pad`` the largest degree among
        the agents of its kind (those with its number of free coordinates ``n_free[i]``)."""
        degree = [len(x) for x in neighbours]
        if not pad:
            return degree
        width: dict[int, int] = {}
        for nf, k in zip(n_free, degree, strict=True):
            width[int(nf)] = max(width.get(int(nf), 0), k)
        return [width[int(nf)] for nf in n_free]

    @property
    def padded(self) -> bool:
        """Whether any agent has padding slots (``obs_pad`` on a formation whose agents of one
        kind have unequal degrees)."""
        return any(blk.name.startswith(PAD_NBR) for blks in self.blocks for blk in blks)

    @property
    def n_agents(self) -> int:
        return len(self.blocks)

    def entries(self, i: int) -> list[str]:
        """Names of the entries of agent i's observation, in order."""
        return [e for blk in self.blocks[i] for e in blk.entries]

    def find(self, i: int, name: str) -> Block | None:
        """Agent i's block ``name``, or ``None`` when its observation has no such block."""
        for blk in self.blocks[i]:
            if blk.name == name:
                return blk
        return None

    def neighbour_blocks(self, i: int) -> tuple[Block, ...]:
        """Agent i's neighbour blocks, in neighbour order."""
        return tuple(blk for blk in self.blocks[i] if blk.name.startswith(NBR))

    def neighbour_starts(self) -> np.ndarray:
        """First flat column of every neighbour block, agent by agent in neighbour order (the
        order of :attr:`FormationTask.pair_i <formation_env.envs.task.FormationTask>`), int64."""
        return np.array([off + blk.offset for off, blks in zip(self.offset, self.blocks,
                                                               strict=True)
                         for blk in blks if blk.name.startswith(NBR)], dtype=np.int64)

    def link_starts(self) -> np.ndarray:
        """First flat column of every link block, in pair order (empty without ``obs_links``)."""
        return np.array([off + blk.offset for off, blks in zip(self.offset, self.blocks,
                                                               strict=True)
                         for blk in blks if blk.name.startswith(LINK)], dtype=np.int64)

    def starts(self, name: str) -> np.ndarray:
        """First flat column of block ``name`` of every agent (N,), int64; -1 where absent."""
        out = np.full(self.n_agents, -1, dtype=np.int64)
        for i in range(self.n_agents):
            blk = self.find(i, name)
            if blk is not None:
                out[i] = self.offset[i] + blk.offset
        return out

    def scatter(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where the entries of block ``name`` go: ``(agent, entry, column)`` int64 arrays over
        every agent that has it, so ``obs[:, column] = values[:, agent, entry]`` fills it from
        per-agent values (B, N, k)."""
        agent: list[int] = []
        entry: list[int] = []
        column: list[int] = []
        for i in range(self.n_agents):
            blk = self.find(i, name)
            if blk is not None:
                agent += [i] * blk.size
                entry += range(blk.size)
                column += range(self.offset[i] + blk.offset, self.offset[i] + blk.stop)
        return (np.array(agent, dtype=np.int64), np.array(entry, dtype=np.int64),
                np.array(column, dtype=np.int64))
