"""Behaviour is pinned: fixed-seed 600-step rollouts hash to the stored values on both backends.

A refactor must keep these equal. A deliberate change of dynamics, rewards or observations
regenerates them (``python tests/trajectory_pins.py --update``) together with a version bump of
the registered ids.
"""

from __future__ import annotations

import pytest
from trajectory_pins import BACKENDS, CASES, load, rollout_hash

PINS = load()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", sorted(CASES))
def test_trajectory_hash_unchanged(case, backend):
    scenario, options = CASES[case]
    assert rollout_hash(scenario, options, backend) == PINS[backend][case], (
        f"{case} ({backend}): the 600-step trajectory changed"
    )
