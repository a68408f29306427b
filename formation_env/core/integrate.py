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

METHODS = ("rk4", "euler", "rk5")
"""The integrators of :func:`step`: classical RK4, semi-implicit Euler, Butcher's fifth-order RK."""

RK5_C = (0.0, 0.25, 0.25, 0.5, 0.75, 1.0)
"""Stage times (fractions of the step) of :func:`rk5_step`."""
RK5_A = ((),
         ((0, 0.25),),
         ((0, 0.125), (1, 0.125)),
         ((1, -0.5), (2, 1.0)),
         ((0, 3.0 / 16.0), (3, 9.0 / 16.0)),
         ((0, -3.0 / 7.0), (1, 2.0 / 7.0), (2, 12.0 / 7.0), (3, -12.0 / 7.0), (4, 8.0 / 7.0)))
"""Butcher's six-stage fifth-order tableau, row i: the nonzero ``(j, a_ij)`` of stage i's
input ``x + h * (a_i0 k_0 + a_i1 k_1 + ...)``, summed left to right."""
RK5_B = ((0, 7.0), (2, 32.0), (3, 12.0), (4, 32.0), (5, 7.0))
"""The step's weights times 90: ``x + (h / 90) * (7 k_0 + 32 k_2 + 12 k_3 + 32 k_4 + 7 k_5)``."""


class State(NamedTuple):
    q: np.ndarray
    p: np.ndarray
    theta: np.ndarray
    acc: np.ndarray


class StepInfo(NamedTuple):
    """Quantities at the start of a step.

    ``u`` (..., N, 3) total input after saturation, ``lam`` (..., N) constraint force, ``u_ref``
    (..., N, 3) the controller's own force (zeros without a controller).
    """

    u: np.ndarray
    lam: np.ndarray
    u_ref: np.ndarray


def saturate(u: np.ndarray, u_sat, free_mask: np.ndarray) -> np.ndarray:
    """Scale each agent's actuated force (its free coordinates) to norm <= ``u_sat``.

    The z-component of a planar agent's input is not actuated (the ground takes it) and is left
    unchanged; it only moves the constraint force.
    """
    if u_sat is None:
        return u
    act = np.where(free_mask, u, 0.0)
    norm = np.sqrt(np.sum(act * act, axis=-1, keepdims=True))
    limit = np.asarray(u_sat, dtype=np.float64)[..., None]
    scale = np.minimum(1.0, limit / np.maximum(norm, 1e-300))
    return np.where(free_mask, u * scale, u)


def rates(
    state: State,
    agents: AgentParams,
    controller: Controller | None,
    u_ext: np.ndarray | None = None,
    u_sat=None,
    *,
    yaw: np.ndarray | None = None,
    apply_controller: bool = True,
):
    """Time derivative of the state and the step info.

    ``agents`` may carry batch-shaped ``m`` and ``c``; ``yaw`` (..., N) turns each agent's
    damping axes (body frame). With ``apply_controller=False`` the controller is only evaluated
    (its estimate integrates along the trajectory, its force is reported as ``u_ref``) and the
    input is ``u_ext`` alone.
    """
    q, p, theta, _ = state
    theta_dot = None
    u_ref = np.zeros_like(q)
    if controller is not None:
        v = p / agents.m[..., None]
        v[..., agents.planar, 2] = 0.0
        u_ref, theta_dot = controller(q, v, theta, yaw)
    u = u_ref if apply_controller else np.zeros_like(q)
    if u_ext is not None:
        u = u + u_ext
    fm = agents.free_mask
    u = saturate(u, u_sat, fm)
    qdot, pdot, lam = plant_acceleration(q, p, u, agents, yaw)
    v = qdot
    act = np.where(fm, u, 0.0)
    acc_dot = np.stack(
        [
            np.sum(v * agents.R_d * v, axis=(-2, -1)),
            np.sum(v * damping_force(v, agents.c, agents.damping, yaw), axis=(-2, -1)),
            np.sum(act * act, axis=(-2, -1)),
        ],
        axis=-1,
    )
    if theta_dot is None:
        theta_dot = np.zeros_like(theta)
    return State(qdot, pdot, theta_dot, acc_dot), StepInfo(u, lam, u_ref)


def _axpy(x: State, h: float, k: State) -> State:
    return State(*(a + h * b for a, b in zip(x, k, strict=True)))


def _input_at(u_ext, t: float):
    """``u_ext`` at time ``t`` after the step's start: a callable of t, or held (an array/None)."""
    return u_ext(t) if callable(u_ext) else u_ext


def rk4_step(state: State, h: float, agents, controller, u_ext=None, u_sat=None, **kw):
    """One classical Runge-Kutta step of size ``h``; returns ``(new_state, info_at_start)``.

    ``u_ext`` is held over the step, or a function of the time since the step's start (an
    actuator lag). ``kw`` (``yaw``, ``apply_controller``) is passed to :func:`rates`.
    """
    k1, info = rates(state, agents, controller, _input_at(u_ext, 0.0), u_sat, **kw)
    k2, _ = rates(_axpy(state, 0.5 * h, k1), agents, controller, _input_at(u_ext, 0.5 * h),
                  u_sat, **kw)
    k3, _ = rates(_axpy(state, 0.5 * h, k2), agents, controller, _input_at(u_ext, 0.5 * h),
                  u_sat, **kw)
    k4, _ = rates(_axpy(state, h, k3), agents, controller, _input_at(u_ext, h), u_sat, **kw)
    new = State(
        *(
            x + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d)
            for x, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)
        )
    )
    return new, info


def _combo(ks: list[State], terms) -> State:
    """``sum_j a_j k_j`` over ``terms`` ``((j, a_j), ...)``, left to right (the compiled
    kernels sum in the same order, so the two give the same bits)."""
    (j0, a0), rest = terms[0], terms[1:]
    out = [a0 * x for x in ks[j0]]
    for j, a in rest:
        out = [o + a * x for o, x in zip(out, ks[j], strict=True)]
    return State(*out)


def rk5_step(state: State, h: float, agents, controller, u_ext=None, u_sat=None, **kw):
    """One step of Butcher's fifth-order Runge-Kutta method (6 stages: :data:`RK5_C`,
    :data:`RK5_A`, :data:`RK5_B`); returns ``(new_state, info_at_start)``.

    Per step it costs 1.5 times RK4, and its error falls as h^5: two steps per 0.05 s control
    period (12 right-hand sides) are more accurate than five RK4 steps (20) on the smooth closed
    loops of the registered tasks (``docs/accuracy.md``). With ``u_sat`` the right-hand side has
    a kink and both methods lose their order. ``u_ext`` and ``kw`` as for :func:`rk4_step`.
    """
    ks: list[State] = []
    info = None
    for i, (c, row) in enumerate(zip(RK5_C, RK5_A, strict=True)):
        x = state if i == 0 else _axpy(state, h, _combo(ks, row))
        k, inf = rates(x, agents, controller, _input_at(u_ext, c * h), u_sat, **kw)
        if i == 0:
            info = inf
        ks.append(k)
    new = State(*(x + (h / 90.0) * s for x, s in zip(state, _combo(ks, RK5_B), strict=True)))
    return new, info


def euler_step(state: State, h: float, agents, controller, u_ext=None, u_sat=None, **kw):
    """Semi-implicit (symplectic) Euler: momentum first, then position with the new momentum."""
    k, info = rates(state, agents, controller, _input_at(u_ext, 0.0), u_sat, **kw)
    p = state.p + h * k.p
    v = p / agents.m[..., None]
    v[..., agents.planar, 2] = 0.0
    q = state.q + h * v
    new = State(q, p, state.theta + h * k.theta, state.acc + h * k.acc)
    return new, info


STEPPERS = {"rk4": rk4_step, "euler": euler_step, "rk5": rk5_step}


def step(state: State, h: float, agents, controller, u_ext=None, u_sat=None, method: str = "rk4",
         **kw):
    """One integrator step with ``method`` in :data:`METHODS` (``kw`` as for :func:`rates`)."""
    try:
        stepper = STEPPERS[method]
    except KeyError:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}") from None
    return stepper(state, h, agents, controller, u_ext, u_sat, **kw)
