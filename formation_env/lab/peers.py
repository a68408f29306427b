"""Step-throughput measurements of peer multi-agent simulators (MPE2, VMAS, JaxMARL).

Part of the package, so that ``formation-env benchmark`` finds it in a wheel install; the peers
themselves come from the optional ``peers`` extra (``pip install 'formation-env[peers]'``, with a
CPU torch first). There are no heavy imports at module level: each peer is imported lazily inside
its own function, and a missing peer raises ``ImportError`` with a clear message (the callers
report it and skip that peer).

Every benchmark function returns a dict::

    {"name": str, "settings": dict, "median_s_per_call": float,
     "steps_per_s": float, "repeats": int}

where ``steps_per_s`` counts environment-steps (batch size * calls per
second; for a ``lax.scan`` call of ``n_steps`` steps a call counts as
``batch * n_steps`` env-steps) and ``median_s_per_call`` is the median over
``repeats`` timed repeats (warm-up excluded) of the mean wall time of one
call in that repeat.

Peers:

* ``mpe2_simple_spread_parallel``  PettingZoo MPE successor (``mpe2``),
  one env, parallel API, numpy.
* ``vmas_navigation``  VMAS ``navigation`` scenario, torch, batched.
* ``jaxmarl_simple_spread``  JaxMARL ``MPE_simple_spread_v3``, jax,
  ``jit(vmap(step))`` per call, and a ``lax.scan`` rollout inside one jit.

Run ``python -m formation_env.lab.peers --help`` (or ``python benchmarks/peers.py --help``) for the
peers-only CLI.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["BATCH_SIZES", "format_table", "jaxmarl_simple_spread", "main",
           "mpe2_simple_spread_parallel", "run_all", "vmas_navigation"]

BATCH_SIZES = (1, 32, 1024, 8192)

# Number of distinct pre-generated action sets each benchmark cycles
# through (so the timed loop does not sample actions, but the actions are
# not a single constant either).
ACTION_POOL = 16


def _missing(peer: str, package: str, err: Exception) -> ImportError:
    return ImportError(
        f"peer {peer!r} is not available: could not import {package!r} ({err}). "
        f"Install it with `pip install 'formation-env[peers]'` (or `pip install {package}`)."
    )


def _clock() -> tuple[float, float]:
    """(wall, process-CPU) time stamps."""
    return time.perf_counter(), time.process_time()


def _result(name: str, settings: dict[str, Any],
            timings: Sequence[tuple[float, float]],
            env_steps_per_call: int) -> dict[str, Any]:
    """``timings``: per repeat, (wall s per call, process-CPU s per call).

    The CPU figure (all threads of this process) is an extra, noise-robust
    view for a shared machine: for a single-threaded peer it is what the
    wall time would be on an idle core; it is not a throughput by itself.
    """
    per_call = [w for w, _ in timings]
    cpu = [c for _, c in timings]
    med = statistics.median(per_call)
    return {
        "name": name,
        "settings": settings,
        "median_s_per_call": med,
        "steps_per_s": env_steps_per_call / med,
        "repeats": len(per_call),
        "all_s_per_call": per_call,
        "median_cpu_s_per_call": statistics.median(cpu),
        "cpu_steps_per_s": env_steps_per_call / max(statistics.median(cpu), 1e-12),
    }


# --------------------------------------------------------------------------
# mpe2 (PettingZoo MPE), single environment, parallel API
# --------------------------------------------------------------------------

def mpe2_simple_spread_parallel(n_steps: int = 2000, repeats: int = 3,
                                seed: int = 0, N: int = 4,
                                warmup: int = 200) -> dict[str, Any]:
    """Time ``env.step`` of mpe2 ``simple_spread_v3.parallel_env`` (``simple_spread_v4`` where
    only that is installed: mpe2 1.2 renamed it; the ``peers`` extra keeps mpe2 below 1.2, so
    that the peer is the env the README's numbers were measured against).

    N agents/landmarks, ``continuous_actions=True`` (Box(0, 1, (5,))),
    default ``max_cycles=25``.  Actions are sampled before timing with a
    seeded numpy generator; the env is reset when all agents are done, and
    reset time is *not* counted (only the ``env.step`` calls are timed).
    """
    try:
        import numpy as np
        name = "simple_spread_v3"
        try:
            from mpe2 import simple_spread_v3
            package = "mpe2"
        except ImportError as err_mpe2:
            try:  # mpe2 >= 1.2
                from mpe2 import simple_spread_v4 as simple_spread_v3
                package, name = "mpe2", "simple_spread_v4"
            except ImportError:
                try:  # older home of the same env
                    from pettingzoo.mpe import simple_spread_v3  # type: ignore
                except ImportError:
                    raise err_mpe2 from None
                package = "pettingzoo.mpe"
    except ImportError as err:
        raise _missing("mpe2_simple_spread_parallel", "mpe2", err) from err

    env = simple_spread_v3.parallel_env(N=N, continuous_actions=True)
    env.reset(seed=seed)
    agents = list(env.possible_agents)
    rng = np.random.default_rng(seed)
    pool: list[dict[str, Any]] = []
    for _ in range(ACTION_POOL):
        acts = {}
        for a in agents:
            space = env.action_space(a)
            acts[a] = rng.uniform(space.low, space.high).astype(space.dtype)
        pool.append(acts)

    step = env.step
    reset = env.reset

    perf, cpu_clock = time.perf_counter, time.process_time

    def run(count: int, counter: list[int]) -> tuple[float, float]:
        wall = cpu = 0.0
        for i in range(count):
            if not env.agents:
                counter[0] += 1
                reset(seed=seed + counter[0])
            acts = pool[i % ACTION_POOL]
            t0, c0 = perf(), cpu_clock()
            step(acts)
            wall += perf() - t0
            cpu += cpu_clock() - c0
        return wall / count, cpu / count

    counter = [0]
    run(warmup, counter)
    timings = [run(n_steps, counter) for _ in range(repeats)]
    version = _version(package.split(".")[0])
    settings = {
        "package": f"{package} {version}", "env": f"{name}.parallel_env",
        "N": N, "continuous_actions": True, "max_cycles": 25, "batch": 1,
        "n_steps": n_steps, "seed": seed,
        "timed": "env.step only (reset on done, untimed)",
    }
    env.close()
    return _result("mpe2 simple_spread (parallel)", settings, timings, 1)


# --------------------------------------------------------------------------
# VMAS navigation (torch)
# --------------------------------------------------------------------------

def vmas_navigation(num_envs: int = 32, n_steps: int = 500, repeats: int = 3,
                    seed: int = 0, num_threads: int | None = None,
                    n_agents: int = 4, warmup: int = 20) -> dict[str, Any]:
    """Time ``env.step`` of the VMAS ``navigation`` scenario on CPU.

    n_agents=4, collisions=False, continuous actions, no max_steps (infinite
    horizon, no resets inside the timed loop: VMAS does not auto-reset, and
    with random actions episodes essentially never finish).
    ``torch.set_flush_denormal(True)`` is set (VMAS CPU throughput collapses
    when subnormal floats appear).  ``num_threads`` defaults to
    ``_vmas_default_threads(num_envs)``.
    """
    try:
        from importlib.util import find_spec

        if find_spec("vmas") is None:  # checked first: without vmas, torch is not imported
            raise ImportError("No module named 'vmas'")
        import torch
        import vmas
    except ImportError as err:
        raise _missing("vmas_navigation", "vmas", err) from err

    if num_threads is None:
        num_threads = _vmas_default_threads(num_envs)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    flush_ok = torch.set_flush_denormal(True)
    try:
        torch.manual_seed(seed)
        env = vmas.make_env(
            scenario="navigation", num_envs=num_envs, device="cpu",
            continuous_actions=True, seed=seed, n_agents=n_agents,
            collisions=False,
        )
        env.reset()
        with torch.no_grad():
            pool = [[a.clone() for a in env.get_random_actions()]
                    for _ in range(ACTION_POOL)]
        step = env.step

        def run(count: int) -> tuple[float, float]:
            with torch.no_grad():
                t0, c0 = _clock()
                for i in range(count):
                    step(pool[i % ACTION_POOL])
                t1, c1 = _clock()
            return (t1 - t0) / count, (c1 - c0) / count

        run(warmup)
        timings = [run(n_steps) for _ in range(repeats)]
    finally:
        torch.set_num_threads(old_threads)
    settings = {
        "package": f"vmas {_version('vmas')}, torch {torch.__version__}",
        "scenario": "navigation", "n_agents": n_agents, "collisions": False,
        "device": "cpu", "continuous_actions": True, "batch": num_envs,
        "n_steps": n_steps, "seed": seed, "torch_threads": num_threads,
        "flush_denormal": flush_ok, "resets": "none (infinite horizon)",
    }
    return _result("vmas navigation", settings, timings, num_envs)


def _vmas_default_threads(num_envs: int) -> int:
    """torch intra-op threads for VMAS on this 2-core box: 1.

    Measured (shared, loaded 2-core box): 1 and 2 threads tie up to batch
    1024 (VMAS is dispatch-bound there), and at batch 8192 / 32768 two
    threads were 5-10x *slower* than one (OpenMP barriers stall whenever
    the other core is busy).  Pass ``num_threads=2`` to measure it anyway.
    """
    return 1


# --------------------------------------------------------------------------
# JaxMARL MPE simple_spread (jax)
# --------------------------------------------------------------------------

def jaxmarl_simple_spread(num_envs: int = 32, n_steps: int = 500,
                          repeats: int = 3, seed: int = 0,
                          mode: str = "step", num_agents: int = 4,
                          scan_length: int | None = None,
                          ) -> dict[str, Any]:
    """Time JaxMARL ``MPE_simple_spread_v3`` (continuous actions, N=4
    agents and 4 landmarks, default max_steps=25 with built-in auto-reset).

    mode="step": ``jax.jit(jax.vmap(env.step))`` called ``n_steps`` times
    from Python with pre-generated keys and actions; ``block_until_ready``
    on every call's outputs (so each call is a synchronous env step, like
    the numpy/torch peers).  A call = ``num_envs`` env-steps.

    mode="scan": one jitted function runs ``jax.lax.scan`` over
    ``scan_length`` steps (default ``n_steps``) of the vmapped step,
    cycling through the pre-generated action pool; keys are passed in as
    scan inputs; the returned final state/obs are blocked on.  A call =
    ``num_envs * scan_length`` env-steps.  ``n_steps`` env-steps per env
    are timed per repeat in both modes.
    """
    try:
        import jax
        import jax.numpy as jnp
        import jaxmarl
        from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT
    except ImportError as err:
        raise _missing("jaxmarl_simple_spread", "jaxmarl", err) from err

    if mode not in ("step", "scan"):
        raise ValueError(f"mode must be 'step' or 'scan', got {mode!r}")

    env = jaxmarl.make("MPE_simple_spread_v3", num_agents=num_agents,
                       num_landmarks=num_agents, action_type=CONTINUOUS_ACT)
    agents = list(env.agents)
    key = jax.random.PRNGKey(seed)
    key, k_reset, k_act = jax.random.split(key, 3)

    v_reset = jax.jit(jax.vmap(env.reset))
    v_step = jax.jit(jax.vmap(env.step))
    obs, state = v_reset(jax.random.split(k_reset, num_envs))

    # Action pool: ACTION_POOL x {agent: (num_envs, 5)} in Box(0, 1).
    act_keys = jax.random.split(k_act, len(agents))
    pool = {
        a: jax.random.uniform(act_keys[i], (ACTION_POOL, num_envs, 5),
                              dtype=jnp.float32)
        for i, a in enumerate(agents)
    }
    pool_list = [{a: pool[a][j] for a in agents} for j in range(ACTION_POOL)]
    jax.block_until_ready((pool, pool_list, state))

    backend = jax.default_backend()
    settings: dict[str, Any] = {
        "package": f"jaxmarl {_version('jaxmarl')}, jax {jax.__version__}",
        "env": "MPE_simple_spread_v3", "num_agents": num_agents,
        "num_landmarks": num_agents, "action_type": CONTINUOUS_ACT,
        "max_steps": int(env.max_steps), "auto_reset": True,
        "batch": num_envs, "seed": seed, "backend": backend,
    }

    if mode == "step":
        # Pre-generated step keys: one list of n_steps per-call key batches,
        # reused by the warm-up and every repeat (the state differs, so the
        # reuse only repeats the reset/noise randomness).  Building one
        # device array per call costs ~0.1-0.2 ms each, so keep it n_steps.
        keys = list(jax.random.split(key, n_steps * num_envs).reshape(
            n_steps, num_envs, -1))
        jax.block_until_ready(keys)

        # Compile + warm up (one full repeat's worth of calls).
        t_compile = time.perf_counter()
        out = v_step(keys[0], state, pool_list[0])
        jax.block_until_ready(out)
        t_compile = time.perf_counter() - t_compile
        state = out[1]

        def run(count: int, state):
            t0, c0 = _clock()
            for i in range(count):
                out = v_step(keys[i], state, pool_list[i % ACTION_POOL])
                jax.block_until_ready(out)
                state = out[1]
            t1, c1 = _clock()
            return ((t1 - t0) / count, (c1 - c0) / count), state

        _, state = run(n_steps, state)  # warm-up: one untimed repeat
        timings = []
        for _ in range(repeats):
            t, state = run(n_steps, state)
            timings.append(t)
        settings.update({
            "mode": "jit(vmap(step)) per call, block_until_ready each call",
            "n_steps": n_steps, "compile_s": round(t_compile, 3)})
        return _result("jaxmarl simple_spread jit(vmap(step))", settings,
                       timings, num_envs)

    # mode == "scan"
    length = scan_length or n_steps
    calls = max(1, n_steps // length)

    obs_dim = env.observation_space(agents[0]).shape[0]

    def rollout(state, keys):
        # Observations and rewards are folded into running sums that are
        # returned, so XLA cannot dead-code-eliminate get_obs / rewards (a
        # scan that keeps only the state would time physics alone).
        def body(carry, k):
            st, i, acc_obs, acc_rew = carry
            acts = {a: pool[a][i % ACTION_POOL] for a in agents}
            obs, st, rew, dones, info = jax.vmap(env.step)(k, st, acts)
            acc_obs = acc_obs + sum(obs[a] for a in agents)
            acc_rew = acc_rew + sum(rew[a] for a in agents)
            return (st, i + 1, acc_obs, acc_rew), None
        init = (state, jnp.int32(0),
                jnp.zeros((num_envs, obs_dim), jnp.float32),
                jnp.zeros((num_envs,), jnp.float32))
        (state, _, acc_obs, acc_rew), _ = jax.lax.scan(body, init, keys)
        return state, acc_obs, acc_rew

    rollout_j = jax.jit(rollout)
    # calls distinct key blocks of shape (length, num_envs, 2), reused by
    # the warm-up and every repeat.
    keys = list(jax.random.split(key, calls * length * num_envs).reshape(
        calls, length, num_envs, -1))
    jax.block_until_ready(keys)

    t_compile = time.perf_counter()
    state = jax.block_until_ready(rollout_j(state, keys[0]))[0]
    t_compile = time.perf_counter() - t_compile

    def run_scan(count: int, state):
        t0, c0 = _clock()
        for i in range(count):
            out = rollout_j(state, keys[i])
            state = out[0]
        jax.block_until_ready(out)
        t1, c1 = _clock()
        return ((t1 - t0) / count, (c1 - c0) / count), state

    if calls > 1:  # the compile call above already warmed up one call
        _, state = run_scan(calls - 1, state)
    timings = []
    for _ in range(repeats):
        t, state = run_scan(calls, state)
        timings.append(t)
    settings.update({
        "mode": "jit(lax.scan(vmap(step))) rollout per call; obs and "
                "rewards summed into the carry (kept live)",
        "scan_length": length, "calls_per_repeat": calls,
        "n_steps": calls * length, "compile_s": round(t_compile, 3)})
    return _result(f"jaxmarl simple_spread lax.scan({length})", settings,
                   timings, num_envs * length)


# --------------------------------------------------------------------------
# helpers / CLI
# --------------------------------------------------------------------------

def _version(dist: str) -> str:
    try:
        from importlib.metadata import version
        return version(dist)
    except Exception:
        return "?"


def _loadavg() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def _steps_for(batch: int, base: dict[int, int]) -> int:
    """n_steps per repeat for a batch size, from a table with fallback."""
    if batch in base:
        return base[batch]
    keys = sorted(base)
    for k in keys:
        if batch <= k:
            return base[k]
    return base[keys[-1]]


# n_steps per repeat chosen so that one repeat takes ~0.5-2 s on the
# 2-core box (measured).  Larger batches -> fewer steps.
VMAS_STEPS = {1: 300, 32: 300, 1024: 300, 8192: 150}
JAX_STEP_STEPS = {1: 4000, 32: 3000, 1024: 200, 8192: 40}
JAX_SCAN_STEPS = {1: 20000, 32: 4000, 1024: 250, 8192: 60}


def run_all(batch_sizes: Sequence[int] = BATCH_SIZES, repeats: int = 3,
            seed: int = 0, peers: Sequence[str] = ("mpe2", "vmas", "jaxmarl"),
            vmas_threads: Sequence[int | None] = (None,),
            scale: float = 1.0,
            log: Callable[[str], None] = lambda s: print(s, file=sys.stderr,
                                                          flush=True),
            ) -> list[dict[str, Any]]:
    """Run every available peer at every batch size; return result dicts.
    A peer that is not installed is reported once (with its ImportError)
    and skipped.  ``scale`` multiplies every n_steps (for quick runs)."""
    results: list[dict[str, Any]] = []

    def sc(n: int) -> int:
        return max(2, int(n * scale))

    def attempt(label: str, fn: Callable[[], dict[str, Any]]) -> bool:
        t0 = time.perf_counter()
        try:
            res = fn()
        except ImportError as err:
            log(f"[skip] {label}: {err}")
            return False
        res["wall_s"] = time.perf_counter() - t0
        results.append(res)
        log(f"[done] {label}: {res['steps_per_s']:,.0f} env-steps/s "
            f"({res['wall_s']:.1f} s)")
        return True

    if "mpe2" in peers:
        attempt("mpe2 batch=1", lambda: mpe2_simple_spread_parallel(
            n_steps=sc(2000), repeats=repeats, seed=seed))
    if "vmas" in peers:
        ok = True
        for b in batch_sizes:
            for th in vmas_threads:
                if not ok:
                    break
                ok = attempt(f"vmas batch={b} threads={th}",
                             lambda b=b, th=th: vmas_navigation(
                                 num_envs=b, n_steps=sc(_steps_for(b, VMAS_STEPS)),
                                 repeats=repeats, seed=seed, num_threads=th))
    if "jaxmarl" in peers:
        ok = True
        for b in batch_sizes:
            if not ok:
                break
            ok = attempt(f"jaxmarl step batch={b}",
                         lambda b=b: jaxmarl_simple_spread(
                             num_envs=b, n_steps=sc(_steps_for(b, JAX_STEP_STEPS)),
                             repeats=repeats, seed=seed, mode="step"))
            if ok:
                n = sc(_steps_for(b, JAX_SCAN_STEPS))
                attempt(f"jaxmarl scan batch={b}",
                        lambda b=b, n=n: jaxmarl_simple_spread(
                            num_envs=b, n_steps=n, repeats=repeats, seed=seed,
                            mode="scan", scan_length=n))
    return results


def format_table(results: Sequence[dict[str, Any]]) -> str:
    """Plain-text table; ``cpu-steps/s`` is batch / process-CPU s per call
    (noise-robust on a shared box; for multi-threaded peers it sums the
    threads' CPU)."""
    head = (f"{'peer':<40} {'batch':>6} {'thr':>4} {'n_steps':>8} "
            f"{'s/call':>10} {'env-steps/s':>13} {'cpu-steps/s':>13} "
            f"{'min..max steps/s':>23} {'rep':>3}")
    lines = [head, "-" * len(head)]
    for r in results:
        s = r["settings"]
        thr = s.get("torch_threads", "")
        per = r["median_s_per_call"]
        steps = r["steps_per_s"] * per  # env-steps per call
        lo = steps / max(r["all_s_per_call"])
        hi = steps / min(r["all_s_per_call"])
        lines.append(
            f"{r['name']:<40} {s.get('batch', 1):>6} {thr!s:>4} "
            f"{s.get('n_steps', ''):>8} {per:>10.3e} "
            f"{r['steps_per_s']:>13,.0f} {r.get('cpu_steps_per_s', 0):>13,.0f} "
            f"{f'{lo:,.0f}..{hi:,.0f}':>23} {r['repeats']:>3}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=list(BATCH_SIZES))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--peers", nargs="+", default=["mpe2", "vmas", "jaxmarl"],
                   choices=["mpe2", "vmas", "jaxmarl"])
    p.add_argument("--vmas-threads", type=int, nargs="+", default=None,
                   help="torch thread counts to try for VMAS "
                        "(default: 1; e.g. --vmas-threads 1 2)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply every n_steps (e.g. 0.1 for a smoke run)")
    p.add_argument("--json", default=None, help="also write results as JSON here")
    args = p.parse_args(argv)
    if args.repeats < 3:
        print("note: fewer than 3 repeats requested", file=sys.stderr)

    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OMP_NUM_THREADS",
                "XLA_FLAGS"):
        if var in os.environ:
            print(f"note: {var}={os.environ[var]} is set", file=sys.stderr)

    print(f"load average at start: {_loadavg()}", file=sys.stderr)
    t0 = time.perf_counter()
    results = run_all(args.batch_sizes, args.repeats, args.seed, args.peers,
                      vmas_threads=args.vmas_threads or (None,),
                      scale=args.scale)
    print(format_table(results))
    print(f"\ntotal wall time: {time.perf_counter() - t0:.1f} s "
          f"({os.cpu_count()} cores, python {sys.version.split()[0]}; "
          f"load average at end: {_loadavg()})")
    if args.json:
        import json
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
