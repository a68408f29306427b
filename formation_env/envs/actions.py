"""Action validation shared by every env (ParallelEnv, Gymnasium env, batched envs): same rules.

An action is accepted when it is a real numeric array (numpy array, list, scalar types, a torch
tensor, also one that requires grad, or any object numpy can convert) of the agent's shape, with
finite entries. Rejected, with a ``ValueError`` that names the agent (and the env index in a
batch), what was expected and what was given: masked arrays with masked entries, complex, bool,
object or string dtypes, ragged sequences, wrong shapes, NaN or inf. Entries outside [-1, 1] are
clipped to it (``on_invalid_action="clip"``, with one warning per env and a count in the infos)
or rejected (``"raise"``). A rejected step changes nothing.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterable
from types import FrameType

import numpy as np

CLIP_WARNING = ("actions outside [-1, 1] were clipped (warned once per env; info['n_clipped'] "
                "counts the clipped agent actions of the episode; on_invalid_action='raise' makes "
                "this an error)")


_LIBRARY_MODULES = ("formation_env", "gymnasium", "stable_baselines3", "pettingzoo", "supersuit")


def _caller_level() -> int:
    """``stacklevel`` of the first frame outside the env libraries: the line that called step()."""
    frame: FrameType | None = sys._getframe(1)
    level = 1
    while frame is not None and frame.f_globals.get("__name__", "").split(".")[0] in \
            _LIBRARY_MODULES:
        frame, level = frame.f_back, level + 1
    return level


def to_real_array(x: object, who: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``x`` as a real numeric numpy array (not copied when it already is one); ``shape`` is
    the expected shape, for the messages."""
    what = "a real numeric array" + (f" of shape {shape}" if shape is not None else "")
    if type(x) is not np.ndarray:
        if isinstance(x, np.ma.MaskedArray):
            if np.ma.getmaskarray(x).any():
                raise ValueError(f"{who}: action has masked entries; fill them (np.ma.filled) or "
                                 "pass a plain array")
            x = np.ma.getdata(x)
        try:
            if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor, maybe with grad
                x = x.detach().cpu().numpy()
            x = np.asarray(x)
        except (ValueError, TypeError, RuntimeError) as exc:
            raise ValueError(f"{who}: action must be {what}, got "
                             f"{type(x).__name__} that numpy cannot convert ({exc})") from None
    if x.dtype.kind not in "fiu":
        raise ValueError(f"{who}: action must be {what} in [-1, 1], got dtype {x.dtype}")
    return x


class ActionCheck:
    """Finiteness and range checks of packed (B, N, 3) actions for one env; warns once."""

    def __init__(self, names: Iterable[str], n_free: Iterable[int], on_invalid: str) -> None:
        self.names = list(names)
        self.n_free = [int(k) for k in n_free]
        self.on_invalid = on_invalid
        self.warned = False
        self._no_clips: dict[int, np.ndarray] = {}  # read-only zero counts per batch size

    def _zero_counts(self, nb: int) -> np.ndarray:
        z = self._no_clips.get(nb)
        if z is None:
            z = self._no_clips[nb] = np.zeros(nb, dtype=np.int64)
            z.flags.writeable = False
        return z

    def _who(self, b: int, i: int, batched: bool) -> str:
        return f"env {b}, agent {self.names[i]!r}" if batched else f"agent {self.names[i]!r}"

    def __call__(self, out: np.ndarray, batched: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Check ``out`` (B, N, 3, zero-padded); return it clipped and the clipped-agent counts
        per env (B,)."""
        # one reduction when every entry is in [-1, 1] (NaN compares False: checked below)
        if np.maximum.reduce(np.abs(out), axis=None, initial=0.0) <= 1.0:
            return out, self._zero_counts(out.shape[0])
        if not np.isfinite(out).all():
            b, i = (int(x) for x in np.argwhere(~np.isfinite(out))[0][:2])
            raise ValueError(f"{self._who(b, i, batched)}: action must be finite, got "
                             f"{out[b, i, :self.n_free[i]].tolist()}")
        mag = np.abs(out).max(axis=-1)
        over = mag > 1.0
        if not over.any():
            return out, self._zero_counts(out.shape[0])
        if self.on_invalid == "raise":
            b, i = (int(x) for x in np.argwhere(over)[0])
            raise ValueError(f"{self._who(b, i, batched)}: action must lie in [-1, 1], got "
                             f"{out[b, i, :self.n_free[i]].tolist()}")
        if not self.warned:
            self.warned = True
            warnings.warn(CLIP_WARNING, stacklevel=_caller_level())
        return np.clip(out, -1.0, 1.0), over.sum(axis=1)
