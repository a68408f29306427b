"""Fixed-step integrators for the closed loop, batch-first.

The integrated state is ``(q, p, theta, acc)``:

- ``q, p`` : (..., N, 3) positions and momenta;
- ``theta`` : (..., N, 3) adaptive estimate (carried unchanged for non-adaptive controllers);
- ``acc`` : (..., 3) running integrals
  :math:`[\\int \\sum_i v_i^\\top R_{di} v_i\\,dt,\\ \\int \\sum_i v_i^\\top R_i(v_i) v_i\\,dt,\\
  \\int \\sum_i \\|u_i\\|^2 dt]`: the energy removed by the desired damping (the energy identity's
  integral), the power of the plant's own damping, and the control effort (on the actuated
  coordinates: x, y for a planar agent).

The input on every stage is :math:`u = \\mathrm{sat}(u_{ctrl}(q, p, \\theta) + u_{ext})`: the
controller (if any) is evaluated inside every stage (continuous-time control) while ``u_ext``
is held over the step (zero-order hold, what an RL action is). ``sat`` scales each agent's
actuated force to norm at most ``u_sat``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .controllers import Controller
from .dynamics import damping_force, plant_acceleration
from .params import AgentParams

METHODS = ("rk4", "euler")


class State(NamedTuple):
    q: np.ndarray
    p: np.ndarray
    theta: np.ndarray
    acc: np.ndarray


class StepInfo(NamedTuple):
    """Quantities at the start of a step: total input ``u`` (..., N, 3) and ``lam`` (..., N)."""

    u: np.ndarray
    lam: np.ndarray


def saturate(u: np.ndarray, u_sat, free_mask: np.ndarray) -> np.ndarray:
    """Scale each agent's actuated force (its free coordinates) to norm <= ``u_sat``.

    The z-component of a planar agent's input is not actuated (the ground takes it) and is left
    unchanged; it only moves the constraint force.
    """
    if u_sat is None:
        return u
    act = np.where(free_mask, u, 0.0)
    norm = np.sqrt(np.sum(act * act, axis=-1, keepdims=True))
    scale = np.minimum(1.0, np.asarray(u_sat, dtype=np.float64)[..., None] / np.maximum(norm, 1e-300))
    return np.where(free_mask, u * scale, u)


def rates(
    state: State,
    agents: AgentParams,
    controller: Controller | None,
    u_ext: np.ndarray | None = None,
    u_sat=None,
):
    """Time derivative of the state and the step info ``(u, lam)``."""
    q, p, theta, _ = state
    theta_dot = None
    if controller is not None:
        v = p / agents.m[:, None]
        v[..., agents.planar, 2] = 0.0
        u, theta_dot = controller(q, v, theta)
        if u_ext is not None:
            u = u + u_ext
    elif u_ext is not None:
        u = np.broadcast_to(u_ext, q.shape).astype(np.float64)
    else:
        u = np.zeros_like(q)
    fm = agents.free_mask
    u = saturate(u, u_sat, fm)
    qdot, pdot, lam = plant_acceleration(q, p, u, agents)
    v = qdot
    act = np.where(fm, u, 0.0)
    acc_dot = np.stack(
        [
            np.sum(v * agents.R_d * v, axis=(-2, -1)),
            np.sum(v * damping_force(v, agents.c, agents.damping), axis=(-2, -1)),
            np.sum(act * act, axis=(-2, -1)),
        ],
        axis=-1,
    )
    if theta_dot is None:
        theta_dot = np.zeros_like(theta)
    return State(qdot, pdot, theta_dot, acc_dot), StepInfo(u, lam)


def _axpy(x: State, h: float, k: State) -> State:
    return State(*(a + h * b for a, b in zip(x, k, strict=True)))


def rk4_step(state: State, h: float, agents, controller, u_ext=None, u_sat=None):
    """One classical Runge-Kutta step of size ``h``; returns ``(new_state, info_at_start)``."""
    k1, info = rates(state, agents, controller, u_ext, u_sat)
    k2, _ = rates(_axpy(state, 0.5 * h, k1), agents, controller, u_ext, u_sat)
    k3, _ = rates(_axpy(state, 0.5 * h, k2), agents, controller, u_ext, u_sat)
    k4, _ = rates(_axpy(state, h, k3), agents, controller, u_ext, u_sat)
    new = State(
        *(
            x + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d)
            for x, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)
        )
    )
    return new, info


def euler_step(state: State, h: float, agents, controller, u_ext=None, u_sat=None):
    """Semi-implicit (symplectic) Euler: momentum first, then position with the new momentum."""
    k, info = rates(state, agents, controller, u_ext, u_sat)
    p = state.p + h * k.p
    v = p / agents.m[:, None]
    v[..., agents.planar, 2] = 0.0
    q = state.q + h * v
    new = State(q, p, state.theta + h * k.theta, state.acc + h * k.acc)
    return new, info


STEPPERS = {"rk4": rk4_step, "euler": euler_step}


def step(state: State, h: float, agents, controller, u_ext=None, u_sat=None, method: str = "rk4"):
    """One integrator step with ``method`` in :data:`METHODS`."""
    try:
        stepper = STEPPERS[method]
    except KeyError:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}") from None
    return stepper(state, h, agents, controller, u_ext, u_sat)
