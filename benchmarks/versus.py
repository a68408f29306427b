"""Step throughput of two source trees of formation_env, measured in alternating processes.

    python benchmarks/versus.py OLD_TREE NEW_TREE [--batches 1 32 1024 8192] [--rounds 5]
        [--task paper_tetrahedron] [--repeats 3] [--json out.json]

Each tree (a checkout, e.g. ``git worktree add --detach ../old <commit>``) is imported from its
own processes (``PYTHONPATH=<tree>``) with its own ``FORMATION_ENV_CACHE`` (a directory under
the system's temporary one, kept between runs), so the two never share compiled code. A round
runs one process per tree, the order alternating from round to round; each process measures
what ``formation-env benchmark`` measures (``formation_env.lab.benchmark``): env-steps/s of
``FormationVectorEnv.step`` with random actions at every batch size, and of one
``ParallelEnv.step`` (the single env), each the median of ``--repeats`` timed runs after a
warm-up run (compilation, the specialised module, caches: outside the timings). The table gives
the medians over the rounds per tree and the new/old ratio of the medians (above 1: the new tree
is faster), with the ratio's range over the rounds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

WORKER = """
import json, sys
try:
    from formation_env.lab import benchmark
except ImportError:  # trees before the benchmark harness moved to formation_env.lab
    from formation_env import benchmark
task, repeats = sys.argv[1], int(sys.argv[2])
batches = [int(b) for b in sys.argv[3:]]
out = {}
for b in batches:
    out[f"B={b}"] = benchmark.vec_env_step(b, task, repeats=repeats)["steps_per_s"]
out["single env"] = benchmark.parallel_env_step(task, repeats=repeats)["steps_per_s"]
print(json.dumps(out))
"""


def cache_for(tree: Path) -> Path:
    """The ``FORMATION_ENV_CACHE`` of a tree (one per tree, kept between runs)."""
    tag = hashlib.sha256(str(tree.resolve()).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"formation_env_versus_{tag}"


def measure(tree: Path, task: str, batches: list[int], repeats: int) -> dict[str, float]:
    """One process of ``tree``: env-steps/s by row (``B=<n>``, ``single env``)."""
    env = {**os.environ, "PYTHONPATH": str(tree.resolve()),
           "FORMATION_ENV_CACHE": str(cache_for(tree))}
    env.pop("NUMBA_CACHE_DIR", None)  # numba's cache next to each tree's sources
    proc = subprocess.run([sys.executable, "-c", WORKER, task, str(repeats), *map(str, batches)],
                          cwd=tempfile.gettempdir(), env=env, capture_output=True, text=True,
                          check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"the measurement of {tree} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 32, 1024, 8192])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--task", default="paper_tetrahedron")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    for tree in (args.old, args.new):
        if not (tree / "formation_env" / "__init__.py").is_file():
            p.error(f"{tree} holds no formation_env package")
    if args.rounds < 1 or args.repeats < 1:
        p.error("--rounds and --repeats must be >= 1")
    runs: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    trees = {"old": args.old, "new": args.new}
    for r in range(args.rounds):
        order = ("old", "new") if r % 2 == 0 else ("new", "old")
        for name in order:
            runs[name].append(measure(trees[name], args.task, args.batches, args.repeats))
        print(f"round {r + 1}/{args.rounds}: "
              + ", ".join(f"{k} {runs['new'][-1][k] / runs['old'][-1][k]:.3f}"
                          for k in runs["new"][-1]), file=sys.stderr, flush=True)
    rows = list(runs["old"][0])
    table = {}
    print(f"# {args.task}, {args.rounds} alternating rounds, medians of {args.repeats} runs each; "
          f"old {args.old}, new {args.new}")
    print("| row | old env-steps/s | new env-steps/s | new/old | new/old per round (min-max) |")
    print("|---|---|---|---|---|")
    for k in rows:
        old = statistics.median(x[k] for x in runs["old"])
        new = statistics.median(x[k] for x in runs["new"])
        per = [n[k] / o[k] for n, o in zip(runs["new"], runs["old"], strict=True)]
        table[k] = {"old": old, "new": new, "ratio": new / old, "per_round": per}
        print(f"| {k} | {old:,.0f} | {new:,.0f} | {new / old:.3f} | "
              f"{min(per):.3f}-{max(per):.3f} |")
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": table, "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
