"""The actuation model of :class:`~formation_env.envs.task.FormationTask`: from an action to the
force on the plant.

An action (B, N, 3) in [-1, 1] (zero-padded on the fixed coordinates) is scaled by ``u_max``
(``action_mode="force"``) or ``residual_scale`` (``"residual"``) and turned into the world frame
(``frame="local"``): :meth:`Actuation.to_force`. With ``act_delay`` k the command of k periods ago
acts now (:meth:`Actuation.delay`, a line in ``Batch.cmd_hist``); with ``actuator_tau > 0`` the
actuator's output follows the command held over a period as an exact first-order lag from
``Batch.u_lag`` (:meth:`Actuation.output` at the period's end; the integrator evaluates the same
exponential at every stage). ``u_sat`` saturates the total input inside the integrator (read by
the loop, see :mod:`formation_env.core.integrate`).
"""

from __future__ import annotations

import numpy as np

from ..core.dynamics import to_body
from .batch import Batch
from .options import ActuationOptions


class Actuation:
    """The actuation model of one task.

    Parameters
    ----------
    options : ActuationOptions
        The config's ``actuation`` group.
    free_mask : ndarray (N, 3) of bool
        Each agent's free coordinates (the others get no force).
    rotate : bool
        Whether actions are in each agent's frame (``frame="local"``).
    dt : float
        The control period, s (the lag's decay over one period).
    """

    def __init__(self, options: ActuationOptions, free_mask: np.ndarray, rotate: bool,
                 dt: float) -> None:
        self.options = options
        self.rotate = rotate
        self.delay_periods = options.act_delay
        """``act_delay``: periods between a command and its action (0: none)."""
        self.tau = options.actuator_tau
        """``actuator_tau``: the actuator's time constant, s (0: none)."""
        self.u_sat = options.u_sat
        """``u_sat``: saturation of the total input, N (None: none)."""
        self.residual = options.action_mode == "residual"
        """Whether actions are residuals on top of the embedded reference."""
        self._dt = dt
        # force per unit action on each free coordinate, 0 on the others: a * (scale * mask)
        # has the bits of scale * (a * mask) (the mask is 0 or 1)
        self.scale = options.scale * free_mask.astype(np.float64)
        """Force per unit action (N, 3), N: the mode's scale on free coordinates, 0 elsewhere."""

    def to_force(self, action: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """The force (B, N, 3, world frame, N) of validated actions (B, N, 3) in [-1, 1]
        (zero-padded) in frames ``yaw`` (B, N)."""
        u = action * self.scale
        return to_body(u, yaw, inverse=True) if self.rotate else u

    def delay(self, b: Batch, command: np.ndarray) -> np.ndarray:
        """The command that acts in this period: ``command`` itself without ``act_delay``, else
        the one given ``act_delay`` periods ago (``command`` joins the line, in place)."""
        if not self.delay_periods:
            return command
        acting = b.cmd_hist[:, 0].copy()
        b.cmd_hist[:, :-1] = b.cmd_hist[:, 1:]
        b.cmd_hist[:, -1] = command
        return acting

    def output(self, b: Batch, u_ext: np.ndarray) -> None:
        """The actuator's output at the end of a period under the held command ``u_ext``
        (exact first-order lag), into ``b.u_lag`` in place; nothing without a lag."""
        tau = self.tau
        if tau > 0:
            b.u_lag[...] = u_ext + (b.u_lag - u_ext) * np.exp(-self._dt / tau)
