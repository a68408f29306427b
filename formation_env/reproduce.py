"""Reproduce Section V of the paper: Figs. 1-7 and a summary of the two runs.

Two closed loops on :func:`~formation_env.core.presets.paper_tetrahedron`:

- ``idapbc``: IDA-PBC with known damping (eq. (5)), Figs. 1-3;
- ``adaptive``: adaptive IDA-PBC (eqs. (13)-(14)) with :math:`\\Theta_R(0) = 0`,
  :math:`\\Gamma_R = I`, Figs. 4-6, and the estimates :math:`\\theta_{ij}(t)` in Fig. 7.

Plotting needs matplotlib (``pip install 'formation-env[plot]'``); it is imported only inside the
plotting functions, with the non-interactive Agg backend.

Example
-------
>>> from formation_env.reproduce import reproduce
>>> result = reproduce("figures", t_final=30.0)      # doctest: +SKIP
>>> print(result.markdown)                           # doctest: +SKIP
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .core.presets import paper_tetrahedron
from .core.simulate import DEFAULT_DT, Trajectory, settling_time, simulate

RUNS = {
    "idapbc": ("ida-pbc", "IDA-PBC, known damping"),
    "adaptive": ("adaptive", "adaptive IDA-PBC"),
}
"""Run key -> (controller name, title used in figures and tables)."""

FIGURES = {
    "idapbc": ("fig1_trajectories_idapbc.png", "fig2_distance_error_idapbc.png",
               "fig3_momentum_idapbc.png"),
    "adaptive": ("fig4_trajectories_adaptive.png", "fig5_distance_error_adaptive.png",
                 "fig6_momentum_adaptive.png"),
}
THETA_FIGURE = "fig7_theta_adaptive.png"

AGENT_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
"""One colour per agent, the same in every figure."""
EDGE_COLORS = ("#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#a6761d", "#666666",
               "#e6ab02")
AXIS_STYLES = {"x": "-", "y": "--", "z": ":"}

THETA_UNITS = {"paper": "kg/m", "quadratic": "kg/m", "linear": "kg/s", "none": "-"}
"""Units of :math:`\\theta` (and of :math:`c`) for each damping model."""


def _pyplot():
    """Import matplotlib's pyplot on the Agg backend, or say which extra to install."""
    from ._extras import require

    require("matplotlib", "plot", "plotting").use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _agent_label(scenario, i: int) -> str:
    return f"agent {i + 1} ({'2D' if scenario.agents.planar[i] else '3D'})"


def _edge_label(i: int, j: int) -> str:
    return f"$e_{{{i + 1}{j + 1}}}$"


# --- runs and summary ------------------------------------------------------------------------------


def run_paper(damping: str = "paper", *, t_final: float = 30.0, dt: float = DEFAULT_DT,
              method: str = "rk4", backend: str = "auto", progress: bool = False):
    """Simulate both runs of Section V; return ``(scenario, {key: Trajectory}, {key: wall s})``."""
    scenario = paper_tetrahedron(damping)
    trajs, walls = {}, {}
    for key, (controller, _) in RUNS.items():
        kw = {"gamma": 1.0, "theta0": 0.0} if controller == "adaptive" else {}
        t0 = time.perf_counter()
        trajs[key] = simulate(scenario, controller, t_final=t_final, dt=dt, method=method,
                              record_dt=0.01, progress=progress, backend=backend, **kw)
        walls[key] = time.perf_counter() - t0
    return scenario, trajs, walls


def summarize(scenario, traj: Trajectory, wall_time: float | None = None) -> dict:
    """The numbers the paper's figures show, for one run (JSON-ready floats; None = never)."""
    planar = scenario.agents.planar
    V0 = float(traj.V[0])
    ts = settling_time(traj.t, traj.dist_err, 0.01)
    apex = int(np.flatnonzero(~planar)[0]) if np.any(~planar) else None
    out = {
        "final_max_abs_dist_err_m": float(np.abs(traj.dist_err[-1]).max()),
        "final_max_abs_e": float(np.abs(traj.e[-1]).max()),
        "final_norm_p": float(np.linalg.norm(traj.p[-1])),
        "settling_time_1pct_s": ts if np.isfinite(ts) else None,
        "final_height_free_agent_m": None if apex is None else float(traj.q[-1, apex, 2]),
        "target_height_m": (None if apex is None or scenario.q_star is None
                            else float(scenario.q_star[apex, 2])),
        "energy_identity_residual": float(np.abs(traj.V - V0 + traj.dissipated).max() / V0),
        "max_abs_z_planar_m": float(np.abs(traj.q[:, planar, 2]).max()) if planar.any() else 0.0,
        "final_theta": None if traj.theta is None else traj.theta[-1].tolist(),
        "wall_time_s": wall_time,
    }
    return out


def _fmt(x, spec=".3e", none="not settled") -> str:
    return none if x is None else format(x, spec)


def summary_markdown(scenario, summaries: dict, config: dict) -> str:
    """A markdown report: one column per run, then the final adaptive estimates."""
    keys = [k for k in RUNS if k in summaries]
    s = {k: summaries[k] for k in keys}
    ell = scenario.formation.ell
    rows = [
        ("final max_k abs(‖z_k‖ − d_k) (m)", lambda r: _fmt(r["final_max_abs_dist_err_m"])),
        (f"final max_k abs(e_k) (m^{ell})", lambda r: _fmt(r["final_max_abs_e"])),
        ("final ‖p‖ (kg m/s)", lambda r: _fmt(r["final_norm_p"])),
        ("1 % settling time of ‖z_k‖ − d_k (s)",
         lambda r: _fmt(r["settling_time_1pct_s"], ".2f")),
        (f"final height of agent 4 (m; regular tetrahedron "
         f"{next(iter(s.values()))['target_height_m']:.4f})",
         lambda r: _fmt(r["final_height_free_agent_m"], ".6f")),
        ("energy identity max abs(V − V(0) + ∫v'R_d v) / V(0)",
         lambda r: _fmt(r["energy_identity_residual"], ".2e")),
        ("max abs(z) of planar agents (m)", lambda r: _fmt(r["max_abs_z_planar_m"], ".1e")),
        ("wall time (s)", lambda r: _fmt(r["wall_time_s"], ".2f", "-")),
    ]
    lines = [
        f"## {scenario.name}: damping `{config['damping']}`, t_final {config['t_final']:g} s, "
        f"dt {config['dt']:g} s ({config['method']})",
        "",
        "| quantity | " + " | ".join(RUNS[k][1] for k in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    lines += [f"| {name} | " + " | ".join(f(s[k]) for k in keys) + " |" for name, f in rows]
    if "adaptive" in s and s["adaptive"]["final_theta"] is not None:
        unit = THETA_UNITS[scenario.agents.damping]
        th = np.asarray(s["adaptive"]["final_theta"])
        c = scenario.agents.c
        lines += [
            "",
            f"Final adaptive estimates theta_i ({unit}; true c_i in brackets; a planar agent's "
            "z estimate never moves):",
            "",
            "| agent | theta_x | theta_y | theta_z |",
            "|---|---:|---:|---:|",
        ]
        lines += [
            f"| {i + 1} | " + " | ".join(f"{th[i, a]:.4f} [{c[i, a]:g}]" for a in range(3)) + " |"
            for i in range(scenario.n_agents)
        ]
    return "\n".join(lines)


# --- figures ---------------------------------------------------------------------------------------


def plot_trajectories(scenario, traj: Trajectory, title: str, path):
    """3D trajectories, the plane z = 0, start/end markers and the final formation's edges."""
    plt = _pyplot()
    from matplotlib.lines import Line2D

    q = traj.q
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    lo = q.reshape(-1, 3).min(axis=0)
    hi = q.reshape(-1, 3).max(axis=0)
    pad = 0.08 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    lo[2] = min(lo[2], -pad)
    xx, yy = np.meshgrid(np.linspace(lo[0], hi[0], 2), np.linspace(lo[1], hi[1], 2))
    ax.plot_surface(xx, yy, np.zeros_like(xx), color="0.6", alpha=0.18, shade=False,
                    edgecolor="none")
    for i in range(scenario.n_agents):
        col = AGENT_COLORS[i % len(AGENT_COLORS)]
        ax.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], color=col, lw=1.6,
                label=_agent_label(scenario, i))
        ax.scatter(*q[0, i], color="white", edgecolor=col, s=45, linewidths=1.8,
                   depthshade=False, zorder=5)
        ax.scatter(*q[-1, i], color=col, marker="s", s=45, depthshade=False, zorder=5)
    for i, j in scenario.formation.edges:
        seg = q[-1, [i, j]]
        ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color="k", lw=1.0, ls="--", alpha=0.8)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)", labelpad=2)
    ax.view_init(elev=22, azim=-60)
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="none", marker="o", mfc="white", mec="k", label="start"),
        Line2D([], [], ls="none", marker="s", color="k", label="end"),
        Line2D([], [], color="k", ls="--", lw=1.0, label="final formation"),
        Line2D([], [], color="0.6", lw=6, alpha=0.4, label="plane z = 0"),
    ]
    fig.legend(handles=handles, loc="upper left", fontsize=9, framealpha=0.9,
               bbox_to_anchor=(0.02, 0.93))
    ax.set_title(title, pad=12)
    fig.subplots_adjust(left=0.0, right=0.95, bottom=0.03, top=0.93)
    fig.savefig(path, dpi=130, bbox_inches="tight", pad_inches=0.2)
    plt.close(fig)


def plot_distance_errors(scenario, traj: Trajectory, title: str, path):
    """:math:`e_k(t) = \\|z_k\\|^\\ell - d_k^\\ell` for every edge, labelled by 1-based agent pairs."""
    plt = _pyplot()
    ell = scenario.formation.ell
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for k, (i, j) in enumerate(scenario.formation.edges):
        ax.plot(traj.t, traj.e[:, k], color=EDGE_COLORS[k % len(EDGE_COLORS)], lw=1.5,
                label=_edge_label(i, j))
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlim(traj.t[0], traj.t[-1])
    ax.set_xlabel("time t (s)")
    unit = "m" if ell == 1 else f"m$^{ell}$"
    ax.set_ylabel(f"$e_k = \\|z_k\\|^{ell} - d_k^{ell}$ ({unit})")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(ncol=3 if scenario.formation.n_edges <= 9 else 4, fontsize=9, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_momenta(scenario, traj: Trajectory, title: str, path):
    """:math:`\\|p_i(t)\\|` per agent."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for i in range(scenario.n_agents):
        ax.plot(traj.t, np.linalg.norm(traj.p[:, i], axis=-1),
                color=AGENT_COLORS[i % len(AGENT_COLORS)], lw=1.5,
                label=f"$\\|p_{{{i + 1}}}\\|$, {_agent_label(scenario, i)}")
    ax.set_xlim(traj.t[0], traj.t[-1])
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("$\\|p_i\\|$ (kg m/s)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_theta(scenario, traj: Trajectory, title: str, path):
    """The estimates :math:`\\theta_{ij}(t)`, one panel per agent, with the true :math:`c_{ij}`."""
    plt = _pyplot()
    n = scenario.n_agents
    ncol = 2
    nrow = -(-n // ncol)
    unit = THETA_UNITS[scenario.agents.damping]
    fig, axes = plt.subplots(nrow, ncol, figsize=(9, 2.9 * nrow + 0.6), sharex=True,
                             squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.set_visible(False)
            continue
        col = AGENT_COLORS[i % len(AGENT_COLORS)]
        for a, (name, ls) in enumerate(AXIS_STYLES.items()):
            ax.plot(traj.t, traj.theta[:, i, a], color=col, ls=ls, lw=1.6,
                    label=f"$\\theta_{{{i + 1},{name}}}$")
        c = np.unique(scenario.agents.c[i])
        for cv in c:
            ax.axhline(cv, color="0.35", lw=0.9, ls="-.", alpha=0.8)
        ax.plot([], [], color="0.35", lw=0.9, ls="-.", label=f"true $c_{{{i + 1}}}$")
        ax.set_title(_agent_label(scenario, i), color=col, fontsize=10)
        ax.set_ylabel(f"$\\theta_{{{i + 1}}}$ ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best", ncol=2)
        ax.set_xlim(traj.t[0], traj.t[-1])
    for ax in axes[-1]:
        ax.set_xlabel("time t (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# --- everything ------------------------------------------------------------------------------------


@dataclass
class ReproduceResult:
    """What :func:`reproduce` wrote and computed."""

    summary: dict
    markdown: str
    files: list[Path] = field(default_factory=list)
    wall_time: float = 0.0


def reproduce(out_dir, damping: str = "paper", *, t_final: float = 30.0, dt: float = DEFAULT_DT,
              method: str = "rk4", backend: str = "auto", progress: bool = False
              ) -> ReproduceResult:
    """Run both closed loops of Section V, write Figs. 1-7 (PNG), ``summary.md`` and ``summary.json``.

    Raises
    ------
    ImportError
        Without matplotlib (checked before the simulations run).
    SimulationDiverged
        If a run escapes (not for the paper's controllers, which cancel the damping).
    """
    _pyplot()  # fail early, before the long runs
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario, trajs, walls = run_paper(damping, t_final=t_final, dt=dt, method=method,
                                       backend=backend, progress=progress)
    files = []
    fig_no = 1
    for key, (_, name) in RUNS.items():
        traj = trajs[key]
        f_traj, f_err, f_mom = (out_dir / f for f in FIGURES[key])
        plot_trajectories(scenario, traj, f"Fig. {fig_no}: trajectories, {name}", f_traj)
        plot_distance_errors(scenario, traj, f"Fig. {fig_no + 1}: distance errors, {name}", f_err)
        plot_momenta(scenario, traj, f"Fig. {fig_no + 2}: momentum norms, {name}", f_mom)
        files += [f_traj, f_err, f_mom]
        fig_no += 3
    f_theta = out_dir / THETA_FIGURE
    plot_theta(scenario, trajs["adaptive"],
               f"Fig. {fig_no}: adaptive damping estimates "
               f"($\\Theta_R(0) = 0$, $\\Gamma_R = I$)", f_theta)
    files.append(f_theta)

    config = {"scenario": scenario.name, "damping": damping, "t_final": t_final, "dt": dt,
              "method": method, "backend": backend, "record_dt": 0.01,
              "adaptive": {"gamma": 1.0, "theta0": 0.0}}
    summaries = {k: summarize(scenario, trajs[k], walls[k]) for k in RUNS}
    markdown = summary_markdown(scenario, summaries, config)
    summary = {"config": config, "runs": summaries,
               "true_c": np.asarray(scenario.agents.c).tolist()}
    (out_dir / "summary.md").write_text(markdown + "\n")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    files += [out_dir / "summary.md", out_dir / "summary.json"]
    return ReproduceResult(summary, markdown, files, time.perf_counter() - t_start)
