"""The metrics of evaluated episodes and their statistics: per-episode results
(:class:`Episodes`), settling times, Student-t and Wilson intervals, per-policy summaries."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

METRICS = ("success", "final_rms", "final_max", "settling", "return", "energy", "peak_lambda")
"""The per-episode metrics of an evaluation (see :mod:`formation_env.evaluation`), in the order
of its tables."""
METRIC_LABELS = {
    "success": "success",
    "final_rms": "final RMS err (m)",
    "final_max": "final max err (m)",
    "settling": "2% settling (s)",
    "return": "episode return",
    "energy": "∫‖u‖² dt (N² s)",
    "peak_lambda": "peak |λ| (N)",
}
"""The column heading of each metric in ``results.md``."""


@dataclass
class Episodes:
    """Per-episode results of one policy on M seeds (arrays over seeds unless noted)."""

    label: str
    seeds: np.ndarray
    t: np.ndarray  # (S+1,) s
    max_err: np.ndarray  # (S+1, M) max_k |e_k|, m (held after a termination)
    rms_err: np.ndarray  # (S+1, M) sqrt(mean_k e_k^2), m
    q_first: np.ndarray  # (S+1, N, 3) positions of the first seed
    reason: list  # termination reason per seed (None, "collision", "non_finite", "time_limit")
    metrics: dict = field(default_factory=dict)  # name -> (M,) array



def settling_times(t: np.ndarray, signals: np.ndarray, frac: float = 0.01) -> np.ndarray:
    """:func:`formation_env.core.simulate.settling_time` of every column of ``signals`` (S, M)
    at once (the same values: the first time after which ``|signal|`` stays below ``frac`` times
    its maximum; ``inf`` if it never settles)."""
    s = np.abs(np.asarray(signals, dtype=float)).reshape(len(t), -1)
    above = s > frac * s.max(axis=0)
    any_above = above.any(axis=0)
    last = len(t) - 1 - np.argmax(above[::-1], axis=0)  # last index above the threshold
    out = np.where(last == len(t) - 1, np.inf, np.asarray(t, dtype=float)[np.minimum(
        last + 1, len(t) - 1)])
    return np.where(any_above, out, float(t[0]))


# --- statistics, tables ------------------------------------------------------------------------



def mean_ci(x: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and a ``level`` Student-t interval ``(mean, lo, hi)``."""
    from scipy import stats

    x = np.asarray(x, dtype=float)
    mu = float(x.mean())
    if x.size < 2 or np.ptp(x) <= 1e-12 * abs(mu):
        return mu, mu, mu
    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mu, mu - half, mu + half


def wilson(k: float, n: int, level: float = 0.95) -> tuple[float, float, float]:
    """Success rate k/n and its Wilson score interval ``(rate, lo, hi)``."""
    from scipy import stats

    z = float(stats.norm.ppf(0.5 + level / 2))
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # (at k = 0 or k = n the bound is p itself; clamp the rounding)
    return p, min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def summarize(ep: Episodes) -> dict[str, Any]:
    """``{metric: (mean, lo, hi)}`` plus the counts ``n``, ``settled``, ``collisions`` (episodes
    ended by two agents closer than ``collision_dist``) and ``diverged`` (ended by a non-finite or
    escaping state, reason ``non_finite``: not a collision)."""
    out: dict[str, Any] = {}
    for name in METRICS:
        x = ep.metrics[name]
        out[name] = wilson(float(x.sum()), x.size) if name == "success" else mean_ci(x)
    out["n"] = len(ep.seeds)
    out["settled"] = int(np.sum(ep.metrics["settling"] < ep.t[-1]))
    out["collisions"] = sum(r == "collision" for r in ep.reason)
    out["diverged"] = sum(r == "non_finite" for r in ep.reason)
    return out



