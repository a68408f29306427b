"""Accuracy and cost of the env's integrator settings against the continuous-time closed loop.

    python benchmarks/accuracy.py [--tasks ...] [--references ...] [--json out.json]

For every registered task, reference controller and integrator setting (``method`` x
``substeps`` at the control period ``dt``), the env runs in ``action_mode="residual"`` with a
zero residual for 30 s (600 steps), which is the reference closed loop evaluated inside every
integrator stage. Its positions at the control instants are compared with
:func:`formation_env.core.simulate` of the same scenario, controller, damping and ``u_sat`` at
``dt = 5e-5`` s (RK4), sampled every control period. The error is the largest Euclidean distance
``|q_env - q_ref|`` of one agent at one control instant (m).

The comparison needs the env to integrate the nominal plant from the scenario's initial
condition: every task runs with ``init="fixed"`` (the env then starts from the scenario's
``q0``/``p0``), ``mass_range=None`` and ``damping_range=None`` (no per-episode randomisation),
the env's default damping (``damping=None`` means ``"quadratic"`` for a task), and the task's own
``u_sat`` (also given to ``simulate``). ``obs_noise`` is left as the task sets it: it perturbs the
observations only, never the state (and the stepping here draws no noise).

Throughput is timed on :class:`~formation_env.envs.task.FormationTask` with zero actions (one
``transition`` = one env-step, observations and rewards included), for a batch of 1 and of
``--batch`` (1024), median of ``--repeats`` (3) after a warm-up. RHS evaluations/s =
env-steps/s x substeps x stages (4 for rk4, 6 for rk5, 1 for euler); one RHS evaluation is the closed-loop
right-hand side of one whole formation. ``--threads`` (default 1) sets ``FORMATION_ENV_THREADS``
for the large batch, so the numbers are per core.

The episode is stepped for the whole horizon even after the env flags a termination (a
collision; ``transition`` keeps integrating), and such a row also gives the error up to that
instant, which is what an env episode sees. A state that stops being finite is reported as
diverged. Two checks back the numbers: the reference against ``simulate`` at twice its step, and
the env against ``simulate`` at the env's own step h = dt / substeps (identical to rounding, so the
errors are the discretisation alone).

The recommendation is the setting with the fewest RHS evaluations per env-step (ties: the faster
at the large batch) whose error is <= ``--tol`` (1e-4 m) on every task and reference run over the
whole horizon; it is also given for two weaker criteria: errors only up to the env's first
termination, and only the tasks without ``u_sat`` (whose closed-loop right-hand side is smooth).
Nothing is changed: the env default stays whatever ``EnvConfig`` says.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

STAGES = {"rk4": 4, "euler": 1, "rk5": 6}
REFERENCES = ("adaptive", "ida-pbc", "gradient")
METHODS = ("rk4", "euler", "rk5")
SUBSTEPS = (1, 2, 3, 5, 10)


def env_config(task_name: str, reference: str, method: str, substeps: int, dt: float):
    """The env options of one comparison run (randomisation off, fixed start, residual mode,
    the reference evaluated on the true state inside every stage: a task whose residual base acts
    on the agents' measurements, ``digital_tetrahedron``, is the sampled loop, not the
    continuous-time one, so its plant is integrated here under the privileged base)."""
    from formation_env.envs.task import EnvConfig

    return EnvConfig.make(task_name, action_mode="residual", reference=reference, method=method,
                          substeps=substeps, dt=dt, init="fixed", mass_range=None,
                          damping_range=None, reference_input="true")


def controller_kwargs(task_name: str, reference: str, dt: float) -> dict:
    """The env options the env passes to its reference controller (adaptive: ``gamma``)."""
    from formation_env.core.controllers import CONTROLLERS

    cfg = env_config(task_name, reference, "rk4", 1, dt)
    return {k: getattr(cfg, k) for k in CONTROLLERS[reference].env_options}


def reference_run(task_name: str, reference: str, t_final: float, dt: float, ref_dt: float):
    """``simulate`` of the env's scenario (default damping) at ``ref_dt``, sampled every ``dt``."""
    from formation_env.core import simulate
    from formation_env.task_registry import get_task

    cfg = env_config(task_name, reference, "rk4", 1, dt)
    scenario = get_task(task_name).make_scenario(damping=cfg.damping or "quadratic")
    traj = simulate(scenario, reference, t_final=t_final, dt=ref_dt, method="rk4",
                    record_dt=dt, u_sat=cfg.u_sat, **controller_kwargs(task_name, reference, dt))
    return scenario, traj


def env_run(task_name: str, reference: str, method: str, substeps: int, dt: float,
            n_steps: int, scenario):
    """Positions (n_steps + 1, N, 3) of a zero-residual episode, and its first termination.

    The episode is stepped for all ``n_steps`` periods even after the env flags a termination
    (``transition`` keeps integrating; only a non-finite state is rolled back), so the error is
    measured over the whole horizon; the first termination is returned as ``(step, reason)`` or
    ``None``.
    """
    from formation_env.envs.task import FormationTask

    task = FormationTask(env_config(task_name, reference, method, substeps, dt))
    # the comparison is only meaningful if the env integrates exactly the scenario's plant
    a, b_ = task.scenario.agents, scenario.agents
    assert a.damping == b_.damping == "quadratic", (a.damping, b_.damping)
    assert np.array_equal(a.m, b_.m) and np.array_equal(a.c, b_.c)
    b = task.sample(np.random.default_rng(0), 1)
    assert np.array_equal(b.q[0], scenario.q0) and np.array_equal(b.p[0], scenario.p0)
    assert np.array_equal(b.m[0], scenario.agents.m) and np.array_equal(b.c[0], scenario.agents.c)
    return _positions(task, b, n_steps)


def _positions(task, b, n_steps: int):
    """Step the one-episode batch ``b`` with zero actions for ``n_steps`` periods: its positions
    (n_steps + 1, N, 3), its first termination ``(step, reason)`` or ``None``, and whether its
    state stopped being finite."""
    from formation_env.envs.task import REASONS

    zero = np.zeros((1, task.n_agents, 3))
    q = [b.q[0].copy()]
    first = None
    diverged = False
    for k in range(1, n_steps + 1):
        tr = task.transition(b, zero)
        q.append(b.q[0].copy())
        if tr.terminated[0]:
            reason = REASONS[int(tr.reason[0])]
            first = first or (k, reason)
            diverged = diverged or reason == "non_finite"
    return np.array(q), first, diverged


def random_start_config(task_name: str, reference: str, method: str, substeps: int, dt: float):
    """The env options of a random-start run: the task's own start distribution and per-episode
    parameters (``init``, ``mass_range``, ``damping_range``), the privileged base."""
    from formation_env.envs.task import EnvConfig

    return EnvConfig.make(task_name, action_mode="residual", reference=reference, method=method,
                          substeps=substeps, dt=dt, reference_input="true")


def random_start_reference(task_name: str, reference: str, seed: int, t_final: float, dt: float,
                           ref_dt: float, ref_method: str = "rk4"):
    """One episode of the task's own distribution (``FormationTask.sample`` from
    ``default_rng(seed)``: its start, masses and damping coefficients) and ``simulate`` of it:
    the plant with the episode's masses and damping, the controller with the nominal ones (as
    the env's reference has), at ``ref_dt``. Returns ``(batch, trajectory)``."""
    import dataclasses

    from formation_env.core import simulate
    from formation_env.core.controllers import make_controller
    from formation_env.envs.task import FormationTask

    task = FormationTask(random_start_config(task_name, reference, "rk4", 1, dt))
    b = task.sample(np.random.default_rng(seed), 1)
    nominal = task.scenario
    plant = dataclasses.replace(
        nominal, agents=dataclasses.replace(nominal.agents, m=b.m[0].copy(), c=b.c[0].copy()))
    ctrl = make_controller(reference, nominal.formation, nominal.agents,
                           **controller_kwargs(task_name, reference, dt))
    traj = simulate(plant, ctrl, t_final=t_final, dt=ref_dt, method=ref_method, record_dt=dt,
                    q0=b.q[0], p0=b.p[0], u_sat=task.config.u_sat)
    return b, traj


def random_start_run(task_name: str, reference: str, method: str, substeps: int, dt: float,
                     n_steps: int, seed: int):
    """Positions (n_steps + 1, N, 3) of the zero-residual episode of
    :func:`random_start_reference` (the same sample), and whether it diverged."""
    from formation_env.envs.task import FormationTask

    task = FormationTask(random_start_config(task_name, reference, method, substeps, dt))
    q, _, diverged = _positions(task, task.sample(np.random.default_rng(seed), 1), n_steps)
    return q, diverged


def steps_per_s(task_name: str, reference: str, method: str, substeps: int, dt: float,
                batch: int, target_s: float, repeats: int) -> float:
    """Median env-steps/s of ``FormationTask.transition`` with zero actions; each repeat runs
    as many steps (>= 5) as take about ``target_s`` seconds, calibrated on the warm-up."""
    from formation_env.envs.task import FormationTask

    task = FormationTask(env_config(task_name, reference, method, substeps, dt))
    b = task.sample(np.random.default_rng(0), batch)
    zero = np.zeros((batch, task.n_agents, 3))
    task.transition(b, zero)  # warm-up (compiled kernels, caches)
    t0 = time.perf_counter()
    for _ in range(5):
        task.transition(b, zero)
    n_steps = max(5, int(target_s / max((time.perf_counter() - t0) / 5, 1e-9)))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_steps):
            task.transition(b, zero)
        times.append(time.perf_counter() - t0)
    return batch * n_steps / statistics.median(times)


def _fmt_err(x: float) -> str:
    return "diverged" if not np.isfinite(x) else f"{x:.2e}"


def _fmt_rate(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}"


def main(argv=None) -> int:
    from formation_env.core import simulate
    from formation_env.task_registry import tasks

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=list(tasks()), metavar="TASK",
                    help="tasks (default: every registered task)")
    ap.add_argument("--references", nargs="+", default=list(REFERENCES), choices=REFERENCES)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--substeps", nargs="+", type=int, default=list(SUBSTEPS))
    ap.add_argument("--dt", type=float, default=0.05, help="control period, s (%(default)s)")
    ap.add_argument("--t-final", type=float, default=30.0, help="horizon, s (%(default)s)")
    ap.add_argument("--ref-dt", type=float, default=5e-5,
                    help="RK4 step of the reference simulate, s (%(default)s)")
    ap.add_argument("--tol", type=float, default=1e-4,
                    help="admissible max position error, m (%(default)s)")
    ap.add_argument("--batch", type=int, default=1024, help="large batch size (%(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (median; %(default)s)")
    ap.add_argument("--repeat-s", type=float, default=0.05,
                    help="target seconds per timed repeat (%(default)s)")
    ap.add_argument("--threads", type=int, default=1,
                    help="FORMATION_ENV_THREADS for the large batch (%(default)s)")
    ap.add_argument("--no-timing", action="store_true", help="accuracy only")
    ap.add_argument("--no-ref-check", action="store_true",
                    help="skip the checks: reference at 2 x ref-dt, env vs simulate at equal h")
    ap.add_argument("--identity-substeps", type=int, default=5,
                    help="substeps of the env-vs-simulate identity check (%(default)s)")
    ap.add_argument("--random-starts", type=int, default=0, metavar="K",
                    help="also K episodes of each task's own distribution (seeds 0..K-1: its "
                         "random start, masses and damping; the plant with the episode's "
                         "parameters, the controller with the nominal ones); a row's error is "
                         "then the worst of the fixed start and these (%(default)s)")
    ap.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    args = ap.parse_args(argv)
    if args.threads < 1 or args.repeats < 1:
        ap.error("--threads and --repeats must be >= 1")
    if args.random_starts < 0:
        ap.error(f"--random-starts must be >= 0, got {args.random_starts}")
    os.environ["FORMATION_ENV_THREADS"] = str(args.threads)

    n_steps = int(round(args.t_final / args.dt))
    settings = [(m, s) for m in args.methods for s in sorted(args.substeps)]
    wall0 = time.perf_counter()
    print(f"# Env integrator accuracy vs simulate(dt={args.ref_dt:g}, rk4), {args.t_final:g} s "
          f"= {n_steps} control periods of {args.dt:g} s")
    print("# env options per run: action_mode='residual' (zero residual), init='fixed' "
          "(start = scenario q0/p0),")
    print("#   mass_range=None, damping_range=None (per-episode randomisation OFF), "
          "damping=None -> 'quadratic',")
    print("#   u_sat as the task sets it (hard_tetrahedron: 50 N, also passed to simulate); "
          "obs_noise left as set (observations only).")
    print("# Adaptive uses the default gamma = 1, theta0 = 0 in both. Adaptive with 'paper' "
          "damping (chaotic) is not run: the env default is quadratic.")
    print(f"# error = max over instants and agents of |q_env - q_ref| (Euclidean, m); "
          f"timing: FormationTask.transition, zero actions, median of {args.repeats}, "
          f"FORMATION_ENV_THREADS={args.threads}; load average at start "
          f"{os.getloadavg()[0]:.2f}")
    sys.stdout.flush()

    rows, ref_checks, identity = [], [], []
    for task_name in args.tasks:
        for ref in args.references:
            t0 = time.perf_counter()
            try:
                scenario, traj = reference_run(task_name, ref, args.t_final, args.dt, args.ref_dt)
            except Exception as exc:  # a reference that diverges has no error to compare with
                print(f"# {task_name}/{ref}: reference failed: {exc}")
                continue
            q_ref = traj.q
            u_sat = env_config(task_name, ref, "rk4", 1, args.dt).u_sat
            if not args.no_ref_check:
                _, coarse = reference_run(task_name, ref, args.t_final, args.dt, 2 * args.ref_dt)
                d = float(np.linalg.norm(coarse.q - q_ref, axis=-1).max())
                ref_checks.append({"task": task_name, "reference": ref, "diff_2h": d})
                # the env integrates exactly simulate's scheme at h = dt / substeps
                for method in args.methods:
                    sub = args.identity_substeps
                    same = simulate(scenario, ref, t_final=args.t_final, dt=args.dt / sub,
                                    method=method, record_dt=args.dt, u_sat=u_sat,
                                    **controller_kwargs(task_name, ref, args.dt))
                    q_env, _, _ = env_run(task_name, ref, method, sub, args.dt, n_steps, scenario)
                    identity.append({"task": task_name, "reference": ref, "method": method,
                                     "substeps": sub,
                                     "max_diff_m": float(np.abs(same.q - q_env).max())})
            randoms = []  # (seed, q_ref) of the random starts
            for seed in range(args.random_starts):
                try:
                    b, rtraj = random_start_reference(task_name, ref, seed, args.t_final, args.dt,
                                                      args.ref_dt)
                except Exception as exc:
                    print(f"# {task_name}/{ref}: random start {seed}: reference failed: {exc}")
                    continue
                randoms.append((seed, rtraj.q))
                if not args.no_ref_check and seed == 0:  # the same plant and controller
                    for method in args.methods:
                        sub = args.identity_substeps
                        _, same = random_start_reference(task_name, ref, seed, args.t_final,
                                                         args.dt, args.dt / sub, method)
                        q_env, _ = random_start_run(task_name, ref, method, sub, args.dt,
                                                    n_steps, seed)
                        identity.append({"task": task_name, "reference": ref, "method": method,
                                         "substeps": sub, "random_start": seed,
                                         "max_diff_m": float(np.abs(same.q - q_env).max())})
            for method, sub in settings:
                q_env, first, diverged = env_run(task_name, ref, method, sub, args.dt, n_steps,
                                                 scenario)
                assert q_env.shape == q_ref.shape, (q_env.shape, q_ref.shape)
                e_t = np.linalg.norm(q_env - q_ref, axis=-1).max(axis=-1)  # (T,)
                err = float("inf") if diverged else float(e_t.max())
                err_random = None
                for seed, rq in randoms:
                    q_r, div_r = random_start_run(task_name, ref, method, sub, args.dt, n_steps,
                                                  seed)
                    e_r = float("inf") if div_r else \
                        float(np.linalg.norm(q_r - rq, axis=-1).max())
                    err_random = e_r if err_random is None else max(err_random, e_r)
                end_k = first[0] if first else n_steps
                err_end = float("inf") if first and first[1] == "non_finite" else \
                    float(e_t[:end_k + 1].max())
                row = {"task": task_name, "reference": ref, "method": method, "substeps": sub,
                       "rhs_per_step": sub * STAGES[method], "u_sat": u_sat,
                       "max_err_m": err if err_random is None else max(err, err_random),
                       "max_err_fixed_m": err, "max_err_random_m": err_random,
                       "random_starts": len(randoms),
                       "first_end": None if first is None else
                       {"t_s": first[0] * args.dt, "reason": first[1]},
                       # the random starts count whole (their terminations are not tracked)
                       "max_err_until_end_m": err_end if err_random is None else
                       max(err_end, err_random),
                       "steps_per_s_b1": None, "steps_per_s_batch": None}
                if not args.no_timing:
                    row["steps_per_s_b1"] = steps_per_s(task_name, ref, method, sub, args.dt, 1,
                                                        args.repeat_s, args.repeats)
                    row["steps_per_s_batch"] = steps_per_s(task_name, ref, method, sub, args.dt,
                                                           args.batch, args.repeat_s,
                                                           args.repeats)
                rows.append(row)
            print(f"# done {task_name}/{ref} ({time.perf_counter() - t0:.1f} s)", flush=True)

    print()
    print(f"| task | reference | method | substeps | max error (m) | env-steps/s B=1 | "
          f"env-steps/s B={args.batch} | RHS evals/s B=1 | RHS evals/s B={args.batch} |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        k = r["rhs_per_step"]
        b1, bb = r["steps_per_s_b1"], r["steps_per_s_batch"]
        note = ""
        if r["first_end"] is not None:
            fe = r["first_end"]
            note = f" ({fe['reason']} at {fe['t_s']:.2f} s"
            note += ")" if fe["reason"] == "non_finite" else \
                f"; {_fmt_err(r['max_err_until_end_m'])} until then)"
        if r["random_starts"]:
            note += (f" [fixed start {_fmt_err(r['max_err_fixed_m'])}, {r['random_starts']} "
                     f"random starts {_fmt_err(r['max_err_random_m'])}]")
        print(f"| {r['task']} | {r['reference']} | {r['method']} | {r['substeps']} | "
              f"{_fmt_err(r['max_err_m'])}{note} | {_fmt_rate(b1)} | {_fmt_rate(bb)} | "
              f"{_fmt_rate(None if b1 is None else b1 * k)} | "
              f"{_fmt_rate(None if bb is None else bb * k)} |")

    # per setting: the worst error over every task and reference, and the median rates
    print()
    print(f"| method | substeps | RHS evals/env-step | worst error 30 s (m) | worst run | "
          f"runs <= {args.tol:g} m | worst until env end (m) | worst w/o u_sat (m) | "
          f"median env-steps/s B=1 | median env-steps/s B={args.batch} | "
          f"median RHS evals/s B={args.batch} |")
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    summary = []
    for method, sub in settings:
        rs = [r for r in rows if r["method"] == method and r["substeps"] == sub]
        if not rs:
            continue
        worst = max(rs, key=lambda r: r["max_err_m"])
        smooth = [r["max_err_m"] for r in rs if r["u_sat"] is None]
        b1 = [r["steps_per_s_b1"] for r in rs if r["steps_per_s_b1"] is not None]
        bb = [r["steps_per_s_batch"] for r in rs if r["steps_per_s_batch"] is not None]
        s = {"method": method, "substeps": sub, "rhs_per_step": sub * STAGES[method],
             "worst_err_m": worst["max_err_m"],
             "worst_run": f"{worst['task']}/{worst['reference']}",
             "n_ok": sum(r["max_err_m"] <= args.tol for r in rs), "n": len(rs),
             "worst_until_end_m": max(r["max_err_until_end_m"] for r in rs),
             "worst_no_usat_m": max(smooth) if smooth else None,
             "median_b1": statistics.median(b1) if b1 else None,
             "median_batch": statistics.median(bb) if bb else None}
        summary.append(s)
        rb = None if s["median_batch"] is None else s["median_batch"] * s["rhs_per_step"]
        ws = "-" if s["worst_no_usat_m"] is None else _fmt_err(s["worst_no_usat_m"])
        print(f"| {method} | {sub} | {s['rhs_per_step']} | {_fmt_err(s['worst_err_m'])} | "
              f"{s['worst_run']} | {s['n_ok']}/{s['n']} | "
              f"{_fmt_err(s['worst_until_end_m'])} | {ws} | {_fmt_rate(s['median_b1'])} | "
              f"{_fmt_rate(s['median_batch'])} | {_fmt_rate(rb)} |")

    print()
    if ref_checks:
        worst = max(ref_checks, key=lambda r: r["diff_2h"])
        print(f"# reference self-check: max |q(dt={2 * args.ref_dt:g}) - q(dt={args.ref_dt:g})| "
              f"over all runs = {worst['diff_2h']:.2e} m ({worst['task']}/{worst['reference']})")
    if identity:
        worst = max(identity, key=lambda r: r["max_diff_m"])
        print(f"# identity check: env {'/'.join(args.methods)} x{args.identity_substeps} vs "
              f"simulate at the same h = dt/{args.identity_substeps}: max |dq| = "
              f"{worst['max_diff_m']:.1e} m over all runs (so the errors above are the "
              f"discretisation alone)")

    def cheapest(key):
        ok = [s for s in summary if s[key] is not None and s[key] <= args.tol]
        return min(ok, key=lambda s: (s["rhs_per_step"], -(s["median_batch"] or 0.0)),
                   default=None)

    criteria = {
        "all": ("worst_err_m", "every task and reference, whole horizon (the criterion)"),
        "until_end": ("worst_until_end_m", "every task and reference, up to the env's first "
                      "termination (what an episode sees)"),
        "no_usat": ("worst_no_usat_m", "tasks without u_sat (smooth right-hand side), whole "
                    "horizon"),
    }
    recommended = {}
    for name, (key, text) in criteria.items():
        best = cheapest(key)
        recommended[name] = best
        if all(s[key] is None for s in summary):
            print(f"Cheapest setting with error <= {args.tol:g} m on {text}: no such runs")
        elif best is None:
            print(f"Cheapest setting with error <= {args.tol:g} m on {text}: none of the "
                  f"settings run")
        else:
            print(f"Cheapest setting with error <= {args.tol:g} m on {text}: "
                  f"method={best['method']!r}, substeps={best['substeps']} "
                  f"({best['rhs_per_step']} RHS evaluations/env-step, worst "
                  f"{best[key]:.2e} m)")
    wall = time.perf_counter() - wall0
    print(f"# wall time {wall:.1f} s; load average at end {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": rows, "summary": summary,
                       "reference_checks": ref_checks, "identity_checks": identity,
                       "recommended": recommended, "wall_s": wall}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
