"""Matplotlib renderer: agents in 3D, the plane z = 0, edges coloured by their distance error.

Imported lazily by the envs; needs the ``plot`` extra (matplotlib).
"""

from __future__ import annotations

import numpy as np


class FormationRenderer:
    """Draws one formation per call; ``"rgb_array"`` returns an (H, W, 3) uint8 array."""

    def __init__(self, task, mode: str = "rgb_array", size=(480, 480), err_scale: float = 1.0):
        from ._extras import require

        mpl = require("matplotlib", "plot", "rendering")
        import matplotlib.pyplot as plt
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.task = task
        self.mode = mode
        self.err_scale = err_scale
        dpi = 80
        if mode == "human":
            self.fig = plt.figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
        else:
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
            FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(projection="3d")
        self.plt = plt
        self.cmap = mpl.colormaps["coolwarm"]
        sc = task.scenario
        ref = sc.q_star if sc.q_star is not None else sc.q0
        span = max(float(np.ptp(ref[:, :2], axis=0).max()), float(np.max(task.formation.d)))
        self.half = 0.9 * span
        self.zmax = max(1.0, float(ref[:, 2].max()) * 1.5)

    def render(self, q: np.ndarray, edge_err: np.ndarray, t: float):
        ax = self.ax
        ax.cla()
        centre = q[:, :2].mean(axis=0)
        h = self.half
        xs = np.array([centre[0] - h, centre[0] + h])
        ys = np.array([centre[1] - h, centre[1] + h])
        X, Y = np.meshgrid(xs, ys)
        ax.plot_surface(X, Y, np.zeros_like(X), alpha=0.15, color="tab:gray")
        for k, (i, j) in enumerate(self.task.formation.edges):
            x = float(np.tanh(edge_err[k] / self.err_scale))  # -1 short, 0 exact, +1 long
            c = self.cmap(0.5 + 0.5 * x) if abs(x) > 0.05 else "0.2"
            ax.plot(*np.stack([q[i], q[j]], axis=1), color=c, lw=2)
        planar = self.task.agents.planar
        ax.scatter(*q[planar].T, s=60, c="tab:blue", depthshade=False, label="planar")
        if (~planar).any():
            ax.scatter(*q[~planar].T, s=60, c="tab:orange", depthshade=False, label="free")
        ax.set_xlim(*xs)
        ax.set_ylim(*ys)
        ax.set_zlim(min(0.0, float(q[:, 2].min())) - 0.5, max(self.zmax, float(q[:, 2].max())))
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(f"t = {t:5.2f} s   max|e| = {np.max(np.abs(edge_err)):.3f} m")
        ax.legend(loc="upper left", fontsize=8)
        if self.mode == "human":
            self.plt.pause(1e-3)
            return None
        self.fig.canvas.draw()
        buf = np.asarray(self.fig.canvas.buffer_rgba())
        return np.array(buf[..., :3], copy=True)

    def close(self):
        if self.mode == "human":
            self.plt.close(self.fig)
