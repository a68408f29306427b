"""Keeping CPython's small-object arenas mapped across steps, for many agents.

A step of the ParallelEnv builds a few Python objects per agent (observation views, info dicts
and their arrays: ~1.2 kB at 10,000 agents, all below pymalloc's 512-byte limit). CPython's
small-object allocator carves them from 1 MiB arenas and returns an arena to the system as soon
as its last object is freed (keeping at most one empty arena). When the whole of a step's output
is dropped at once (a loop that does not keep the results), every arena it filled is unmapped,
and the next step maps new ones and takes a page fault on each of their pages: at 10,000 agents
about 1,400 faults and 3.5 ms of system time a step, a tenth of the step.

:class:`ArenaReserve` keeps a set of arenas mapped for as long as it lives: it fills them with
small objects and keeps one object in every 1,024 (two or three per arena), so that no arena in
the set ever becomes empty. Their other pools are free for any object; a step's output fills
them and, once freed, leaves them mapped for the next. It changes no value the env returns; it
costs its size in resident memory (the pages, once touched, stay), and nothing where the
interpreter has no pymalloc (``PYTHONMALLOC=malloc``, free-threaded builds): then it is empty.
"""

from __future__ import annotations

import os
import sys
import sysconfig

#: Bytes of the filler objects: a ``bytes`` of 367 bytes takes 400 (one size class of pymalloc).
_FILLER = 367
_FILLER_SIZE = sys.getsizeof(bytes(_FILLER))
#: One filler in this many is kept: ~2.6 fillers of 400 bytes per 1 MiB arena.
_KEEP_EVERY = 1024


def pymalloc_active() -> bool:
    """Whether small objects come from pymalloc's arenas in this interpreter: built with it,
    not free-threaded, and ``PYTHONMALLOC`` unset or naming it (``debug`` adds hooks on top
    of the default allocators, so it counts; ``malloc`` and ``malloc_debug`` do not)."""
    return (bool(sysconfig.get_config_var("WITH_PYMALLOC"))
            and not sysconfig.get_config_var("Py_GIL_DISABLED")
            and os.environ.get("PYTHONMALLOC", "") in ("", "default", "debug", "pymalloc",
                                                       "pymalloc_debug"))


class ArenaReserve:
    """Keeps about ``n_bytes`` of pymalloc's arenas mapped while it lives (see the module).

    ``held`` is what it holds: ``n_bytes``, or 0 where the interpreter has no pymalloc. A copy
    or an unpickled one builds its own reserve of the same size."""

    __slots__ = ("_kept", "held", "n_bytes")

    def __init__(self, n_bytes: int) -> None:
        if type(n_bytes) is not int or n_bytes < 0:
            raise ValueError(f"n_bytes must be an int >= 0, got {n_bytes!r}")
        self.n_bytes = n_bytes
        self.held = n_bytes if pymalloc_active() else 0
        fill = [bytes(_FILLER) for _ in range(self.held // _FILLER_SIZE)]
        self._kept = fill[::_KEEP_EVERY]  # the rest is freed on return: every arena keeps some

    def __reduce__(self) -> tuple[type[ArenaReserve], tuple[int]]:
        return ArenaReserve, (self.n_bytes,)

    def __repr__(self) -> str:
        return f"ArenaReserve(n_bytes={self.n_bytes}, held={self.held})"
