"""Shared fixtures of the physics tests: the paper's Section V runs, computed once per test run.

Under pytest-xdist the two 30 s runs are computed by the first worker that needs them and shared
through the test run's temporary directory (guarded by a file lock when ``filelock`` is
installed; without it each worker computes its own copy).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from formation_env.core import DEFAULT_DT, Trajectory, paper_tetrahedron, simulate

try:
    from filelock import FileLock
except ImportError:  # pragma: no cover - optional
    FileLock = None


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_the_test_run_tmpdir(tmp_path_factory):
    """Stable-Baselines3 logs without a folder to $SB3_LOGDIR, else a new /tmp/SB3-<time> per
    model: keep them in the test run's temporary directory."""
    import os

    old = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if old is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = old


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: several seconds (a 30 s reference solution); deselect with -m 'not slow'"
    )


def _section_v_run(controller: str) -> Trajectory:
    """Section V exactly: ``paper`` damping, 30 s at the default step, Theta(0) = 0, Gamma = I."""
    return simulate(paper_tetrahedron("paper"), controller, t_final=30.0, dt=DEFAULT_DT,
                    record_dt=0.01, backend="numba")


def _load(path) -> Trajectory:
    with np.load(path) as z:
        return Trajectory(**{f.name: (z[f.name] if f.name in z.files else None)
                             for f in dataclasses.fields(Trajectory)})


@pytest.fixture(scope="session")
def section_v(tmp_path_factory, request):
    """``section_v(controller)`` -> the 30 s Section V :class:`Trajectory`.

    ``controller`` is ``"ida-pbc"`` or ``"adaptive"`` (the paper's two runs). The trajectories are
    shared: tests must not modify them.
    """
    xdist_worker = hasattr(request.config, "workerinput")
    shared = tmp_path_factory.getbasetemp().parent if xdist_worker else None

    @functools.cache
    def get(controller: str) -> Trajectory:
        if shared is None or FileLock is None:
            return _section_v_run(controller)
        path = shared / f"section_v_{controller}.npz"
        with FileLock(str(path) + ".lock"):
            if not path.is_file():
                _section_v_run(controller).save(path)
        return _load(path)

    return get
