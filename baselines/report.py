"""The learned-vs-analytic report over regimes, from the runs of :mod:`baselines.suite`.

    python -m baselines.report --runs runs/baselines --out-dir results/baselines

For every regime (a task), on the same held-out seeds (10000 and up): ``zero``, every analytic
controller privileged (continuous time, true state) and sampled-data (the agents' observations at
the control rate), and every trained policy (one row per configuration, aggregated over its
training seeds). Learned rows: the mean over training seeds of each seed's held-out mean, with a
95% stratified-bootstrap interval over training seeds (rliable); analytic rows: one deterministic
controller, the interval is over held-out seeds (Wilson for success, bootstrap otherwise).
Every row integrates alike: when a regime's trained runs agree on their integrator (method,
substeps, control period in their ``model.json``), the analytic rows are evaluated with it
(``formation_env.evaluation.trained_integrator``); a line under each table says how every row integrates.

Learning curves (``curves_<regime>.png``): validation success rate and final max error (the
deterministic policy on 32 validation seeds, 5000 and up) against env steps and against training
wall time, mean over training seeds and its 95% bootstrap band. Time to threshold: env steps and
training wall time until the validation success first reaches 90%.

Writes ``results.md`` (the tables), ``results.csv`` (one row per policy), ``runs.csv`` (one row per
training run) and ``episodes_<regime>.csv`` (every held-out episode).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

if not __package__:  # run as a file: the imports below are the package's
    sys.exit("run it as a module, from the repository root: python -m baselines.report")

from baselines.runs import CONFIGS, REGIMES

ANALYTIC_ROWS = ("zero", "sampled:pid", "sampled:adaptive-zoh", "sampled:adaptive",
                 "sampled:ida-pbc", "sampled:gradient", "pid", "adaptive", "ida-pbc", "gradient")
"""The analytic rows beside every learned one: the sampled-data designs and the paper's laws on the
agents' observations (``sampled:``), and the privileged continuous-time laws (plain names)."""
THRESHOLD = 0.9
"""Validation success rate of the time-to-threshold columns."""
BOOTSTRAP_REPS = 2000
METRICS = ("success", "final_max", "settling", "return", "energy")


@dataclass
class Args:
    runs: str = "runs/baselines"
    """root of the run directories (<runs>/<regime>/<config>/<run>/)"""
    out_dir: str = "results/baselines"
    """where the report goes"""
    regimes: tuple[str, ...] = tuple(REGIMES)
    """regimes to report"""
    configs: tuple[str, ...] = tuple(CONFIGS)
    """configurations to report"""
    eval_seeds: int = 100
    """held-out seeds per regime"""
    training_wall_s: float | None = None
    """wall time of the training (stated in the report when given)"""


def runs_of(root: Path) -> list[dict]:
    """The finished runs under ``root`` (those with a summary.json), by seed."""
    out = []
    for s in sorted(root.glob("*/summary.json")):
        summary = json.loads(s.read_text())
        curve = np.genfromtxt(s.parent / "curve.csv", delimiter=",", names=True, ndmin=1)
        out.append({"dir": s.parent, "summary": summary, "curve": curve,
                    "seed": int(summary["seed"])})
    return sorted(out, key=lambda r: r["seed"])


def interval(per_seed: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Mean over training seeds and its 95% stratified-bootstrap interval (rliable)."""
    from rliable import library as rly

    x = np.asarray(per_seed, dtype=float).reshape(-1, 1)
    if x.shape[0] < 2 or np.ptp(x) == 0:
        m = float(x.mean())
        return m, m, m
    np.random.seed(seed)  # noqa: NPY002 - rliable's bootstrap draws from the global generator
    pe, ci = rly.get_interval_estimates({"x": x}, lambda s: np.array([s.mean()]),
                                        reps=BOOTSTRAP_REPS)
    return float(pe["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def band(matrix: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column mean over runs (rows) and its 95% stratified-bootstrap band (rliable)."""
    from rliable import library as rly

    m = np.asarray(matrix, dtype=float)
    if m.shape[0] < 2:
        return m[0], m[0], m[0]
    np.random.seed(seed)  # noqa: NPY002
    pe, ci = rly.get_interval_estimates({"x": m}, lambda s: s.mean(axis=0), reps=BOOTSTRAP_REPS)
    return pe["x"], ci["x"][0], ci["x"][1]


def time_to_threshold(curve) -> tuple[float, float]:
    """(env steps, training wall s) at the first validation point with success >= THRESHOLD
    (nan if never)."""
    hit = np.flatnonzero(np.atleast_1d(curve["val_success"]) >= THRESHOLD)
    if not hit.size:
        return math.nan, math.nan
    i = hit[0]
    return float(np.atleast_1d(curve["env_steps"])[i]), float(np.atleast_1d(curve["wall_s"])[i])


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "—"
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 100:
        return f"{v:,.0f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}" if a >= 1e-3 else f"{v:.2e}"


def _cell(metric: str, stat) -> str:
    mu, lo, hi = stat
    if metric == "success":
        return f"{100 * mu:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    if lo == hi:
        return _fmt(mu)
    return f"{_fmt(mu)} [{_fmt(lo)}, {_fmt(hi)}]"


def regime_report(regime: str, args: Args, out: Path) -> tuple[list[str], list[dict], list[dict]]:
    """Evaluate one regime; return (markdown lines, policy rows, run rows)."""
    from formation_env.evaluation import plan_evaluation, run_plan, task_horizon, trained_integrator

    learned = {c: runs_of(Path(args.runs) / regime / c) for c in args.configs}
    learned = {c: r for c, r in learned.items() if r}
    specs = [*ANALYTIC_ROWS]
    labels = [None] * len(specs)
    for c, runs in learned.items():
        for r in runs:
            specs.append(str(r["dir"]))
            labels.append(f"{CONFIGS[c][0]} (seed {r['seed']})")
    # every row integrates alike: the analytic rows as the trained runs do, when they agree
    plan = plan_evaluation(specs, regime, n_seeds=args.eval_seeds, options=trained_integrator(
        [r["dir"] for runs in learned.values() for r in runs]), t_final=task_horizon(regime))
    for runner, label in zip(plan.runners, labels, strict=True):
        if label is not None:
            runner.label = label
    res = run_plan(plan)
    with open(out / f"episodes_{regime}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["policy", "seed", *METRICS, "reason"])
        for ep in res.episodes:
            for i, s in enumerate(ep.seeds):
                w.writerow([ep.label, int(s), *(repr(float(ep.metrics[m][i])) for m in METRICS),
                            ep.reason[i]])
    rows, run_rows = [], []
    n_analytic = len(ANALYTIC_ROWS)
    for runner, summ, ep in zip(plan.runners[:n_analytic], res.summaries[:n_analytic],
                                res.episodes[:n_analytic], strict=True):
        info = ("privileged" if runner.note.startswith("privileged") else
                "agents' observations" if runner.spec.startswith("sampled:") else "none")
        stats = {m: summ[m] if m == "success" else interval(ep.metrics[m]) for m in METRICS}
        rows.append({"regime": regime, "policy": runner.label, "information": info,
                     "integrator": runner.integrator, "n_training_seeds": 0, **stats,
                     "collisions": f"{summ['collisions']}/{summ['n']}",
                     "diverged": f"{summ['diverged']}/{summ['n']}"})
    k = n_analytic
    for c, runs in learned.items():
        eps = res.episodes[k:k + len(runs)]
        integrators = sorted({r.integrator for r in plan.runners[k:k + len(runs)]})
        k += len(runs)
        per_seed = {m: np.array([e.metrics[m].mean() for e in eps]) for m in METRICS}
        tts = [time_to_threshold(r["curve"]) for r in runs]
        for r, e in zip(runs, eps, strict=True):
            s = r["summary"]
            run_rows.append({"regime": regime, "config": c, "seed": r["seed"],
                             "run_dir": str(r["dir"]), "env_steps": s["env_steps"],
                             "train_wall_s": round(s["train_wall_s"], 1),
                             "env_steps_per_s": round(s["env_steps_per_s"]),
                             **{m: float(e.metrics[m].mean()) for m in METRICS},
                             "collisions": sum(x == "collision" for x in e.reason),
                             "diverged": sum(x == "non_finite" for x in e.reason),
                             "steps_to_90": time_to_threshold(r["curve"])[0],
                             "wall_to_90_s": time_to_threshold(r["curve"])[1]})
        reached = [t for t in tts if math.isfinite(t[0])]
        rows.append({
            "regime": regime, "policy": CONFIGS[c][0],
            "information": ("agents' observations" if c in ("ippo", "rippo_measured",
                                                            "rippo_pid") else
                            "team's observations" if c == "ppo" else
                            "own observations + privileged base"),
            "integrator": "; ".join(integrators),
            "n_training_seeds": len(runs),
            **{m: interval(per_seed[m]) for m in METRICS},
            "collisions": f"{sum(rr['collisions'] for rr in run_rows[-len(runs):])}/"
                          f"{len(runs) * args.eval_seeds}",
            "diverged": f"{sum(rr['diverged'] for rr in run_rows[-len(runs):])}/"
                        f"{len(runs) * args.eval_seeds}",
            "env_steps": int(np.mean([r["summary"]["env_steps"] for r in runs])),
            "env_steps_per_s": float(np.median([r["summary"]["env_steps_per_s"]
                                                for r in runs])),
            "train_wall_s": float(np.median([r["summary"]["train_wall_s"] for r in runs])),
            "reached_90": f"{len(reached)}/{len(runs)}",
            "steps_to_90": float(np.median([t[0] for t in reached])) if reached else math.nan,
            "wall_to_90_s": float(np.median([t[1] for t in reached])) if reached else math.nan,
        })
    refs = {r["policy"]: r["success"][0] for r in rows[:n_analytic]}
    best = max((p for p in refs if p.endswith("(sampled)")), key=refs.get)
    curves(regime, learned, out / f"curves_{regime}.png",
           {f"{best} (best sampled)": refs[best], "adaptive (privileged)": refs["adaptive"]})
    return table(regime, rows, res, args), rows, run_rows


def table(regime: str, rows: list[dict], res, args: Args) -> list[str]:
    seeds = res.seeds
    lines = [f"### `{regime}`: {len(seeds)} held-out seeds ({seeds[0]}..{seeds[-1]}), "
             f"T = {res.t_final:g} s", "",
             "| policy | information | success | final max err (m) | 2% settling (s) | "
             "episode return | ∫‖u‖² dt (N² s) | collisions | diverged | training seeds | "
             "env steps | env-steps/s | to 90% (steps / wall s) |",
             "|---" * 13 + "|"]
    for r in rows:
        learned = r["n_training_seeds"] > 0
        tt = (f"{r['reached_90']}: {_fmt(r['steps_to_90'])} / {_fmt(r['wall_to_90_s'])}"
              if learned else "")
        lines.append(
            f"| {r['policy']} | {r['information']} | "
            + " | ".join(_cell(m, r[m]) for m in METRICS)
            + f" | {r['collisions']} | {r['diverged']} | {r['n_training_seeds'] or ''} | "
            f"{_fmt(r['env_steps']) if learned else ''} | "
            f"{_fmt(r['env_steps_per_s']) if learned else ''} | {tt} |")
    return lines + ["", integrators_line(rows), ""]


def integrators_line(rows: list[dict]) -> str:
    """How the rows' envs integrate, grouped by setting (a trained policy keeps the substeps
    of the id it was trained on; the analytic rows take the task's defaults)."""
    by: dict[str, list[str]] = {}
    for r in rows:
        by.setdefault(r["integrator"] or "-", []).append(r["policy"])
    parts = [f"{setting}: {', '.join(names)}" for setting, names in by.items()]
    head = "Integrators (method x substeps per control period, step h)"
    if len(by) > 1:
        head += ", not the same for every row"
    return head + ": " + "; ".join(parts) + "."


def curves(regime: str, learned: dict, path: Path, references: dict | None = None) -> None:
    """The learning curves of one regime; ``references``: {label: held-out success rate} of
    analytic controllers, drawn as horizontal lines on the success panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    for c, runs in learned.items():
        n = min(len(np.atleast_1d(r["curve"]["env_steps"])) for r in runs)
        if n < 2:
            continue

        def col(name, n=n, runs=runs):
            return np.stack([np.atleast_1d(r["curve"][name])[:n] for r in runs])

        steps = col("env_steps").mean(0)
        wall = col("wall_s").mean(0) / 60
        for row, (name, label, log) in enumerate((("val_success", "success rate", False),
                                                  ("val_final_max", "final max error (m)",
                                                   True))):
            mu, lo, hi = band(col(name))
            for ax, x in ((axes[row, 0], steps), (axes[row, 1], wall)):
                ax.plot(x, mu, label=f"{CONFIGS[c][0]} ({len(runs)} seeds)")
                ax.fill_between(x, lo, hi, alpha=0.25)
                ax.set_ylabel(label)
                if log:
                    ax.set_yscale("log")
    for ax in axes[:, 0]:
        ax.set_xlabel("env steps (formation-steps)")
    for ax in axes[:, 1]:
        ax.set_xlabel("training wall time (min, 1 core per run)")
    for ax in axes[0]:
        ax.axhline(THRESHOLD, color="k", lw=0.6, ls=":")
        for (label, rate), ls in zip((references or {}).items(), ("--", "-."), strict=False):
            ax.axhline(rate, color="gray", lw=1.0, ls=ls, label=f"{label}: {rate:.0%} held-out")
        ax.set_ylim(-0.02, 1.02)
    for ax in axes[1]:
        ax.axhline(0.05, color="k", lw=0.6, ls=":")
    axes[0, 0].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{regime}: deterministic policy on 32 validation seeds; mean over training "
                 "seeds, 95% stratified-bootstrap band")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args) -> Path:
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = ["## Learned controllers against the analytic ones", "",
          "Command: `make baselines` (= `python -m baselines.suite`; report only: "
          "`python -m baselines.report`)."]
    if args.training_wall_s:
        md.append(f"Training wall time of this run: {args.training_wall_s / 60:.0f} min.")
    md += [""]
    all_rows, all_runs = [], []
    for regime in args.regimes:
        lines, rows, run_rows = regime_report(regime, args, out)
        md += lines
        all_rows += rows
        all_runs += run_rows
    md += [
        "Learned rows: mean over training seeds of each trained policy's held-out mean, with a "
        "95% stratified-bootstrap interval over training seeds (rliable, "
        f"{BOOTSTRAP_REPS} resamples); collisions (two agents closer than collision_dist) and "
        "divergences (a non-finite or escaping state) summed over seeds, apart. Analytic rows: one "
        "deterministic controller, 95% interval over held-out seeds (Wilson for success, "
        "stratified bootstrap otherwise). Success: final max |e_k| < 0.05 m and no collision. Settling: 2% settling "
        "time of max_k |e_k| (failures count as T). Information: `privileged` = continuous time "
        "on the true state (inside every integrator stage); `agents' observations` = each agent's "
        "own sampled observation (velocity, neighbours' relative positions: noise and delay "
        "included); `team's observations` = all agents' observations concatenated (a "
        "centralized policy); `own observations + privileged base` = residual on a base that "
        "acts on the true state. env-steps/s: training throughput (median over seeds, one core "
        "per run, two runs at a time). To 90%: training seeds whose validation success reached "
        "90%, median env steps / training wall time at the first such point "
        "(`curves_<regime>.png`).", ""]
    (out / "results.md").write_text("\n".join(md))
    flat = []
    for r in all_rows:
        row = {k: v for k, v in r.items() if k not in METRICS}
        for m in METRICS:
            row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"] = r[m]
        flat.append(row)
    keys = sorted({k for r in flat for k in r}, key=lambda k: list(flat[-1]).index(k)
                  if k in flat[-1] else 99)
    for name, data, fields in (("results.csv", flat, keys),
                               ("runs.csv", all_runs, list(all_runs[0]) if all_runs else [])):
        with open(out / name, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(data)
    print("\n".join(md))
    print(f"wrote {out}/results.md, results.csv, runs.csv, curves_*.png, episodes_*.csv")
    return out / "results.md"


if __name__ == "__main__":
    main(tyro.cli(Args, prog="python -m baselines.report"))
