"""Large batches on several threads: the threads claim chunks of episodes from one shared counter
(``compiled.claim``, an atomic add) until none is left, so that a thread slowed by other work on
its core takes fewer chunks. Every index is handed out once, and the numbers are those of one call
over the whole batch, bit for bit, for every chunk size and thread count, generic and specialised.
"""

from __future__ import annotations

import hashlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from test_soa import assert_same_bits
from test_specialise import PERIOD_CASES, _period_inputs, period_task, troubled_batch

from formation_env import compiled
from formation_env.compiled import specialise

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba not installed")


@pytest.fixture(autouse=True)
def _cpus_for_every_thread_count(monkeypatch):
    """These tests ask for up to 3 threads whatever the machine: compiled.n_threads caps the
    thread count at the CPUs the process may use, which here are said to be plenty."""
    monkeypatch.setattr(compiled.threads, "_usable_cpus", lambda: 64)


def _grab_fn():
    import numba

    @numba.njit(nogil=True)
    def grab(counter, seen, n):
        """Claim indices until ``n``; count each in ``seen``; return how many this thread got."""
        got = 0
        while True:
            k = compiled.claim(counter)
            if k >= n:
                return got
            seen[k] += 1
            got += 1

    return grab


def test_claim_hands_out_every_index_once_across_threads():
    grab = _grab_fn()
    n, k = 400_000, 4
    grab(np.zeros(1, np.int64), np.zeros(1, np.int64), 1)  # compiled outside the race
    counter, seen = np.zeros(1, np.int64), np.zeros(n, np.int64)
    with ThreadPoolExecutor(k) as pool:
        got = [f.result() for f in [pool.submit(grab, counter, seen, n) for _ in range(k)]]
    assert sum(got) == n
    np.testing.assert_array_equal(seen, 1)  # a lost update would show as a 0 and a 2
    assert counter[0] == n + k  # each thread's last claim found nothing left


def test_claim_rejects_a_counter_of_another_type():
    import numba

    for bad in (np.zeros(1, np.int32), np.zeros(1), np.zeros((1, 1), np.int64)):
        with pytest.raises(numba.core.errors.TypingError):
            compiled.claim(bad)


def _assert_same(xs, ys):
    for x, y in zip(xs, ys, strict=True):
        if np.asarray(x).dtype.kind == "f":
            assert_same_bits(x, y)
        else:
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("case", list(PERIOD_CASES))
def test_claimed_period_has_the_bits_of_one_call(case, monkeypatch):
    """The generic and the specialised driver, chunks of 1 episode (every chunk below
    ``lanes_min``: the generic rows), a partial LANES chunk, the default chunk and one larger
    than the batch, on 1 to 3 threads; blown-up, put-back and colliding episodes included."""
    task = period_task(case)
    plan = task.period.kernel.plan
    mod = specialise.load(specialise.structure(plan, noiseless=task.period.kernel.noiseless))
    rng = np.random.default_rng(11)
    nb = compiled.PARALLEL_MIN_BATCH + 2 * compiled.LANES + 5
    b = troubled_batch(task, rng, nb, (1, 200, 3, 290))
    args = _period_inputs(task, b, rng)

    def run(fn, *head, threads=None):
        a = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
        if threads is None:
            fn(*head, *a, *plan)
        else:
            monkeypatch.setenv(compiled.THREADS_VAR, str(threads))
            compiled.run_claimed(fn, head[0], (*a, *plan))
        return a

    ref = run(compiled.control_period)
    for driver in (compiled.control_period_claimed, mod.control_period_claimed):
        for chunk in (1, compiled.LANES + 3, compiled.CLAIM_CHUNK, 10 * nb):
            _assert_same(ref, run(driver, np.zeros(1, np.int64), chunk))
        for threads in (1, 2, 3):
            _assert_same(ref, run(driver, compiled.CLAIM_CHUNK, threads=threads))


def test_period_call_uses_the_claimed_driver_of_its_module(monkeypatch):
    from formation_env.envs.vector import FormationVectorEnv

    env = FormationVectorEnv(compiled.PARALLEL_MIN_BATCH, "tetrahedron", action_mode="residual")
    call = env.task.period.kernel
    generic = (compiled.control_period_claimed, compiled.rollout_periods_claimed)
    spec = call.claimed_for(compiled.PARALLEL_MIN_BATCH)  # loads the specialised module
    mod = call._specialised
    assert spec == (mod.control_period_claimed, mod.rollout_periods_claimed)
    assert spec[0] is not generic[0] and spec[1] is not generic[1]
    assert call.claimed_for(specialise.MIN_BATCH - 1) == generic
    monkeypatch.setenv(specialise.ENV_VAR, "0")
    assert call.claimed_for(compiled.PARALLEL_MIN_BATCH) == generic


def _vector_hash(monkeypatch, threads: str, nb: int, fused: bool = True, **options) -> str:
    from formation_env.envs.vector import FormationVectorEnv

    monkeypatch.setenv(compiled.THREADS_VAR, threads)
    env = FormationVectorEnv(nb, "tetrahedron", action_mode="residual", max_steps=12,
                             u_sat=50.0, obs_noise=0.01, **options)
    assert env.task.fused == fused
    h = hashlib.sha256(env.reset(seed=4)[0].tobytes())
    rng = np.random.default_rng(1)
    for _ in range(20):  # autoresets included (max_steps=12)
        obs, r, term, trunc, info = env.step(
            rng.uniform(-1.2, 1.2, env.action_space.shape).astype(np.float32))
        for x in (obs, r, term, trunc, info["reason"], info["n_clipped"], env.state()):
            h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


@pytest.mark.filterwarnings("ignore:actions outside")
def test_vector_env_is_the_same_on_any_thread_count(monkeypatch):
    nb = compiled.STEP_PARALLEL_MIN_BATCH + 3 * 128 + 17  # chunks of the default size, a tail
    hashes = {t: _vector_hash(monkeypatch, t, nb) for t in ("1", "2", "3")}
    assert len(set(hashes.values())) == 1, hashes


@pytest.mark.parametrize("chunk", [1, compiled.LANES + 3, None])
def test_claimed_rollouts_have_the_python_loops_bits(chunk, monkeypatch):
    """``evaluation.rollout`` of a batch large enough for threads: chunks of 1 episode (below
    ``lanes_min``), a partial LANES chunk and the default, on 1 to 3 threads, against the Python
    loop (episodes that blow up and hit the time limit included)."""
    from test_compiled_rollout import assert_same

    from formation_env.evaluation import make_runner, rollout

    if chunk is not None:
        monkeypatch.setattr(compiled.dispatch, "CLAIM_CHUNK", chunk)
    seeds = range(compiled.PARALLEL_MIN_BATCH + 21)
    slow = rollout(make_runner("ida-pbc", {}), "tetrahedron", seeds, 3.0, compiled=False)
    assert "non_finite" in slow.reason and "time_limit" in slow.reason
    for threads in ("1", "2", "3"):
        monkeypatch.setenv(compiled.THREADS_VAR, threads)
        assert_same(rollout(make_runner("ida-pbc", {}), "tetrahedron", seeds, 3.0,
                            compiled=True), slow)


# run_claimed's threads, with Python drivers (what the compiled ones do, observable)
def _batch(nb):
    return (np.zeros((nb, 1)),)


def test_run_claimed_shrinks_chunks_for_mid_size_batches(monkeypatch):
    """At least two chunks per thread, in multiples of LANES; never above the given chunk."""
    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    seen = []

    def driver(counter, chunk, arr):
        seen.append(chunk)

    for nb, expected in ((256, 64), (300, 80), (1024, 128), (8192, 128)):
        seen.clear()
        compiled.run_claimed(driver, 128, _batch(nb))
        assert set(seen) == {expected}, (nb, seen)
    seen.clear()
    compiled.run_claimed(driver, 128, _batch(compiled.PARALLEL_MIN_BATCH - 1))  # one call
    assert seen == [128]
    for bad in (0, -3):
        with pytest.raises(ValueError, match=f"chunk must be >= 1 episode, got {bad}"):
            compiled.run_claimed(driver, bad, _batch(300))


def test_run_claimed_waits_for_every_started_thread_before_raising(monkeypatch):
    monkeypatch.setenv(compiled.THREADS_VAR, "3")
    main = threading.get_ident()
    finished, entered = [], []
    both = threading.Barrier(3, timeout=5)

    def pool_fails(counter, chunk, arr):
        both.wait()  # the caller and both pool threads are running (none is cancelled)
        if threading.get_ident() == main:
            return  # the caller is done at once
        entered.append(threading.get_ident())
        if len(entered) == 1:
            raise RuntimeError("pool thread failed")
        time.sleep(0.3)
        finished.append("pool")

    with pytest.raises(RuntimeError, match="pool thread failed"):
        compiled.run_claimed(pool_fails, 128, _batch(1024))
    assert finished == ["pool"]  # the other pool thread was not left running

    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    started = threading.Event()

    def caller_fails(counter, chunk, arr):
        if threading.get_ident() == main:
            started.wait(5)  # the pool thread is running: it is waited for, not cancelled
            raise ValueError("caller failed")
        started.set()
        time.sleep(0.2)
        finished.append("pool")

    finished.clear()
    with pytest.raises(ValueError, match="caller failed"):  # the caller's error comes first
        compiled.run_claimed(caller_fails, 128, _batch(1024))
    assert finished == ["pool"]


def test_run_claimed_cancels_pool_work_that_never_started(monkeypatch):
    """With the pool's threads busy elsewhere, the calling thread claims every chunk and returns
    without waiting for them (a call from a pool thread cannot deadlock on itself)."""
    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    release = threading.Event()
    pool = compiled.threads._pool(2)
    blockers = [pool.submit(release.wait, 10) for _ in range(2)]
    try:
        ran = []
        counted = []

        def driver(counter, chunk, arr):
            ran.append(threading.get_ident())
            while compiled.claim(counter) * chunk < arr.shape[0]:
                counted.append(1)

        t0 = time.perf_counter()
        compiled.run_claimed(driver, 128, _batch(1024))
        assert time.perf_counter() - t0 < 5
        assert ran == [threading.get_ident()] and len(counted) == 8
    finally:
        release.set()
        for f in blockers:
            f.result()


def test_spin_until_reads_the_count_and_gives_up():
    done = np.zeros(1, dtype=np.int64)
    assert compiled.threads._spin_until(done, 0, 0)
    assert not compiled.threads._spin_until(done, 1, 1000)
    compiled.threads._mark_done(done)
    compiled.threads._mark_done(done)
    assert int(done[0]) == 2 and compiled.threads._spin_until(done, 2, 0)
    assert not compiled.threads._spin_until(done, 3, 0)


@pytest.mark.parametrize(("threads", "spins", "cpus", "blocks"),
                         [(2, 1 << 30, 2, False), (3, 1 << 30, 4, False), (2, 0, 2, True),
                          (2, 1 << 30, 1, True)],
                         ids=["spin", "spin-two-pool-threads", "block", "more-threads-than-cpus"])
def test_run_claimed_joins_pool_threads_spinning_or_blocking(monkeypatch, threads, spins, cpus,
                                                            blocks):
    """The calling thread returns once every started pool thread's driver has returned, whether it
    sees that while spinning or, after JOIN_SPINS (at once with more threads than CPUs), blocked
    on the futures; a pool thread's error reaches it either way, and its writes are visible."""
    if not blocks and not compiled.jit._JIT:
        pytest.skip("NUMBA_DISABLE_JIT: the join blocks on the futures")
    monkeypatch.setattr(compiled.threads, "n_threads", lambda: threads)  # not capped at cpus: the
    # affinity may shrink after the thread count was read
    monkeypatch.setattr(compiled.threads, "JOIN_SPINS", spins)  # ~30 s of spinning, or none
    monkeypatch.setattr(compiled.threads, "_usable_cpus", lambda: cpus)
    blocked, released, lock = [], threading.Event(), threading.Lock()
    real_wait = compiled.threads._wait_all

    def wait_all(futures, *a):
        blocked.append(1)
        released.set()  # the pool threads of the blocking cases finish only now
        return real_wait(futures, *a)

    monkeypatch.setattr(compiled.threads, "_wait_all", wait_all)
    main = threading.get_ident()
    for fail in (False, True):
        blocked.clear()
        released.clear()
        everyone = threading.Barrier(threads, timeout=5)
        finished = []
        out = np.zeros(threads - 1)

        def driver(counter, chunk, arr, fail=fail, everyone=everyone, finished=finished,
                   out=out):
            everyone.wait()  # every thread has started: none is cancelled
            if threading.get_ident() == main:
                return
            with lock:
                me = len(finished)
                finished.append(None)
            if blocks:
                released.wait(5)
            else:
                time.sleep(0.02 * (1 + me))  # the pool threads finish one after the other
            out[me] = 1.0
            finished[me] = me
            if fail and me == 0:
                raise RuntimeError("pool thread failed")

        if fail:
            with pytest.raises(RuntimeError, match="pool thread failed"):
                compiled.run_claimed(driver, 128, _batch(1024))
        else:
            compiled.run_claimed(driver, 128, _batch(1024))
        assert finished == list(range(threads - 1)) and (out == 1.0).all()
        assert blocked == ([1] if blocks else [])


# run_batched: fixed slices, the first on the calling thread
def test_run_batched_runs_the_first_slice_on_the_calling_thread(monkeypatch):
    main = threading.get_ident()
    nb = 1024
    for threads, expected in (("1", [(None, True)]),
                              ("2", [(slice(0, nb // 2), True), (slice(nb // 2, nb), False)]),
                              ("3", [(slice(0, 341), True), (slice(341, 682), False),
                                     (slice(682, nb), False)])):
        monkeypatch.setenv(compiled.THREADS_VAR, threads)
        seen = []
        compiled.run_batched(lambda sl, seen=seen: seen.append((sl, threading.get_ident() == main)),
                            nb)
        assert sorted(seen, key=lambda x: -1 if x[0] is None else x[0].start) == expected
    seen = []
    compiled.run_batched(lambda sl: seen.append(sl), compiled.PARALLEL_MIN_BATCH - 1)  # one call
    assert seen == [None]


@pytest.mark.parametrize("where", ["calling", "pool"])
def test_run_batched_raises_after_every_slice_has_returned(monkeypatch, where):
    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    main = threading.get_ident()
    finished = []

    def fn(sl):
        on_main = threading.get_ident() == main
        if not on_main:
            time.sleep(0.05)  # the pool's slice ends last
        finished.append(sl.start)
        if on_main == (where == "calling"):
            raise RuntimeError(f"{where} slice failed")

    with pytest.raises(RuntimeError, match=f"{where} slice failed"):
        compiled.run_batched(fn, 1024)
    assert sorted(finished) == [0, 512]


@pytest.mark.filterwarnings("ignore:actions outside")
def test_sampled_reference_env_is_the_same_on_any_thread_count(monkeypatch):
    """The step with a sampled reference (its kernel calls split by ``run_split``)."""
    nb = compiled.PARALLEL_MIN_BATCH + 17
    hashes = {t: _vector_hash(monkeypatch, t, nb, fused=False, reference_input="measured")
              for t in ("1", "2", "3")}
    assert len(set(hashes.values())) == 1, hashes
