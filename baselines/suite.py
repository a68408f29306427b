"""The learned-controller benchmark, end to end: train every configuration on every regime with
several training seeds, then evaluate and report (``make baselines``).

    python -m baselines.suite                      # train what is missing, then report
    python -m baselines.suite --skip-training      # report from the runs there are
    python -m baselines.suite --regimes tetrahedron --configs ippo --seeds 0

Training: ``python -m baselines.vec_ppo`` with the hyperparameters of
``baselines/hyperparams/``, one run per (regime, configuration, seed) in
``<runs>/<regime>/<config>/``, ``--jobs`` at a time (each on one core); a run directory with a
``summary.json`` counts as done and is not retrained. The report (:mod:`baselines.report`) is written to ``--out-dir``.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

if not __package__:  # run as a file: the imports below are the package's
    sys.exit("run it as a module, from the repository root: python -m baselines.suite")

from baselines.runs import CONFIGS, REGIMES, done_runs

ROOT = Path(__file__).resolve().parent.parent
"""The repository root: the training runs are started there, as ``python -m baselines.vec_ppo``."""


@dataclass
class Args:
    regimes: tuple[str, ...] = tuple(REGIMES)
    """regimes (tasks) to train and report on"""
    configs: tuple[str, ...] = tuple(CONFIGS)
    """configurations (ippo, ppo, rippo_true, rippo_measured, rippo_pid)"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds"""
    jobs: int = 2
    """training runs at a time (one core each)"""
    runs: str = "runs/baselines"
    """root of the run directories"""
    out_dir: str = "results/baselines"
    """where the report goes"""
    skip_training: bool = False
    """only report, from the runs there are"""
    eval_seeds: int = 100
    """held-out seeds per regime"""


def train(args: Args) -> float:
    todo = []
    for regime in args.regimes:
        for config in args.configs:
            root = Path(args.runs) / regime / config
            have = {int(p.name.split("__")[2]) for p in done_runs(root)}
            for seed in args.seeds:
                if seed not in have:
                    cmd = [sys.executable, "-m", "baselines.vec_ppo",
                           *CONFIGS[config][1](REGIMES[regime]), "--seed", str(seed),
                           "--eval-seeds", "0", "--runs", str(root.absolute())]
                    todo.append((f"{regime}/{config}/seed {seed}", root, cmd))
    t0, running = time.perf_counter(), []
    print(f"{len(todo)} training runs to do, {args.jobs} at a time", flush=True)
    while todo or running:
        while todo and len(running) < args.jobs:
            name, root, cmd = todo.pop(0)
            root.mkdir(parents=True, exist_ok=True)
            log = open(root / f"train_seed{cmd[cmd.index('--seed') + 1]}.log", "w")
            running.append((name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                   cwd=ROOT),
                            log, time.perf_counter()))
            print(f"started  {name}", flush=True)
        time.sleep(2)
        for item in list(running):
            name, proc, log, start = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                state = "done" if proc.returncode == 0 else f"FAILED ({proc.returncode})"
                print(f"{state:8s} {name} in {time.perf_counter() - start:.0f} s", flush=True)
                if proc.returncode:
                    raise SystemExit(f"suite.py: training {name} failed; see {log.name}")
    return time.perf_counter() - t0


def main(args: Args) -> None:
    bad = [r for r in args.regimes if r not in REGIMES] + \
        [c for c in args.configs if c not in CONFIGS]
    if bad:
        raise SystemExit(f"suite.py: error: unknown regimes/configs {bad}; regimes are "
                         f"{list(REGIMES)}, configs {list(CONFIGS)}")
    wall = 0.0 if args.skip_training else train(args)
    from baselines import report

    report.main(report.Args(runs=args.runs, out_dir=args.out_dir, regimes=args.regimes,
                            configs=args.configs, eval_seeds=args.eval_seeds,
                            training_wall_s=wall or None))


if __name__ == "__main__":
    main(tyro.cli(Args, prog="python -m baselines.suite"))
