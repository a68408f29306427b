"""Pinned trajectories: hashes of fixed-seed rollouts that a refactor must keep equal.

Each case is an env (scenario + options) driven for :data:`STEPS` control periods by seeded random
actions, resetting with the next seed when an episode ends. The hash covers every observation,
reward, termination, truncation, info entry and ``state()`` along the way, bit for bit.

Regenerate the stored hashes (only when behaviour changes on purpose, with a version bump)::

    python tests/trajectory_pins.py --update

The hashes are exact: they hold for one numpy/numba build on one kind of machine (x86_64 here).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

import formation_env

PIN_FILE = Path(__file__).with_name("trajectory_hashes.json")
STEPS = 600
BACKENDS = ("numba", "numpy")

_SCENARIOS = ("paper_tetrahedron", "tetrahedron", "triangle", "square", "hexagon", "octahedron")
_HARD = dict(u_sat=50.0, mass_range=(0.8, 1.2), damping_range=(0.5, 2.0), obs_noise=0.01)

CASES: dict[str, tuple[str, dict]] = {}
for _s in _SCENARIOS:
    CASES[f"{_s}/force"] = (_s, {})
    CASES[f"{_s}/residual"] = (_s, {"action_mode": "residual"})
CASES.update({
    "tetrahedron/hard_residual": ("tetrahedron", {"action_mode": "residual", **_HARD}),
    "tetrahedron/local_noise_blocks": ("tetrahedron", {
        "frame": "local", "obs_noise": 0.02, "obs_theta": True, "obs_u_ref": True,
        "obs_time": True, "action_mode": "residual"}),
    "tetrahedron/ida-pbc_euler": ("tetrahedron", {"action_mode": "residual",
                                                  "reference": "ida-pbc", "method": "euler"}),
    "tetrahedron/gradient_reward_terms": ("tetrahedron", {
        "action_mode": "residual", "reference": "gradient", "effort_coef": 0.1,
        "local_ratio": 0.5}),
    "paper_tetrahedron/paper_damping": ("paper_tetrahedron", {"damping": "paper",
                                                              "action_mode": "residual"}),
})


PINNED_INFO_KEYS = frozenset({"edge_errors", "lambda", "theta", "u_ref", "u", "V", "H",
                              "dissipated", "damping_work", "effort", "reason"})
"""Info entries covered by the pins; entries added later are new behaviour, not a change."""


def _feed(h, x) -> None:
    """Feed a value into the hash, type-tagged and in a fixed order."""
    if isinstance(x, dict):
        if "edge_errors" in x:  # one agent's info
            x = {k: v for k, v in x.items() if k in PINNED_INFO_KEYS}
            if "reason" in x:  # the pins hold the reason by name (None or a str), as it was
                x["reason"] = formation_env.reason_name(x["reason"])
        for k in sorted(x):
            h.update(f"<{k}>".encode())
            _feed(h, x[k])
    elif isinstance(x, np.ndarray):
        h.update(f"{x.dtype}{x.shape}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    elif isinstance(x, (bool, np.bool_)):
        h.update(b"T" if x else b"F")
    elif isinstance(x, (float, np.floating)):
        h.update(np.float64(x).tobytes())
    elif isinstance(x, (int, np.integer)):
        h.update(f"i{int(x)}".encode())
    else:
        h.update(repr(x).encode())


PINNED_DEFAULTS = {"reward": "quadratic", "substeps": 5}
"""Options whose default changed after the pins were taken (the reward in v1, the substeps in
v2): the pins hold their v0 values."""


def rollout_hash(scenario: str, options: dict, backend: str, steps: int = STEPS,
                 seed: int = 0) -> str:
    """sha256 of a seeded rollout of ``parallel_env(scenario, backend=backend, **options)``."""
    import warnings

    import formation_env

    env = formation_env.parallel_env(scenario, backend=backend, **{**PINNED_DEFAULTS, **options})
    act_rng = np.random.default_rng(seed + 12345)
    scale = 0.3 if options.get("action_mode", "force") == "force" else 1.0
    h = hashlib.sha256()
    obs, infos = env.reset(seed=seed)
    _feed(h, obs)
    _feed(h, infos)
    episode = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            actions = {a: (scale * act_rng.uniform(-1, 1, env.action_space(a).shape))
                       .astype(np.float32) for a in env.agents}
            obs, rew, term, trunc, infos = env.step(actions)
            for x in (obs, rew, term, trunc, infos, env.state()):
                _feed(h, x)
            if not env.agents:
                episode += 1
                obs, infos = env.reset(seed=seed + episode)
                _feed(h, obs)
                _feed(h, infos)
    return h.hexdigest()


def compute(backend: str) -> dict[str, str]:
    return {name: rollout_hash(sc, opts, backend) for name, (sc, opts) in CASES.items()}


def load() -> dict[str, dict[str, str]]:
    return json.loads(PIN_FILE.read_text())


if __name__ == "__main__":
    if "--update" not in sys.argv[1:]:
        sys.exit("usage: python tests/trajectory_pins.py --update")
    # one set per backend: the energies in infos are summed in a different order (last-bit
    # differences); observations, rewards and states agree bit for bit (tests/test_vector.py)
    pins = {backend: compute(backend) for backend in BACKENDS}
    PIN_FILE.write_text(json.dumps(pins, indent=1, sort_keys=True) + "\n")
    print(f"wrote {sum(map(len, pins.values()))} hashes to {PIN_FILE}")
