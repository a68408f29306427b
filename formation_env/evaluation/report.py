"""The results of an evaluation (:class:`EvalResult`): the markdown table, ``results.csv``,
``episodes.csv`` and the plots."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .statistics import METRIC_LABELS, METRICS


def _fmt(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return f"{v:g}"
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}" if a >= 1e-3 else f"{v:.2e}"


def _cell(name: str, stat: tuple[float, float, float]) -> str:
    mu, lo, hi = stat
    if name == "success":
        return f"{100 * mu:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    if lo == hi:
        return _fmt(mu)
    return f"{_fmt(mu)} ± {_fmt((hi - lo) / 2)}"



RESULT_FILES = ("results.md", "results.csv", "episodes.csv")
"""The tables :meth:`EvalResult.write` writes to its directory."""

PLOT_FILES = ("error_vs_time.png", "trajectories.png")
"""The plots :func:`plot` writes to its directory."""


def output_files(out_dir: str | Path, plots: bool = True) -> list[Path]:
    """The files :meth:`EvalResult.write` writes to ``out_dir``."""
    return [Path(out_dir) / name for name in (*RESULT_FILES, *(PLOT_FILES if plots else ()))]



@dataclass
class EvalResult:
    """Everything an evaluation produced."""

    scenario: str
    env_scenario: str
    options: dict
    seeds: list
    tol: float
    t_final: float
    episodes: list  # of Episodes, one per policy
    runners: list  # of Runner
    summaries: list = field(default_factory=list)
    files: list = field(default_factory=list)
    command: str | None = None

    def markdown(self) -> str:
        """The results as a markdown table with a header that says how they were made."""
        head = [METRIC_LABELS[n] for n in METRICS]
        lines = [
            f"### Evaluation on `{self.scenario}`: {len(self.seeds)} held-out seeds "
            f"({self.seeds[0]}..{self.seeds[-1]}), T = {self.t_final:g} s",
            "",
        ]
        if self.command:
            lines += [f"Command: `{self.command}`", ""]
        opts = ", ".join(f"{k}={v}" for k, v in sorted(self.options.items())) or "defaults"
        lines += [f"Scenario: env `{self.env_scenario}` with {opts}.", ""]
        lines += ["| policy | integrator | " + " | ".join(head) + " | settled | collisions | diverged |",
                  "|---" * (len(head) + 5) + "|"]
        for r, s in zip(self.runners, self.summaries, strict=True):
            cells = [_cell(n, s[n]) for n in METRICS]
            lines.append(f"| {r.label} | {r.integrator or '-'} | " + " | ".join(cells)
                         + f" | {s['settled']}/{s['n']} | {s['collisions']} | {s['diverged']} |")
        lines += [
            "",
            f"Mean ± half-width of the 95% Student-t interval over seeds (success: rate and 95% "
            f"Wilson interval). Success: final max |e_k| < {self.tol:g} m and no collision or "
            f"divergence. Collisions: episodes ended by two agents closer than collision_dist; "
            f"diverged: ended by a non-finite or escaping state (|q|, |p| or |theta| > 1e6). "
            f"Settling: 2% settling time of max_k |e_k|(t) (relative to its peak); an episode that "
            f"never settles, or fails, counts as T = {self.t_final:g} s. Episode return: the "
            f"sum of the env's reward (mean over agents) up to the episode's end, with the "
            f"reward of the evaluated env ({self.options.get('reward', 'bounded')}). "
            "∫‖u‖² dt: actuated force "
            "of all agents. The analytic controllers by their plain names run in continuous "
            "time on the true state (inside the integrator, residual mode with zero residual): "
            "privileged; `(sampled)` ones act on the agents' observations at the control rate; "
            "`zero` applies no force; a saved model is privileged when its residual base acts "
            "on the true state or its teacher did (its note says so; results.csv: column "
            "`information`). Integrator: the method, substeps per control period and "
            "step h of each row's env (the analytic rows take the task's default for their "
            "reference; a saved model keeps the interface it was trained with, its "
            "`model.json`).",
        ]
        settings = {r.integrator for r in self.runners if r.integrator}
        if len(settings) > 1:
            lines.append(
                f"\nThe rows do not all integrate alike ({'; '.join(sorted(settings))}): a "
                "row's errors include its own setting's integration error "
                "(docs/accuracy.md measures it per task and setting). To evaluate the analytic "
                "rows the way a saved model integrates, pass its setting as options (e.g. "
                "`--set substeps=5`)."
            )
        if self.options.get("obs_noise", 0):
            lines.append(
                "\nSensor noise (`obs_noise`) enters the observations only: the embedded reference "
                "controllers act on the true state, so it affects learned policies (and "
                "`policy:` runs), not `adaptive`/`ida-pbc`/`gradient`."
            )
        notes = [f"- `{r.label}` = `{r.spec}`" + (f" ({r.note})" if r.note else "")
                 for r in self.runners]
        lines += ["", *notes, ""]
        return "\n".join(lines)

    def rows(self) -> list[dict[str, object]]:
        """One flat dict per policy: its label, spec and integrator, counts,
        ``<metric>_mean/_lo/_hi`` and last its ``information`` (:data:`INFORMATION`:
        ``privileged`` rows use the true state)."""
        out = []
        for r, s in zip(self.runners, self.summaries, strict=True):
            row = {"policy": r.label, "spec": r.spec, "integrator": r.integrator, "n": s["n"],
                   "settled": s["settled"], "collisions": s["collisions"],
                   "diverged": s["diverged"]}
            for n in METRICS:
                row[f"{n}_mean"], row[f"{n}_lo"], row[f"{n}_hi"] = s[n]
            row["information"] = r.information
            out.append(row)
        return out

    def write(self, out_dir: str | Path, plots: bool = True) -> list[Path]:
        """Write ``results.md``, ``results.csv``, ``episodes.csv`` and (optionally) the plots
        (:func:`output_files`)."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        files = [out_dir / name for name in RESULT_FILES]
        files[0].write_text(self.markdown())
        rows = self.rows()
        with open(files[1], "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        with open(files[2], "w", newline="") as fh:
            ew = csv.writer(fh)
            ew.writerow(["policy", "seed", *METRICS, "reason"])
            for ep in self.episodes:
                for i, s in enumerate(ep.seeds):
                    ew.writerow([ep.label, int(s), *(repr(float(ep.metrics[n][i])) for n in METRICS),
                                ep.reason[i]])
        if plots:
            files += plot(self, out_dir)
        self.files = files
        return files



def plot(res: EvalResult, out_dir: Path) -> list[Path]:
    """``error_vs_time.png`` (mean and 10-90% band of max_k ``|e_k|`` per policy) and
    ``trajectories.png`` (the first seed's paths, one panel per policy)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - optional extra
        raise ImportError("plots need matplotlib: pip install 'formation-env[plot]'") from exc

    files = []
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    for ep in res.episodes:
        x = np.maximum(ep.max_err, 1e-6)
        mean = x.mean(axis=1)
        lo, hi = np.quantile(x, [0.1, 0.9], axis=1)
        (line,) = ax.plot(ep.t, mean, label=ep.label, lw=1.5)
        ax.fill_between(ep.t, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.axhline(res.tol, color="k", ls=":", lw=1, label=f"tol {res.tol:g} m")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"max$_k$ |$\|z_k\| - d_k$| (m)")
    ax.set_title(f"{res.scenario}: mean and 10-90% band over {len(res.seeds)} seeds")
    ax.legend(fontsize=8)
    files.append(out_dir / PLOT_FILES[0])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    n = len(res.episodes)
    fig = plt.figure(figsize=(3.6 * n, 3.6), constrained_layout=True)
    for k, ep in enumerate(res.episodes):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        q = ep.q_first
        for i in range(q.shape[1]):
            (line,) = ax.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], lw=1)
            ax.scatter(*q[0, i], color=line.get_color(), marker="o", s=12)
            ax.scatter(*q[-1, i], color=line.get_color(), marker="*", s=40)
        ax.set_title(f"{ep.label} (seed {int(ep.seeds[0])})", fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    files.append(out_dir / PLOT_FILES[1])
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


