"""Shared fixtures of the physics tests: the paper's Section V runs, computed once per test run.

Under pytest-xdist the two 30 s runs are computed by the first worker that needs them and shared
through the test run's temporary directory (guarded by a file lock when ``filelock`` is
installed; without it each worker computes its own copy).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import tempfile
from pathlib import Path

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


@pytest.fixture(autouse=True, scope="session")
def _compiled_kernels_shared_out(request):
    """Under pytest-xdist with several workers, each worker starts a process beside it that
    compiles (or, when another has done it, loads from numba's disk cache) the kernels most tests
    need, each starting from a different one: the generic kernels of an env step and of a
    compiled rollout, and the specialised module of the tetrahedron (the structure most
    large-batch tests use). With :func:`_compile_each_signature_once` these compile at the same
    time instead of one after the other, or each worker its own copy; a test that needs one
    meanwhile waits for it, then loads it. In a process of its own, so that the workers' memory
    is as it was (tests/test_arenas.py counts page faults). A failure there is left to the
    tests."""
    import subprocess
    import sys

    workerinput = getattr(request.config, "workerinput", None)
    if (workerinput is None or int(workerinput.get("workercount", 1)) < 2
            or len(request.session.items) < 500):  # a selection: compile what it needs only
        yield
        return
    first = int(workerinput["workerid"].removeprefix("gw") or 0)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    proc = subprocess.Popen([sys.executable, "-c", f"import conftest; conftest._warm_up({first})"],
                            cwd=Path(__file__).parent, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    yield
    if proc.poll() is None:  # a short run: what it compiles is in numba's cache so far
        proc.kill()
    proc.wait()


def _warm_up(first: int) -> None:
    """Compile the jobs of :func:`_compiled_kernels_shared_out`, from job ``first`` on."""
    _compile_each_signature_once()
    jobs = [_warm_generic_kernels, _warm_tetrahedron_module]
    k = first % len(jobs)
    for job in jobs[k:] + jobs[:k]:
        try:
            job()
        except Exception:  # the tests that need the kernel report it
            pass


def _warm_generic_kernels() -> None:
    """The generic kernels of a ParallelEnv step and of a compiled rollout."""
    import warnings

    import formation_env
    from formation_env.evaluation import make_runner, rollout

    env = formation_env.parallel_env("tetrahedron")
    env.reset(seed=0)
    env.step({a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rollout(make_runner("ida-pbc", {}), "tetrahedron", range(2), 1.0, compiled=True)


def _warm_tetrahedron_module() -> None:
    """The specialised module of ``paper_tetrahedron`` (residual actions): its fused lanes pass
    first (it needs no generic kernel, so it compiles while another worker compiles those), then
    its control period, alone and as the claimed driver of the threaded step."""
    import inspect

    from test_specialise import _period_inputs, period_task, troubled_batch

    from formation_env import compiled
    from formation_env.compiled import specialise

    task = period_task("paper_tetrahedron")
    plan = task.period.kernel.plan
    mod = specialise.load(specialise.structure(plan, noiseless=task.period.kernel.noiseless))
    rng = np.random.default_rng(0)
    args = _period_inputs(task, troubled_batch(task, rng, 2 * compiled.LANES), rng)
    values = dict(zip(inspect.signature(mod.control_period.py_func).parameters,
                      [*args, *plan], strict=True))
    lanes = mod.period_lanes
    lanes(*(values[name] for name in inspect.signature(lanes.py_func).parameters))
    mod.control_period(*args, *plan)
    mod.control_period_claimed(np.zeros(1, np.int64), compiled.CLAIM_CHUNK, *args, *plan)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: several seconds (a 30 s reference solution); deselect with -m 'not slow'"
    )
    _compile_each_signature_once()


def _compile_each_signature_once() -> None:
    """One process at a time compiles a given numba signature of a disk-cached function.

    The kernels take 10-60 s each to compile without a cache, and the xdist workers start on
    tests that need the same ones: without this, each worker compiles its own copy at the same
    time. With it, a worker that finds another compiling the signature waits, then loads what the
    other wrote to numba's disk cache (numba looks there before it compiles). One file lock per
    (cache index, signature), taken under numba's in-process compiler lock so that the threads of
    one process never wait on each other across the two locks; a signature whose compilation
    asks for itself again (recursion) is compiled under the lock it holds already.
    """
    if FileLock is None:
        return
    try:
        from numba.core import sigutils
        from numba.core.compiler_lock import global_compiler_lock
        from numba.core.dispatcher import Dispatcher
    except ImportError:  # pragma: no cover - without numba
        return
    real = Dispatcher.compile
    if getattr(real, "_one_process_at_a_time", False):
        return
    locks = Path(tempfile.gettempdir()) / "formation-env-test-compile-locks"
    held: set[str] = set()

    def compile(self, sig):
        index = getattr(getattr(getattr(self, "_cache", None), "_cache_file", None),
                        "_index_path", None)  # numba's NullCache (no disk cache) has none
        if index is None:
            return real(self, sig)
        args, _ = sigutils.normalize_signature(sig)
        if tuple(args) in self.overloads:
            return real(self, sig)
        key = hashlib.sha256(f"{os.path.abspath(index)}|{args}".encode()).hexdigest()[:32]
        with global_compiler_lock:
            if key in held:
                return real(self, sig)
            locks.mkdir(parents=True, exist_ok=True)
            held.add(key)
            try:
                with FileLock(str(locks / f"{key}.lock"), timeout=1800):
                    return real(self, sig)
            finally:
                held.discard(key)

    compile._one_process_at_a_time = True
    Dispatcher.compile = compile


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
