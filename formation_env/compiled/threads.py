"""Large batches on several threads: the package's thread pool, chunks claimed from an atomic
counter (:func:`claim`, :func:`run_claimed`), contiguous slices (:func:`run_batched`,
:func:`run_split`) and the number of threads (:func:`n_threads`, ``FORMATION_ENV_THREADS``)."""

from __future__ import annotations

import os

import numpy as np

from .jit import _JIT, _cpu_relax, _fetch_add, _load_acquire, _njit
from .lanes import LANES

PARALLEL_MIN_BATCH = 256
"""Batches at least this large are split over threads (the kernels release the GIL): whole
compiled rollouts (:func:`~formation_env.evaluation.rollout`, which hand their chunks to the
pool once, not once a step) and the kernel calls of :class:`~formation_env.compiled.loop.CompiledLoop`
(:func:`run_split`). Below it :func:`run_claimed` and :func:`run_batched` run one call."""

STEP_PARALLEL_MIN_BATCH = 1024
"""A step of the batched envs' compiled control period
(:class:`~formation_env.compiled.dispatch.CompiledPeriod`) is split over threads from this many
episodes. Below it the handoff to the pool and the join, every step, cost more than the second
thread saves: on the 2-vCPU AMD Zen 3 machine of docs/performance.md two threads ran the step
at 0.60x to 0.89x of one thread's speed at 256 and 384 episodes, 0.99x to 1.03x at 512, 0.84x
to 1.53x at 768 and 1.05x to 1.23x at 1024."""

_POOL = None


THREADS_VAR = "FORMATION_ENV_THREADS"
"""The environment variable of the thread count of large batches (:func:`n_threads`)."""
_parsed: dict[tuple[str | None, int], int] = {}  # (variable, usable CPUs) -> threads


def n_threads() -> int:
    """Threads for large batches: ``FORMATION_ENV_THREADS`` (an integer >= 1) or the CPUs this
    process may run on (``_usable_cpus()``), and never more than those.

    Read at every call (a change takes effect at the next step). A value that is not an integer
    >= 1 is ignored with one warning naming the variable, and the usable CPUs are used; a value
    above them is capped at them with one warning (99999 threads used to be spawned: a step
    of 1024 episodes took seconds instead of milliseconds).
    """
    raw, cpus = os.environ.get(THREADS_VAR), _usable_cpus()
    k = _parsed.get((raw, cpus))
    if k is None:
        if raw is None:
            k = cpus
        else:
            import warnings

            try:
                k = int(raw.strip())
            except ValueError:  # not an integer (or one of more than 4300 digits)
                k = 0
            shown = raw if len(raw) <= 40 else f"{raw[:37]}..."
            if k < 1:
                warnings.warn(f"{THREADS_VAR} must be an integer >= 1, got {shown!r}; using "
                              f"{cpus} (the CPUs this process may use)", RuntimeWarning,
                              stacklevel=2)
                k = cpus
            elif k > cpus:
                warnings.warn(f"{THREADS_VAR}={shown} is more than the {cpus} CPUs this process "
                              f"may use; using {cpus}", RuntimeWarning, stacklevel=2)
                k = cpus
        _parsed[raw, cpus] = k
    return k


def _pool(k: int):
    """The package's thread pool, of ``k`` threads (made anew when ``k`` changes)."""
    global _POOL
    if _POOL is None or _POOL._max_workers != k:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=k, thread_name_prefix="formation_env")
    return _POOL


def run_batched(fn, nb: int) -> None:
    """Call ``fn(sl)`` over the batch: once with ``sl=None`` (the whole batch), or for large
    batches with one contiguous slice per thread (the thread count is read only for those),
    the first on the calling thread and the others on the pool, joined as in
    :func:`run_claimed`. Batches below :data:`PARALLEL_MIN_BATCH` run as one call."""
    if nb < PARALLEL_MIN_BATCH:
        fn(None)
        return
    k = n_threads()
    if k <= 1:
        fn(None)
        return
    bounds = np.linspace(0, nb, k + 1).astype(int)
    slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    _on_threads(lambda i: fn(slices[i]), k, cancel_unstarted=False)


def _wait_all(futures, first_error=None) -> None:
    """Wait for every future, then raise ``first_error`` if given, else the first future's
    error: no thread is still writing into the caller's arrays when this returns or raises."""
    from concurrent.futures import wait

    wait(futures)
    if first_error is not None:
        raise first_error
    for f in futures:
        f.result()


@_njit
def claim(counter) -> int:
    """The next unclaimed chunk's index from ``counter`` (int64, (1,)), shared by the threads
    that run one batch (:func:`run_claimed`): each index is handed out once."""
    return _fetch_add(counter, 1)


JOIN_SPINS = 1 << 13
"""How long the calling thread of :func:`run_claimed` and :func:`run_batched` spins (``pause``
loops, without the GIL) for the pool threads' last chunks or slices before it blocks: ~0.23 ms
on the AMD Zen 4 machine of docs/performance.md (28 ns a spin), past the 0.13 ms by which the
pool thread finished after the calling thread in nine steps of ten there. Blocking costs a
wake-up of the waiting thread on top (~0.1 ms there). With more threads than the CPUs this process may run on
(``_usable_cpus``) it does not spin: its core may be what a pool thread waits for. Without
the JIT (``NUMBA_DISABLE_JIT=1``) it blocks at once."""


@_njit
def _spin_until(counter, target, spins) -> bool:
    """Whether ``counter[0]`` reaches ``target`` (atomic loads) within ``spins`` tries."""
    for _ in range(spins):
        if _load_acquire(counter) >= target:
            return True
        _cpu_relax()
    return _load_acquire(counter) >= target


@_njit
def _mark_done(counter) -> None:
    _fetch_add(counter, 1)


def _usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS tells it, else the count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def run_claimed(driver, chunk: int, args: tuple) -> None:
    """``driver(counter, chunk, *args)`` on the calling thread and on :func:`n_threads` - 1 pool
    threads, for a batch (the leading axis of ``args[0]``) whose chunks the driver claims one at
    a time (:func:`claim`) until none is left: a thread slowed by other work on its core takes
    fewer chunks (fixed slices would make the batch wait for the slowest).

    ``chunk`` is the largest chunk, in episodes (>= 1); a batch too small for two chunks per
    thread gets smaller ones (multiples of :data:`~formation_env.compiled.lanes.LANES`). Below
    :data:`PARALLEL_MIN_BATCH`
    episodes, or on one thread, one call runs every chunk. A pool thread that has not started
    when the calling thread runs out of chunks is cancelled (it would find none left: so two
    callers sharing the pool, or a call from a pool thread, do not wait for each other's queued
    work). Every started thread's driver has returned when this returns or raises (the calling
    thread's error first, else the first pool thread's): each pool thread counts itself done
    once its driver returns, and the calling thread waits for that count, spinning for up to
    :data:`JOIN_SPINS` (when there are no more threads than usable CPUs) before it blocks on the
    pool's futures."""
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 episode, got {chunk}")
    nb = args[0].shape[0]
    counter = np.zeros(1, dtype=np.int64)
    k = n_threads() if nb >= PARALLEL_MIN_BATCH else 1
    if k <= 1:
        driver(counter, chunk, *args)
        return
    chunk = min(chunk, LANES * -(-nb // (2 * k * LANES)))  # at least two chunks per thread
    # the calling thread claims chunks too, from the start; a pool thread that has not started
    # when it runs out would find none left
    _on_threads(lambda i: driver(counter, chunk, *args), k, cancel_unstarted=True)


def _on_threads(work, k: int, cancel_unstarted: bool) -> None:
    """``work(i)`` for ``i`` in ``range(k)``: ``work(0)`` on the calling thread, the others on
    the pool's threads (``cancel_unstarted``: those that have not started once ``work(0)`` has
    returned are cancelled). Returns or raises once every started call has returned: each pool
    thread counts itself done, and the calling thread waits for that count, spinning for up to
    :data:`JOIN_SPINS` (when there are no more threads than usable CPUs) before it blocks on
    the futures. Raises the calling thread's error first, else the first pool thread's."""
    pool = _pool(k)
    done = np.zeros(1, dtype=np.int64)
    errors: list = [None] * (k - 1)

    def on_pool(i):
        try:
            work(i + 1)
        except BaseException as exc:  # raised by the calling thread
            errors[i] = exc
        finally:  # the work's stores come before this count (release, then acquire)
            _mark_done(done)

    futures = [pool.submit(on_pool, i) for i in range(k - 1)]
    error = None
    try:
        work(0)
    except BaseException as exc:  # re-raised once every started call has returned
        error = exc
    started = [f for f in futures if not f.cancel()] if cancel_unstarted else futures
    spins = JOIN_SPINS if _JIT and k <= _usable_cpus() else 0
    if not _spin_until(done, len(started), spins):
        _wait_all(started)
    if error is not None:
        raise error
    for exc in errors:
        if exc is not None:
            raise exc


def run_split(kernel, per_episode: tuple, shared: tuple) -> None:
    """``kernel(*per_episode, *shared)`` over the batch (the leading axis of the ``per_episode``
    arrays): one call, or one per contiguous slice on the thread pool (:func:`run_batched`)."""
    nb = per_episode[0].shape[0]
    if nb < PARALLEL_MIN_BATCH:
        kernel(*per_episode, *shared)
        return
    run_batched(lambda sl: kernel(*(per_episode if sl is None else [a[sl] for a in per_episode]),
                                  *shared), nb)
