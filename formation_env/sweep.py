"""Robustness sweeps: every policy at every value of one axis, on the same held-out seeds.

``formation-env sweep --task T --axis A --values v1 v2 ... --policies ... --seeds M --out-dir D``
runs :func:`formation_env.evaluation.evaluate` once per value (all policies, all seeds as one
batch each) and writes ``D/sweep.csv`` (one row per policy and value: success rate with its Wilson
interval, final max error, 2% settling time, control energy, with 95% intervals, collisions and divergences apart) and
one PNG per metric (the metric against the axis value, one line per policy, its interval as a
band).

Axes (:data:`AXES`), each an env option or a rule that sets some:

| axis | unit | sets |
|---|---|---|
| ``control_rate`` | Hz | ``dt = 1 / rate``; ``substeps`` so that the integrator step stays <= 10 ms |
| ``obs_delay`` | control periods | ``obs_delay`` |
| ``act_delay`` | control periods | ``act_delay`` |
| ``obs_noise`` | m (and m/s) | ``obs_noise`` |
| ``dropout`` | probability | ``dropout`` |
| ``actuator_tau`` | s | ``actuator_tau`` |
| ``u_sat`` | N | ``u_sat`` |
| ``mass_scale`` | factor | ``mass_range = (s, s)``: every true mass times s (the controllers keep the nominal) |

Every value runs for the same time (``t_final``, default: the task's ``max_steps * dt``).

The continuous-time analytic controllers (``adaptive``, ``ida-pbc``, ``gradient``) are privileged
(true state, inside every integrator stage): they are the reference line, labelled so. Their
sampled-data forms (``sampled:<name>``) get exactly the agents' information. The
``privileged`` column marks every row that uses the true state
(:attr:`formation_env.evaluation.rollouts.Runner.privileged`: also a saved residual model on a
privileged base, or one distilled from a privileged teacher).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

MAX_H = 0.01
"""Largest integrator step (s) that the ``control_rate`` axis keeps (RK4 at <= 10 ms)."""


def _rate(v: float) -> dict:
    if not (math.isfinite(v) and v > 0.1):
        raise ValueError(f"control_rate must be > 0.1 Hz, got {v!r}")
    dt = 1.0 / v
    return {"dt": dt, "substeps": max(1, math.ceil(dt / MAX_H - 1e-9))}


def _periods(name: str) -> Callable[[float], dict]:
    def rule(v: float) -> dict:
        if v != int(v):
            raise ValueError(f"{name} counts control periods: an integer, got {v!r}")
        return {name: int(v)}
    return rule


AXES: dict[str, tuple[str, Callable[[float], dict]]] = {
    "control_rate": ("control rate (Hz)", _rate),
    "obs_delay": ("observation delay (control periods)", _periods("obs_delay")),
    "act_delay": ("actuation delay (control periods)", _periods("act_delay")),
    "obs_noise": ("sensor noise std (m)", lambda v: {"obs_noise": float(v)}),
    "dropout": ("neighbour dropout probability", lambda v: {"dropout": float(v)}),
    "actuator_tau": ("actuator time constant (s)", lambda v: {"actuator_tau": float(v)}),
    "u_sat": ("actuator limit (N)", lambda v: {"u_sat": float(v)}),
    "mass_scale": ("true mass / nominal", lambda v: {"mass_range": (float(v), float(v))}),
}
"""axis -> (label, rule: value -> env options)."""

COLUMNS = ("policy", "spec", "privileged", "axis", "value", "n", "success", "success_lo",
           "success_hi", "final_max", "final_max_lo", "final_max_hi", "settling", "settling_lo",
           "settling_hi", "energy", "energy_lo", "energy_hi", "collisions", "diverged")
PLOTTED = {"success": "success rate", "final_max": "final max |e_k| (m)",
           "settling": "2% settling time (s)", "energy": "∫‖u‖² dt (N² s)"}
"""The metrics that :meth:`SweepResult.plot` draws against the axis, metric -> axis label."""


@dataclass
class SweepResult:
    task: str
    axis: str
    values: list
    rows: list  # of dicts with COLUMNS
    command: str | None = None

    def write_csv(self, path: Path) -> Path:
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(self.rows)
        return path

    def plot(self, out_dir: Path) -> list[Path]:
        """One PNG per metric of :data:`PLOTTED` (needs matplotlib)."""
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError as exc:  # pragma: no cover - the plot extra
            raise ImportError("sweep plots need matplotlib: pip install "
                              "'formation-env[plot]'") from exc
        files = []
        policies = list(dict.fromkeys(r["policy"] for r in self.rows))
        # one colour per controller: its sampled form solid, its privileged form dashed
        base = {r["policy"]: r["spec"].removeprefix("sampled:") for r in self.rows}
        colour = {b: f"C{k}" for k, b in enumerate(dict.fromkeys(base.values()))}
        for metric, ylabel in PLOTTED.items():
            fig, ax = plt.subplots(figsize=(6.4, 4.2))
            for pol in policies:
                rows = [r for r in self.rows if r["policy"] == pol]
                x = [r["value"] for r in rows]
                y = [r[metric] for r in rows]
                lo = [r[f"{metric}_lo"] for r in rows]
                hi = [r[f"{metric}_hi"] for r in rows]
                style = "--" if rows[0]["privileged"] else "-"
                line, = ax.plot(x, y, style, marker="o", ms=3, color=colour[base[pol]],
                                label=pol + (" (privileged)" if rows[0]["privileged"] else ""))
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
            ax.set_xlabel(AXES[self.axis][0])
            if self.axis == "control_rate":
                ax.set_xscale("log")
            ax.set_ylabel(ylabel)
            if metric in ("final_max", "energy") and all(r[metric] > 0 for r in self.rows):
                ax.set_yscale("log")
            ax.set_title(f"{self.task}: {ylabel} vs {self.axis}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            fig.tight_layout()
            path = out_dir / f"sweep_{self.axis}_{metric}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            files.append(path)
        return files


def axis_options(axis: str, value: float) -> dict:
    """The env options that put ``axis`` at ``value`` (``ValueError`` naming a bad axis/value)."""
    if axis not in AXES:
        raise ValueError(f"axis must be one of {sorted(AXES)}, got {axis!r}")
    return AXES[axis][1](value)


@dataclass
class SweepPlan:
    task: str
    axis: str
    values: list
    plans: list  # of EvalPlan, one per value


def plan_sweep(task: str, axis: str, values, policies, n_seeds: int = 50,
               seed_start: int | None = None, tol: float = 0.05, options: dict | None = None,
               labels=None, t_final=None, trust: bool = False) -> SweepPlan:
    """Check every value and policy (models loaded, options validated) before any rollout;
    ``EvalInputError`` names the argument (``axis``/``values`` for the sweep's own); ``trust``
    as for :func:`~formation_env.evaluation.plan_evaluation`."""
    from .evaluation import EVAL_SEED_START, EvalInputError, check_options, plan_evaluation

    if axis not in AXES:
        raise EvalInputError("axis", f"must be one of {', '.join(AXES)}, got {axis!r}")
    values = list(values)
    if not values:
        raise EvalInputError("values", "give at least one value")
    try:
        numbers = [float(v) for v in values]
    except (TypeError, ValueError) as exc:
        raise EvalInputError("values", f"values must be numbers, got {values!r} ({exc})") from None
    twice = sorted({v for v in numbers if numbers.count(v) > 1})
    if twice:
        raise EvalInputError("values", f"each value once, got {', '.join(f'{v:g}' for v in twice)} "
                                       "more than once")
    from .envs.task import EnvConfig

    options = check_options(options)
    try:  # the options alone first, so that an error below is the value's
        cfg = EnvConfig.make(task, **options)
    except (TypeError, ValueError) as exc:
        raise EvalInputError("options", str(exc)) from None
    if t_final is None:  # one horizon for every value (the control_rate axis changes dt)
        t_final = cfg.max_steps * cfg.dt
    plans = []
    for v in numbers:
        try:
            extra = axis_options(axis, v)
        except (TypeError, ValueError) as exc:
            raise EvalInputError("values", str(exc)) from None
        clash = sorted(set(extra) & set(options))
        if clash:
            raise EvalInputError("options", f"the sweep's axis {axis!r} sets "
                                            f"{', '.join(clash)}: do not also give "
                                            f"{'it' if len(clash) == 1 else 'them'} as an option")
        try:
            EnvConfig.make(task, **options, **extra)
        except (TypeError, ValueError) as exc:
            raise EvalInputError("values", f"{axis} = {v:g}: {exc}") from None
        plans.append(plan_evaluation(
            policies, task, n_seeds=n_seeds,
            seed_start=EVAL_SEED_START if seed_start is None else seed_start, tol=tol,
            options={**options, **extra}, t_final=t_final, labels=labels, trust=trust))
    return SweepPlan(task, axis, numbers, plans)


def run_sweep(plan: SweepPlan, progress: bool = False) -> SweepResult:
    """Run a checked :class:`SweepPlan`: one batched evaluation per value."""
    from .evaluation import run_plan

    rows = []
    pairs = list(zip(plan.values, plan.plans, strict=True))
    if progress:
        from tqdm.auto import tqdm

        pairs = tqdm(pairs, desc=f"{plan.axis} values", unit="value")
    for v, ev in pairs:
        res = run_plan(ev, progress=progress)
        for runner, s in zip(res.runners, res.summaries, strict=True):
            row = {"policy": runner.label, "spec": runner.spec,
                   "privileged": runner.privileged, "axis": plan.axis, "value": v,
                   "n": s["n"], "collisions": s["collisions"], "diverged": s["diverged"]}
            for m in ("success", "final_max", "settling", "energy"):
                row[m], row[f"{m}_lo"], row[f"{m}_hi"] = s[m]
            rows.append(row)
    return SweepResult(plan.task, plan.axis, plan.values, rows)


def sweep(task: str, axis: str, values, policies, progress: bool = False,
          **kwargs) -> SweepResult:
    """Evaluate ``policies`` at every value of ``axis`` on the same seeds (see the module);
    ``kwargs`` as for :func:`plan_sweep`."""
    return run_sweep(plan_sweep(task, axis, values, policies, **kwargs), progress=progress)
