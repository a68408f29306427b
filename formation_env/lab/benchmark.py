"""Throughput benchmark: our envs side by side with MPE2, VMAS and JaxMARL in the same run.

Run ``formation-env benchmark`` or ``python benchmarks/throughput.py``. Every number is the
median of ``repeats`` timed repeats after a warm-up; the peer benchmarks are
:mod:`formation_env.lab.peers`, the peers themselves come from the optional ``peers`` extra and are
skipped (with a note) when missing. Only the core dependencies are needed (the batched env is the
Gymnasium-native :class:`~formation_env.envs.vector.FormationVectorEnv`, no SB3). The machine is
shared: read the ratios, which are measured side by side, rather than the absolute numbers.
Batches that our env splits over threads (from ``compiled.STEP_PARALLEL_MIN_BATCH``
formations) are also measured on one thread, beside VMAS's one thread: the per-core comparison.
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time

import numpy as np

BATCH_SIZES = (1, 32, 1024, 8192)
SCALING_N = (10, 100, 1000, 10000)


def _median_time(fn, repeats: int) -> tuple[float, float]:
    """Median wall and CPU (this process) seconds of ``fn()`` over ``repeats``, after a warm-up."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    fn()  # warm-up (compilation, caches)
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _result(name, settings, t, calls, batch, repeats):
    wall, cpu = t
    return {"name": name, "settings": settings, "median_s_per_call": wall / calls,
            "steps_per_s": batch * calls / wall, "median_cpu_s_per_call": cpu / calls,
            "cpu_steps_per_s": batch * calls / cpu, "repeats": repeats}


def parallel_env_step(scenario="paper_tetrahedron", n_steps=2000, repeats=3, seed=0, **options):
    """Seconds per ``ParallelEnv.step`` (pre-sampled actions, reset when an episode ends)."""
    import formation_env

    options.setdefault("action_mode", "residual")
    env = formation_env.parallel_env(scenario, **options)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = [{a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
             for a in env.possible_agents} for _ in range(64)]

    def run():
        for k in range(n_steps):
            if not env.agents:
                env.reset()
            env.step(acts[k % 64])

    t = _median_time(run, repeats)
    return _result(f"formation_env ParallelEnv {scenario}", options, t, n_steps, 1, repeats)


def vec_env_step(num_envs: int, scenario="paper_tetrahedron", n_steps=None, repeats=3, seed=0,
                 **options):
    """Env-steps/s of :class:`~formation_env.envs.vector.FormationVectorEnv` (centralized view,
    Gymnasium ``VectorEnv``, next-step autoreset): ``num_envs`` env-steps per ``step`` call."""
    from formation_env.envs.vector import FormationVectorEnv

    options.setdefault("action_mode", "residual")
    if n_steps is None:
        n_steps = max(5, min(2000, 200_000 // num_envs))
    venv = FormationVectorEnv(num_envs, scenario, **options)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (8, *venv.action_space.shape)).astype(np.float32)

    def run():
        for k in range(n_steps):
            venv.step(acts[k % 8])

    t = _median_time(run, repeats)
    return _result(f"formation_env VectorEnv {scenario}", {"num_envs": num_envs, **options}, t,
                   n_steps, num_envs, repeats)


def rollouts_per_repeat(num_envs: int) -> int:
    """Rollouts in one timed repeat of a batch of ``num_envs`` episodes: ``max(1, 64 //
    num_envs)``, so that a repeat of small batches lasts long enough (a 600-step episode alone
    takes a few ms) for a burst of other work on the machine not to decide the median. The
    peer's ``lax.scan`` rollouts are timed with the same count."""
    return max(1, 64 // num_envs)


def rollout_steps(num_envs: int, scenario="paper_tetrahedron", t_final=30.0, repeats=3,
                  seed=0, reference="adaptive", calls=None):
    """Env-steps/s of a whole evaluation rollout (:func:`formation_env.evaluation.rollout`):
    ``num_envs`` episodes of ``t_final`` s in one batch, the compiled analytic controller inside
    the integrator (residual mode, zero residual), metrics included: what ``formation-env
    evaluate`` does per policy. Each repeat runs ``calls`` rollouts (default
    :func:`rollouts_per_repeat`)."""
    from ..envs.task import EnvConfig
    from ..evaluation import make_runner, rollout

    runner = make_runner(reference, {})
    seeds = list(range(seed, seed + num_envs))
    calls = rollouts_per_repeat(num_envs) if calls is None else int(calls)
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    dt = EnvConfig.make(scenario).dt
    n_steps = int(round(t_final / dt))

    def run():
        for _ in range(calls):
            rollout(runner, scenario, seeds, t_final)

    t = _median_time(run, repeats)
    r = _result(f"formation_env evaluation.rollout {scenario}",
                {"num_envs": num_envs, "reference": reference, "steps": n_steps,
                 "rollouts_per_repeat": calls}, t, calls, num_envs * n_steps, repeats)
    return r


def _scaling_run(env, zero, k: int, clock: dict) -> tuple[float, float, int]:
    """``k`` calls of ``env.step(zero)``, resets outside the timing (``clock``: the steps the
    time limit still allows, ``left``); returns the wall and CPU seconds and the early ends."""
    wall = cpu = 0.0
    ended = 0
    while k > 0:
        if not env.agents or clock["left"] == 0:  # outside the timing
            env.reset()
            clock["left"] = env.config.max_steps
        chunk, done = min(k, clock["left"]), 0
        c0, t0 = time.process_time(), time.perf_counter()
        while done < chunk:
            env.step(zero)
            done += 1
            if not env.agents:
                break
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        k -= done
        clock["left"] -= done
        if not env.agents and clock["left"] > 0:
            ended += 1
    return wall, cpu, ended


SCALING_SLICES = 5
"""Passes over the sizes in one round of :func:`scaling` (a round of the largest size lasts
about 1.5 s; one pass of each size at a time brings the moments compared within ~0.3 s)."""


def scaling(ns=SCALING_N, repeats=3, seed=0, quick=False):
    """``ParallelEnv.step`` alone, ``reset`` apart, and the peak traced memory, on the seeded
    random rigid formations ``random_<N>`` (sparse incidence), for each N in ``ns``.

    What is timed (``median_s_per_call``, ``steps_per_s``, and the CPU time of this process in
    ``median_cpu_s_per_call``): ``settings["steps_per_repeat"]`` = max(50, 100000 // N) calls
    of ``step`` (``quick``: max(5, 2000 // N)) in residual mode with zero residual actions
    (float32 arrays built once), so the embedded reference controller flies the formation; the
    median over ``repeats`` rounds, after a warm-up round of up to 10 steps. The sizes are
    interleaved: every env is built first, and a round makes ``SCALING_SLICES`` passes over
    the sizes, each size taking a fifth of its steps per pass, in an order that alternates
    from pass to pass, so that a ratio of two sizes compares times taken at the same moments
    of a shared machine (``round_s_per_call``: each round's seconds per call, its passes
    summed).
    Nothing else is inside the timed region: when an episode reaches its time limit
    (``max_steps``) or ends early (a collision, counted in ``episodes_ended``), the env is
    reset outside the timing before the next step.

    Apart from it: ``reset_s``, the median wall time of ``max(3, repeats)`` calls of ``reset()``
    (a new initial state, its observations and infos), and ``reset_seeded_s``, the same for
    ``reset(seed=seed)``, which also seeds every agent's action and observation space; and
    ``peak_traced_mb``, the peak memory traced by ``tracemalloc`` while building the env,
    resetting it and taking three steps (tracemalloc slows every allocation down).
    """
    import tracemalloc

    import formation_env

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    runs = {}
    for n in ns:
        env = formation_env.parallel_env(f"random_{n}", action_mode="residual")
        env.reset(seed=seed)
        zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
        steps = max(5, 2_000 // n) if quick else max(50, 100_000 // n)
        runs[n] = {"env": env, "zero": zero, "steps": steps, "clock": {"left": env.config.max_steps},
                   "ended": 0, "times": []}
    for n in list(ns)[::-1]:  # a warm-up round (compilation, caches)
        r = runs[n]
        _scaling_run(r["env"], r["zero"], min(r["steps"], 10), r["clock"])
    for rep in range(repeats):
        # a round: SCALING_SLICES passes over the sizes, each running its share of the round's
        # steps, the order alternating from pass to pass; a size's round time is the sum
        times = {n: [0.0, 0.0] for n in ns}
        for part in range(SCALING_SLICES):
            for n in (list(ns)[::-1] if (rep * SCALING_SLICES + part) % 2 else ns):
                r = runs[n]
                k = r["steps"] // SCALING_SLICES + (part < r["steps"] % SCALING_SLICES)
                wall, cpu, ended = _scaling_run(r["env"], r["zero"], k, r["clock"])
                times[n][0] += wall
                times[n][1] += cpu
                r["ended"] += ended
        for n in ns:
            runs[n]["times"].append(tuple(times[n]))
    out = []
    for n in ns:
        run = runs.pop(n)
        env, steps = run["env"], run["steps"]
        t = (statistics.median(w for w, _ in run["times"]),
             statistics.median(c for _, c in run["times"]))
        r = _result(f"formation_env ParallelEnv random_{n}",
                    {"action_mode": "residual", "actions": "zero residual",
                     "steps_per_repeat": steps}, t, steps, 1, repeats)
        r["round_s_per_call"] = [w / steps for w, _ in run["times"]]
        r["episodes_ended"] = run["ended"]
        for key, kwargs in (("reset_s", {}), ("reset_seeded_s", {"seed": seed})):
            walls = []
            for _ in range(max(3, repeats)):
                t0 = time.perf_counter()
                env.reset(**kwargs)
                walls.append(time.perf_counter() - t0)
            r[key] = statistics.median(walls)
        del env, run
        # memory apart from the timing (tracemalloc slows every allocation down)
        tracemalloc.start()
        env = formation_env.parallel_env(f"random_{n}", action_mode="residual")
        env.reset(seed=seed)
        zero = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}
        for _ in range(3):
            env.step(zero)
        r["peak_traced_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        del env, zero
        r["n_agents"] = n
        out.append(r)
    return out


def scaling_ratio(sc: list, lo: int, hi: int) -> dict | None:
    """``t(hi)/t(lo)`` of :func:`scaling`'s results: the ratio of the medians, and the median
    and range of the ratios round by round (interleaved rounds: the same moments); None when
    either size is missing."""
    by_n = {r["n_agents"]: r for r in sc}
    if lo not in by_n or hi not in by_n:
        return None
    a, b = by_n[lo], by_n[hi]
    out = {"of_medians": b["median_s_per_call"] / a["median_s_per_call"]}
    rounds = [y / x for x, y in zip(a.get("round_s_per_call", ()), b.get("round_s_per_call", ()),
                                    strict=False)]
    if rounds:
        out.update(round_median=statistics.median(rounds), round_min=min(rounds),
                   round_max=max(rounds))
    return out


def versions() -> dict:
    """Versions of the packages that matter for the numbers (peers when installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for dist in ("formation-env", "numpy", "numba", "gymnasium", "pettingzoo", "torch", "vmas",
                 "mpe2", "jax", "jaxmarl"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return out


def median_round(rounds: list) -> dict:
    """The result of the round with the median wall-clock rate (the lower middle one of an even
    count), with every round's rate in ``round_steps_per_s`` and their count in ``repeats``."""
    if not rounds:
        raise ValueError("median_round needs at least one round")
    rates = [r["steps_per_s"] for r in rounds]
    middle = sorted(range(len(rounds)), key=rates.__getitem__)[(len(rounds) - 1) // 2]
    return {**rounds[middle], "repeats": len(rounds), "round_steps_per_s": rates}


def _round_ratios(ours: dict, peer: dict) -> list[float]:
    """Ours over the peer, round by round, where both hold the same count of rounds."""
    a, b = ours.get("round_steps_per_s"), peer.get("round_steps_per_s")
    if not a or not b or len(a) != len(b):
        return []
    return [x / y for x, y in zip(a, b, strict=True)]


def _peer(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs), None
    except ImportError as exc:
        return None, str(exc)


def integrator(scenario="paper_tetrahedron") -> dict:
    """The integrator setting the rows run with: the task's default for its adaptive reference
    (``TaskSpec.substeps``); ``random_<N>`` (the scaling rows) has none and takes 5."""
    from ..envs.task import EnvConfig

    cfg = EnvConfig.make(scenario, action_mode="residual")
    scaling = EnvConfig.make(f"random_{SCALING_N[0]}", action_mode="residual")
    return {"scenario": scenario, "method": cfg.method, "substeps": cfg.substeps,
            "scaling_substeps": scaling.substeps}


def run_all(batch_sizes=BATCH_SIZES, scaling_ns=SCALING_N, repeats=3, quick=False,
            peers=True) -> dict:
    """Measure everything, ours and the peers side by side (peers missing: noted and skipped)."""
    if peers:
        from . import peers as peer_mod  # light: each peer is imported inside its function
    else:
        peer_mod = None
    n_single = 300 if quick else 3000
    ticks0 = cpu_ticks()
    res: dict = {"machine": {"python": platform.python_version(),
                             "cpu": platform.processor() or platform.machine(),
                             "cores": _cores(), "load_start": _load(),
                             "threads": _threads(), "specialised": _specialised()},
                 "versions": versions(), "notes": [], "integrator": integrator()}
    # ours and MPE2 alternating, one timed repeat each per round, so that a slow moment of
    # the shared machine falls on both (each call builds its env and warms it up first)
    ours_rounds, mpe_rounds, why = [], [], None
    for _ in range(repeats):
        ours_rounds.append(parallel_env_step(n_steps=n_single, repeats=1))
        if peer_mod is not None and why is None:
            mpe, why = _peer(peer_mod.mpe2_simple_spread_parallel, n_steps=n_single, repeats=1)
            if mpe is not None:
                mpe_rounds.append(mpe)
    res["single"] = {"ours": median_round(ours_rounds)}
    if peer_mod is not None:
        res["single"]["mpe2"] = median_round(mpe_rounds) if len(mpe_rounds) == repeats else None
        if why:
            res["notes"].append(f"MPE2 skipped: {why}")
    res["batched"] = []
    for b in batch_sizes:
        n_steps = 5 if quick else max(10, min(1000, 400_000 // b))  # >= ~0.1 s a repeat
        # ours (threaded, then on one thread: what VMAS runs on) and VMAS alternating, one timed
        # repeat each per round (each call builds and warms up its env), so that a slow moment
        # of the shared machine falls on both; each reported by its median round
        per_core = _threads() > 1 and b >= _step_parallel_min_batch()
        rounds: dict[str, list] = {"ours": [], "ours_1thread": [], "vmas": []}
        why = None
        for _ in range(repeats):
            rounds["ours"].append(vec_env_step(b, repeats=1, n_steps=n_steps))
            if per_core:
                with _one_thread():  # the thread count is read at every step
                    rounds["ours_1thread"].append(vec_env_step(b, repeats=1, n_steps=n_steps))
            if peer_mod is not None and why is None:
                r, why = _peer(peer_mod.vmas_navigation, num_envs=b, n_steps=n_steps, repeats=1)
                if r is not None:
                    rounds["vmas"].append(r)
        row = {"num_envs": b, "ours": median_round(rounds["ours"])}
        if per_core:
            row["ours_1thread"] = median_round(rounds["ours_1thread"])
        if peer_mod is not None:
            row["vmas"] = median_round(rounds["vmas"]) if len(rounds["vmas"]) == repeats else None
            if why and not any(why in note for note in res["notes"]):
                res["notes"].append(f"vmas skipped: {why}")
            for key, fn, kw in (("jaxmarl", peer_mod.jaxmarl_simple_spread, {"mode": "step"}),
                                ("jaxmarl_scan", peer_mod.jaxmarl_simple_spread,
                                 {"mode": "scan"})):
                r, why = _peer(fn, num_envs=b, n_steps=n_steps, repeats=repeats, **kw)
                row[key] = r
                if why and not any(why in note for note in res["notes"]):
                    res["notes"].append(f"{key} skipped: {why}")
        res["batched"].append(row)
    res["rollouts"] = []
    for b in batch_sizes:
        row = {"num_envs": b, "ours": rollout_steps(b, t_final=1.0 if quick else 30.0,
                                                    repeats=repeats)}
        if peer_mod is not None:
            n_steps = row["ours"]["settings"]["steps"]
            k = row["ours"]["settings"]["rollouts_per_repeat"]  # the same count of rollouts
            r, why = _peer(peer_mod.jaxmarl_simple_spread, num_envs=b, n_steps=k * n_steps,
                           repeats=repeats, mode="scan", scan_length=n_steps)
            row["jaxmarl_scan"] = r
            if why and not any(why in note for note in res["notes"]):
                res["notes"].append(f"jaxmarl_scan skipped: {why}")
        res["rollouts"].append(row)
    if quick:  # random_10000 alone takes seconds to build
        scaling_ns = [n for n in scaling_ns if n <= 1000]
    res["scaling"] = scaling(scaling_ns, repeats=repeats, quick=quick)
    res["machine"]["load_end"] = _load()
    res["machine"]["cpu_steal_pct"] = (None if (st := steal_percent(ticks0, cpu_ticks())) is None
                                       else round(st, 1))
    return res


def cpu_ticks(path="/proc/stat") -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from Linux's ``/proc/stat``; None elsewhere. Steal is
    the time a virtual machine's CPUs were ready but the host ran something else."""
    try:
        with open(path) as fh:
            fields = fh.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    ticks = [int(x) for x in fields[1:]]
    # guest time is already counted in user (and guest_nice in nice): not added twice
    return ticks[7], sum(ticks[:8])


def steal_percent(start, end) -> float | None:
    """Per cent of the CPU time between two :func:`cpu_ticks` readings that was stolen."""
    if start is None or end is None or end[1] <= start[1]:
        return None
    return 100.0 * (end[0] - start[0]) / (end[1] - start[1])


def _load() -> str:
    import os

    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


def _cores():
    import os

    return os.cpu_count()


def _specialised() -> bool:
    """Whether batches of >= 256 episodes run the kernels of :mod:`formation_env.compiled.specialise`
    (``FORMATION_ENV_SPECIALISE``)."""
    from ..compiled import specialise

    return specialise.enabled()


def _threads():
    from ..compiled import threads

    return threads.n_threads()


def _step_parallel_min_batch() -> int:
    from ..compiled import threads

    return threads.STEP_PARALLEL_MIN_BATCH


def _one_thread():
    """``FORMATION_ENV_THREADS=1`` inside a ``with`` block (restored after it)."""
    import os
    from unittest import mock

    from ..compiled import threads

    return mock.patch.dict(os.environ, {threads.THREADS_VAR: "1"})


def _fmt(x):
    return "—" if x is None else f"{x:,.0f}"


def format_tables(res: dict) -> str:
    """Markdown tables of :func:`run_all`'s results, with the ratios against the peers."""
    lines = [f"machine: {res['machine']}", f"versions: {res.get('versions', {})}", ""]
    s = res["single"]
    ours, mpe = s["ours"], s.get("mpe2")
    it = res.get("integrator") or {"scenario": "paper_tetrahedron", "method": "?",
                                    "substeps": "?", "scaling_substeps": "?"}  # not recorded
    lines += [f"integrator: {it['scenario']} {it['method'].upper()} x{it['substeps']} (its "
              f"default), random_<N> x{it['scaling_substeps']}", ""]
    lines += ["| single env, one `step` | steps/s (wall) | steps/s (CPU) |", "|---|---:|---:|",
              f"| formation_env ParallelEnv, {it['scenario']} ({it['method'].upper()}, "
              f"{it['substeps']} substeps, controller inside) | {_fmt(ours['steps_per_s'])} | "
              f"{_fmt(ours['cpu_steps_per_s'])} |"]
    if mpe:
        env_name = mpe.get("settings", {}).get("env", "simple_spread").split(".")[0]
        lines.append(f"| MPE2 {env_name} N=4, parallel, continuous | "
                     f"{_fmt(mpe['steps_per_s'])} | {_fmt(mpe.get('cpu_steps_per_s'))} |")
        r_wall = ours["steps_per_s"] / mpe["steps_per_s"]
        r_cpu = ours["cpu_steps_per_s"] / mpe["cpu_steps_per_s"] if mpe.get("cpu_steps_per_s") \
            else float("nan")
        line = f"\nformation_env / MPE2: {r_wall:.1f}x (wall), {r_cpu:.1f}x (CPU)"
        rounds = _round_ratios(ours, mpe)
        if rounds:
            line += (f"; round by round (the two alternating): median "
                     f"{statistics.median(rounds):.1f}x, {min(rounds):.1f}x to {max(rounds):.1f}x")
        lines.append(line)
    lines += ["", "| num_envs | formation_env | VMAS navigation | JaxMARL jit(vmap(step)) | "
              "JaxMARL lax.scan | ours / best peer |", "|---:|---:|---:|---:|---:|---:|"]
    for row in res["batched"]:
        peers = [row.get(k) for k in ("vmas", "jaxmarl", "jaxmarl_scan")]
        best = max((p["steps_per_s"] for p in peers if p), default=None)
        ratio = f"{row['ours']['steps_per_s'] / best:.2f}x" if best else "—"
        cells = " | ".join(_fmt(p["steps_per_s"]) if p else "—" for p in peers)
        lines.append(f"| {row['num_envs']} | {_fmt(row['ours']['steps_per_s'])} | {cells} | "
                     f"{ratio} |")
    lines += ["", "(env-steps/s, wall clock)"]
    vs_vmas = [(row["num_envs"], _round_ratios(row["ours"], row["vmas"]))
               for row in res["batched"] if row.get("vmas")]
    if any(r for _, r in vs_vmas):
        lines += ["", "ours / VMAS round by round (the two alternating): " + "; ".join(
            f"B = {b}: median {statistics.median(r):.2f}x, {min(r):.2f}x to {max(r):.2f}x"
            for b, r in vs_vmas if r)]
    per_core = [row for row in res["batched"] if row.get("ours_1thread") and row.get("vmas")]
    if per_core:
        lines += ["", "| num_envs | formation_env, 1 thread | VMAS navigation (1 thread) | "
                  "ours (1 thread) / VMAS |", "|---:|---:|---:|---:|"]
        for row in per_core:
            one, vm = row["ours_1thread"]["steps_per_s"], row["vmas"]["steps_per_s"]
            lines.append(f"| {row['num_envs']} | {_fmt(one)} | {_fmt(vm)} | {one / vm:.2f}x |")
        lines += ["", f"(per core: the batched rows above use {res['machine']['threads']} "
                  f"threads from {_step_parallel_min_batch()} formations; VMAS runs on one)"]
    if res.get("rollouts"):
        lines += ["", "| num_envs | whole rollouts: formation_env evaluation.rollout (adaptive "
                  "controller compiled) | JaxMARL lax.scan (simple_spread) | ours / JaxMARL |",
                  "|---:|---:|---:|---:|"]
        for row in res["rollouts"]:
            j = row.get("jaxmarl_scan")
            ratio = f"{row['ours']['steps_per_s'] / j['steps_per_s']:.2f}x" if j else "—"
            lines.append(f"| {row['num_envs']} | {_fmt(row['ours']['steps_per_s'])} | "
                         f"{_fmt(j['steps_per_s']) if j else '—'} | {ratio} |")
        lines += ["", f"(env-steps/s over {res['rollouts'][0]['ours']['settings']['steps']}-step "
                  "episodes, wall clock; a timed repeat runs max(1, 64 // num_envs) rollouts on "
                  "both sides)"]
    lines += ["", "| N agents | us per ParallelEnv.step (zero residual, no reset) | "
              "ms per reset() | ms per reset(seed) | peak traced memory (MB) |",
              "|---:|---:|---:|---:|---:|"]
    sc = res["scaling"]

    def cell(x, scale, fmt):
        return "—" if x is None else f"{x * scale:{fmt}}"

    for r in sc:
        lines.append(f"| {r['n_agents']} | {r['median_s_per_call'] * 1e6:,.0f} | "
                     f"{cell(r.get('reset_s'), 1e3, ',.1f')} | "
                     f"{cell(r.get('reset_seeded_s'), 1e3, ',.1f')} | "
                     f"{cell(r.get('peak_traced_mb'), 1, ',.1f')} |")
    for lo, hi in ((10, 100), (100, 1000), (1000, 10000)):
        ratio = scaling_ratio(sc, lo, hi)
        if ratio is not None:
            line = f"\nt({hi})/t({lo}) = {ratio['of_medians']:.2f}"
            if "round_median" in ratio:
                line += (f" (round by round: median {ratio['round_median']:.2f}, "
                         f"{ratio['round_min']:.2f} to {ratio['round_max']:.2f})")
            lines.append(line)
    for r in sc:
        if r.get("episodes_ended"):
            lines.append(f"\nnote: N={r['n_agents']}: {r['episodes_ended']} episode(s) ended "
                         "early during the timed steps (reset outside the timing)")
    for note in res["notes"]:
        lines.append(f"\nnote: {note}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python benchmarks/throughput.py``: every argument is checked before the first timing."""
    import argparse

    from .._cli_common import BENCH_MAX_REPEATS, bench_repeats, path_arg, unwritable

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="few steps, for a smoke run")
    p.add_argument("--repeats", type=bench_repeats, default=3,
                   help=f"timed repeats, 1 to {BENCH_MAX_REPEATS} (median reported; default: "
                        "%(default)s)")
    p.add_argument("--no-peers", action="store_true", help="measure formation_env only")
    p.add_argument("--json", type=path_arg, help="also write the raw results to this file")
    args = p.parse_args(argv)
    if args.json is not None and (why := unwritable(args.json)):
        p.error(f"argument --json: {why}")
    try:
        res = run_all(repeats=args.repeats, quick=args.quick, peers=not args.no_peers)
    except ImportError as exc:  # an optional piece missing: one line naming the extra
        print(f"formation-env benchmark: {exc}", file=sys.stderr)
        return 1
    print(format_tables(res))
    if args.json:
        try:
            with open(args.json, "w") as fh:
                json.dump(res, fh, indent=2, default=str)
        except OSError as exc:  # e.g. a path the check could not foresee (/proc, a full disk)
            print(f"formation-env benchmark: error: argument --json: cannot write "
                  f"{args.json}: {exc.strerror or exc} (the tables above are the results)",
                  file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
