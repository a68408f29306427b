"""The compiled control period of a large batch: generic kernels against the specialised ones.

    python benchmarks/kernels.py [--batch 8192] [--task paper_tetrahedron] [--rounds 9]

For each integrator setting (RK4 x5, the default, and rk5 x2): one ``FormationVectorEnv`` of
``--batch`` episodes (residual mode, a few zero-action steps first), then its control period
called directly, one thread, on copies of the same batch's arrays, the generic
``compiled.period.control_period`` and the one of ``compiled.specialise`` alternating, in one process;
medians over ``--rounds`` rounds, each the fastest of 3 calls. The outputs of the two are
compared bit for bit. Then the whole env step (``FormationVectorEnv.step``, the thread pool of
``FORMATION_ENV_THREADS``) with ``FORMATION_ENV_SPECIALISE`` on and off, alternating. The first
run on a machine compiles the specialised module (about 25 s per setting), outside the timings.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from unittest import mock

import numpy as np

SETTINGS = (("rk4", 5), ("rk5", 2))


def _period_args(task, b, u):
    nb, n = b.q.shape[:2]
    nv, nr, cy, sy = task.kernel_inputs(b, None)
    obs, err, stats = task.summary_arrays(nb)
    state = (b.q.copy(), b.p.copy(), b.theta.copy(), b.acc.copy())
    outs = (np.empty((nb, n, 3)), np.empty((nb, n, 3)), np.empty((nb, n)))
    judged = (np.empty(nb, np.int64), np.empty(nb, bool), np.empty(nb, bool), np.empty((nb, n)))
    args = (*state, u, b.m, b.c, cy, sy, *outs, b.u_lag, nv, nr, obs, err, stats, b.steps.copy(),
            *judged)
    return args, (*state, *outs, obs, err, stats, args[18], *judged)


def _same(x, y) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    if x.dtype.kind != "f":
        return np.array_equal(x, y)
    nan = np.isnan(x)
    return bool(np.array_equal(nan, np.isnan(y))
                and np.array_equal(x[~nan].view(f"i{x.itemsize}"), y[~nan].view(f"i{y.itemsize}")))


def period(batch: int, task_name: str, method: str, substeps: int, rounds: int) -> dict:
    from formation_env import compiled
    from formation_env.compiled import specialise
    from formation_env.envs.vector import FormationVectorEnv

    env = FormationVectorEnv(batch, task_name, action_mode="residual", method=method,
                             substeps=substeps)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)
    for _ in range(3):
        env.step(zero)
    task, b = env.task, env.episodes.batch
    plan = task.period.kernel.plan
    spec = specialise.load(specialise.structure(
        plan, noiseless=task.period.kernel.noiseless)).control_period
    u = np.ascontiguousarray(task.action_to_force(np.zeros((batch, task.n_agents, 3)), b))
    fns = {"generic": compiled.control_period, "specialised": spec}
    outs = {}
    for k, fn in fns.items():  # compiles (outside the timings), and the outputs to compare
        args, out = _period_args(task, b, u)
        fn(*args, *plan)
        outs[k] = out
    same = all(_same(x, y) for x, y in zip(outs["generic"], outs["specialised"], strict=True))
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(rounds):
        for k in (list(fns) if r % 2 == 0 else list(fns)[::-1]):
            best = np.inf
            for _ in range(3):
                args, _ = _period_args(task, b, u)
                t0 = time.perf_counter()
                fns[k](*args, *plan)
                best = min(best, time.perf_counter() - t0)
            times[k].append(best)
    med = {k: float(np.median(v)) for k, v in times.items()}
    rhs = substeps * (4 if method == "rk4" else 6)
    return {"method": method, "substeps": substeps, "generic_ms": med["generic"] * 1e3,
            "specialised_ms": med["specialised"] * 1e3,
            "ratio": med["specialised"] / med["generic"],
            "ns_per_rhs_episode": {k: v * 1e9 / (batch * rhs) for k, v in med.items()},
            "bit_equal": same}


def env_step(batch: int, task_name: str, rounds: int) -> dict:
    from formation_env.compiled import specialise
    from formation_env.envs.vector import FormationVectorEnv

    env = FormationVectorEnv(batch, task_name, action_mode="residual")
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)
    n = max(5, 50_000 // batch)
    times: dict[str, list[float]] = {"1": [], "0": []}
    with mock.patch.dict(os.environ):  # the switch is restored afterwards
        for on in times:  # warm-up both (compilation)
            os.environ[specialise.ENV_VAR] = on
            env.step(zero)
        for r in range(rounds):
            for on in (("1", "0") if r % 2 == 0 else ("0", "1")):
                os.environ[specialise.ENV_VAR] = on
                t0 = time.perf_counter()
                for _ in range(n):
                    env.step(zero)
                times[on].append((time.perf_counter() - t0) / n)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"generic_steps_per_s": batch / med["0"], "specialised_steps_per_s": batch / med["1"],
            "ratio": med["0"] / med["1"]}


def main(argv=None) -> int:
    from formation_env import compiled
    from formation_env.task_registry import TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8192, help="episodes, >= 256 (default 8192)")
    p.add_argument("--task", default="paper_tetrahedron", help="a registered task")
    p.add_argument("--rounds", type=int, default=9, help="timed rounds, >= 1 (default 9)")
    args = p.parse_args(argv)
    if args.batch < 256:
        p.error(f"argument --batch: must be >= 256 (the specialised kernels' batches), got "
                f"{args.batch}")
    if args.rounds < 1:
        p.error(f"argument --rounds: must be >= 1, got {args.rounds}")
    if args.task not in TASKS:
        p.error(f"argument --task: one of {', '.join(TASKS)}, got {args.task!r}")
    if not compiled.available():
        print("benchmarks/kernels.py: numba is not installed", file=sys.stderr)
        return 1
    print(f"# B = {args.batch}, {args.task}, control period alone, one thread, "
          f"{args.rounds} rounds; load {os.getloadavg()[0]:.2f}")
    print("| method | generic ms | specialised ms | ratio | period ns per episode and RHS "
          "(generic, specialised) | bit for bit |")
    print("|---|---:|---:|---:|---|---|")
    for method, substeps in SETTINGS:
        r = period(args.batch, args.task, method, substeps, args.rounds)
        ns = r["ns_per_rhs_episode"]
        print(f"| {method} x{substeps} | {r['generic_ms']:.2f} | {r['specialised_ms']:.2f} | "
              f"{r['ratio']:.3f} | {ns['generic']:.1f}, {ns['specialised']:.1f} | "
              f"{'yes' if r['bit_equal'] else 'NO'} |")
    r = env_step(args.batch, args.task, args.rounds)
    print(f"\nFormationVectorEnv.step ({compiled.n_threads()} threads): generic "
          f"{r['generic_steps_per_s']:,.0f} env-steps/s, specialised "
          f"{r['specialised_steps_per_s']:,.0f}: {r['ratio']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
