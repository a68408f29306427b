"""The quick learned-controller benchmark on the agents' information (``make baselines-quick``).

Trains, on ``tetrahedron`` and with the agents' information only (20 Hz, each agent on its own
observation), ``--seeds`` training seeds of each learner:

- ``rippo``: residual PPO (:mod:`baselines.vec_ppo`) on the sampled-data PID base,
  ``formation_env/TetrahedronResidual-v3`` (the base acts on the agents' observations);
- ``dagger``: DAgger (:mod:`baselines.dagger`), a decentralized network imitating the sampled PID
  in the states it visits.

Each learner's validation curve (``--val-seeds`` seeds from 5000) gives its time to
``--target`` success, in formation-steps and in seconds of training wall time. Then every trained
policy and the analytic rows (privileged continuous-time laws, the paper's laws sampled at 20 Hz,
the sampled-data designs) are evaluated on ``--eval-seeds`` held-out seeds (10000 and up):

    results/quick/results.csv, results.md, episodes.csv   the held-out comparison
    results/quick/time_to_target.csv                      per learner and seed

    python -m baselines.quick                       # 3 seeds of each learner, then the table
    python -m baselines.quick --seeds 0 --learners rippo
"""

from __future__ import annotations

import csv
import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

if not __package__:  # run as a file: the imports below are the package's
    sys.exit("run it as a module, from the repository root: python -m baselines.quick")

from baselines import dagger, vec_ppo
from baselines.common import run_cli

TASK = "tetrahedron"
LEARNERS = {
    "rippo": "residual PPO (sampled PID base)",
    "dagger": "DAgger (sampled PID teacher)",
}
"""Learner -> its label in the tables (each on the agents' information)."""
ANALYTIC = ("zero", "sampled:pid", "sampled:adaptive-zoh", "sampled:adaptive", "sampled:ida-pbc",
            "sampled:gradient", "pid", "adaptive", "ida-pbc", "gradient")
"""The analytic rows: ``sampled:<name>`` on the agents' observations at the control rate, the
plain names privileged (continuous time, true state)."""


@dataclass
class Args:
    learners: tuple[str, ...] = tuple(LEARNERS)
    """learners to train (rippo, dagger)"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds of each learner"""
    rippo_steps: int = 300_000
    """formation-steps of each residual PPO run"""
    dagger_rounds: int = 6
    """DAgger rounds of each run (25k formation-steps each)"""
    eval_every: int = 50_000
    """formation-steps between residual PPO's validation points"""
    val_seeds: int = 20
    """validation seeds (5000 and up) of each curve point"""
    eval_seeds: int = 100
    """held-out seeds (10000 and up) of the final table; 0: no table"""
    target: float = 0.9
    """validation success whose first crossing is reported"""
    runs: str = "runs/quick"
    """root of the run directories"""
    out_dir: str = "results/quick"
    """where the tables go"""


def first_crossing(curve: Path, target: float) -> tuple[int | None, float | None, float | None]:
    """(formation-steps, training seconds) of the first validation point at or above ``target``
    in a run's ``curve.csv`` (or None, None), and the validation success before any training
    (the row at step 0, None when the curve has none)."""
    rows = list(csv.DictReader(open(curve)))
    start = next((float(r["val_success"]) for r in rows if int(r["env_steps"]) == 0), None)
    for row in rows:
        if float(row["val_success"]) >= target:
            return int(row["env_steps"]), float(row["wall_s"]), start
    return None, None, start


def train(args: Args) -> list[dict]:
    runs = []
    for learner in args.learners:
        for seed in args.seeds:
            root = Path(args.runs) / learner
            t0 = time.perf_counter()
            if learner == "rippo":
                s = vec_ppo.main(vec_ppo.Args(
                    env="formation_env/TetrahedronResidual-v3", seed=seed,
                    total_timesteps=args.rippo_steps, eval_every=args.eval_every,
                    val_seeds=args.val_seeds, eval_seeds=0, runs=str(root),
                    label=LEARNERS[learner]))
            else:
                s = dagger.main(dagger.Args(
                    task=TASK, teacher="pid", seed=seed, rounds=args.dagger_rounds,
                    val_seeds=args.val_seeds, eval_seeds=0, target=args.target, runs=str(root),
                    label=LEARNERS[learner]))
            steps, wall, start = first_crossing(Path(s["run_dir"]) / "curve.csv", args.target)
            runs.append({"learner": learner, "label": LEARNERS[learner], "seed": seed,
                         "run_dir": s["run_dir"], "env_steps": s["env_steps"],
                         "train_wall_s": round(s["train_wall_s"], 2),
                         "val_success_untrained": start,
                         "steps_to_target": steps, "wall_s_to_target": wall,
                         "total_wall_s": round(time.perf_counter() - t0, 2)})
    return runs


def report_time(runs: list[dict], target: float, out: Path) -> None:
    with open(out / "time_to_target.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(runs[0]))
        w.writeheader()
        w.writerows(runs)
    print(f"\ntime to {target:.0%} validation success on {TASK} (agents' information):")
    for learner in dict.fromkeys(r["learner"] for r in runs):
        mine = [r for r in runs if r["learner"] == learner]
        hit = [r for r in mine if r["steps_to_target"] is not None]
        per = ", ".join("not reached" if r["steps_to_target"] is None else
                        f"{r['steps_to_target']:,} steps / {r['wall_s_to_target']:.1f} s"
                        for r in mine)
        med = ("median not reached" if len(hit) * 2 <= len(mine) else
               f"median {statistics.median(r['steps_to_target'] for r in hit):,.0f} steps, "
               f"{statistics.median(r['wall_s_to_target'] for r in hit):.1f} s")
        print(f"  {mine[0]['label']}: {per} ({med})")
        if all(r["steps_to_target"] == 0 for r in mine):
            print(f"    (reached before any update: the untrained policy is its base, at "
                  f"{statistics.median(r['val_success_untrained'] for r in mine):.0%} validation "
                  "success; this measures the base, not the learning)")


def main(args: Args) -> None:
    bad = [x for x in args.learners if x not in LEARNERS]
    if bad or not args.learners or not args.seeds:
        raise ValueError(f"--learners must be among {list(LEARNERS)} and --seeds non-empty, "
                         f"got {list(args.learners)} and {list(args.seeds)}")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = train(args)
    report_time(runs, args.target, out)
    if not args.eval_seeds:
        return
    from formation_env.evaluation import (
        plan_evaluation,
        run_plan,
        task_horizon,
        trained_integrator,
    )

    # the analytic rows integrate as the trained policies do (all record the same setting)
    specs = [*ANALYTIC, *(r["run_dir"] for r in runs)]
    plan = plan_evaluation(specs, TASK, n_seeds=args.eval_seeds, t_final=task_horizon(TASK),
                           options=trained_integrator([r["run_dir"] for r in runs]))
    for runner, r in zip(plan.runners[len(ANALYTIC):], runs, strict=True):
        runner.label = f"{r['label']} #{r['seed']}"
    res = run_plan(plan)
    res.command = "python -m baselines.quick " + " ".join(sys.argv[1:])
    res.write(out, plots=False)
    (out / "runs.json").write_text(json.dumps(runs, indent=1))
    print(res.markdown())


if __name__ == "__main__":
    run_cli(main, Args, "python -m baselines.quick")
