"""The registry's default integrator settings against the continuous-time closed loop.

Each task's RK4 substeps for a reference (``TaskSpec.substeps``) are the fewest whose
zero-residual loop stays within ``ACCURACY_BOUND`` of ``simulate`` at h = 5e-5 s over 30 s
(docs/accuracy.md). Here: every fixed-start task and reference at its entry (the fixed start is
the whole start distribution of those tasks) and one substep fewer missing it (so the entry is
the fewest, not only enough), and the worst measured episodes of ``tetrahedron``'s random
starts, with one substep fewer missing it on the worst one. The comparison runs through ``benchmarks/accuracy.py``'s own
functions, so the test and the published table measure the same thing.
"""

from __future__ import annotations

import functools
import runpy
from pathlib import Path

import numpy as np
import pytest

from formation_env.envs.task import EnvConfig
from formation_env.task_registry import ACCURACY_BOUND, TASKS

ACC = runpy.run_path(str(Path(__file__).parents[1] / "benchmarks" / "accuracy.py"))
DT, T, REF_DT = 0.05, 30.0, 5e-5
N = int(round(T / DT))
FIXED = [t for t in TASKS if TASKS[t].options.get("init", "fixed") == "fixed"]


@functools.cache
def _reference(task: str, ref: str):
    return ACC["reference_run"](task, ref, T, DT, REF_DT)


def _fixed_error(task: str, ref: str, substeps: int) -> float:
    scenario, traj = _reference(task, ref)
    q, _, diverged = ACC["env_run"](task, ref, "rk4", substeps, DT, N, scenario)
    assert not diverged
    return float(np.linalg.norm(q - traj.q, axis=-1).max())


@pytest.mark.parametrize("ref", ["adaptive", "ida-pbc", "gradient"])
@pytest.mark.parametrize("task", FIXED)
def test_fixed_start_tasks_meet_the_bound_with_the_fewest_substeps(task, ref):
    sub = EnvConfig.make(task, reference=ref).substeps
    assert sub == TASKS[task].substeps[ref]
    assert _fixed_error(task, ref, sub) <= ACCURACY_BOUND
    assert _fixed_error(task, ref, sub - 1) > ACCURACY_BOUND


@pytest.mark.parametrize(("ref", "seeds"), [("adaptive", (0, 7)), ("gradient", (41, 60))])
def test_random_start_tetrahedron_meets_the_bound(ref, seeds):
    """The episodes of the 64 measured that came closest to the bound (seed 0 with the adaptive
    reference: 7.7e-5 m at 7 substeps, 1.5e-4 m at 6, 3.2e-4 m at v1's 5; seed 41 with the
    gradient one: 8.1e-5 m at 4, seed 60: 2.5e-4 m at 3). The first seed also misses the bound
    with one substep fewer."""
    sub = EnvConfig.make("tetrahedron", reference=ref).substeps
    worst = {"adaptive": 0, "gradient": 60}[ref]

    def error(seed, substeps):
        q, diverged = ACC["random_start_run"]("tetrahedron", ref, "rk4", substeps, DT, N, seed)
        assert not diverged
        return float(np.linalg.norm(q - refs[seed].q, axis=-1).max())

    refs = {seed: ACC["random_start_reference"]("tetrahedron", ref, seed, T, DT, REF_DT)[1]
            for seed in {*seeds, worst}}
    for seed in seeds:
        assert error(seed, sub) <= ACCURACY_BOUND, seed
    assert error(worst, sub - 1) > ACCURACY_BOUND


def test_the_random_start_reference_is_the_env_s_plant():
    """At the env's own step the reference of a random start is the env bit for bit: masses,
    damping, start and controller are the episode's."""
    sub = 5
    _, same = ACC["random_start_reference"]("tetrahedron", "adaptive", 3, T / 10, DT, DT / sub)
    q, _ = ACC["random_start_run"]("tetrahedron", "adaptive", "rk4", sub, DT, N // 10, 3)
    assert np.array_equal(q, same.q)
