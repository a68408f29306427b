"""Closed-loop simulation of a scenario under one controller, recorded as a :class:`Trajectory`."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..compiled.loop import CompiledLoop, use_compiled
from .controllers import Adaptive, Controller, make_controller
from .dynamics import EdgeOps, distance_errors, hamiltonian, kinetic_energy, spring_energy
from .integrate import METHODS, State, StepInfo, step
from .params import Scenario, check_initial_state

DEFAULT_DT = 5e-5
"""Default integrator step (s) of :func:`simulate`. RK4 at this step agrees with DOP853
(rtol 1e-11) to < 1e-6 in position over 30 s on the paper's scenario for every controller and
damping model whose solution exists (see ``tests/test_physics.py``); the adaptive run with
``paper`` damping is the one that needs it, as it amplifies perturbations ~1e5-fold in its
first seconds. With the compiled integrator 30 s take about a second."""

BACKENDS = ("auto", "numba", "numpy")


class SimulationDiverged(RuntimeError):
    """The closed-loop state stopped being finite."""


def _use_numba(backend: str, controller: Controller | None = None) -> bool:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return use_compiled(backend, controller, "controller")


@dataclass
class Trajectory:
    """Recorded closed-loop trajectory (T samples, N agents, E edges; leading batch dims allowed).

    Attributes
    ----------
    t : (T,) time, s
    q, p : (..., T, N, 3) positions (m) and momenta (kg m/s)
    e : (..., T, E) distance errors :math:`e_k = \\|z_k\\|^\\ell - d_k^\\ell`
    dist_err : (..., T, E) :math:`\\|z_k\\| - d_k` in m
    lam : (..., T, N) constraint force :math:`\\lambda_i` on planar agents, N
    u : (..., T, N, 3) total input, N
    V : (..., T) Lyapunov function :math:`\\sum \\|p_i\\|^2/2m_i + H_s\\ (+ \\sum (\\theta-\\theta^*)^2/2\\gamma)`
    H : (..., T) plant Hamiltonian (kinetic + gravity potential)
    dissipated : (..., T) :math:`\\int_0^t \\sum_i v_i^\\top R_{di} v_i\\,ds`
    effort : (..., T) :math:`\\int_0^t \\sum_i \\|u_i\\|^2 ds` on actuated coordinates
    theta : (..., T, N, 3) adaptive estimate (adaptive controller only, else None)
    """

    t: np.ndarray
    q: np.ndarray
    p: np.ndarray
    e: np.ndarray
    dist_err: np.ndarray
    lam: np.ndarray
    u: np.ndarray
    V: np.ndarray
    H: np.ndarray
    dissipated: np.ndarray
    effort: np.ndarray
    theta: np.ndarray | None = None

    def save(self, path) -> None:
        """Write every array to an ``.npz`` file (``theta`` only when present)."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


def lyapunov(q, p, theta, scenario: Scenario, controller: Controller, ops: EdgeOps | None = None):
    """:math:`V = \\sum_i \\|p_i\\|^2/(2m_i) + H_s + \\sum_{ij} (\\theta_{ij}-\\theta^*_{ij})^2/(2\\gamma_{ij})`.

    The last term is there for the adaptive controller only, with :math:`\\theta^* = c` (the plant's
    true coefficients).
    """
    ops = ops or EdgeOps(scenario.formation.edges, scenario.n_agents)
    V = kinetic_energy(p, scenario.agents.m) + spring_energy(q, controller.formation, ops)
    if isinstance(controller, Adaptive):
        dth = theta - scenario.agents.c
        V = V + np.sum(dth * dth / (2.0 * controller.gamma), axis=(-2, -1))
    return V


def simulate(
    scenario: Scenario,
    controller: str | Controller = "ida-pbc",
    *,
    t_final: float = 30.0,
    dt: float = DEFAULT_DT,
    method: str = "rk4",
    record_dt: float | None = 0.01,
    q0: np.ndarray | None = None,
    p0: np.ndarray | None = None,
    u_sat=None,
    progress: bool = False,
    backend: str = "auto",
    **controller_kwargs,
) -> Trajectory:
    """Integrate the closed loop from ``(q0, p0)`` (default: the scenario's) for ``t_final`` s.

    Parameters
    ----------
    controller : str or Controller
        A name from :data:`~formation_env.core.controllers.CONTROLLERS` (built with the
        scenario's own parameters: known damping) or a controller object.
    dt : float
        Integrator step, s. The controller is evaluated inside every stage.
    method : ``"rk4"``, ``"rk5"`` (Butcher's fifth order) or ``"euler"`` (semi-implicit).
    record_dt : float or None
        Sampling period of the record (a multiple of ``dt``; None records every step).
    q0, p0 : (..., N, 3), optional
        Initial condition; leading dims simulate a batch.
    progress : bool
        Show a tqdm progress bar (needs ``tqdm``).
    backend : ``"auto"``, ``"numba"`` or ``"numpy"``
        ``"auto"`` uses the compiled integrator when numba is installed. Both give the same
        numbers to rounding.

    Raises
    ------
    SimulationDiverged
        When the state stops being finite (finite-time escape).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not (np.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be > 0, got {t_final}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be > 0, got {dt}")
    if record_dt is not None and not (np.isfinite(record_dt) and record_dt > 0):
        raise ValueError(f"record_dt must be None or a finite number > 0, got {record_dt}")
    agents = scenario.agents
    if isinstance(controller, str):
        controller = make_controller(controller, scenario.formation, agents, **controller_kwargs)
    q = scenario.q0 if q0 is None else q0
    p = scenario.p0 if p0 is None else p0
    if p0 is None and q0 is not None:
        p = np.broadcast_to(scenario.p0, np.shape(q0))
    q, p = check_initial_state(agents, q, p)
    n_steps = int(round(t_final / dt))
    every = 1 if record_dt is None else max(1, int(round(record_dt / dt)))
    if every > n_steps:
        raise ValueError(f"record_dt must be at most t_final ({t_final:g} s, {n_steps} steps of "
                         f"dt = {dt:g} s), got {record_dt:g}")
    theta0 = np.broadcast_to(
        controller.theta0 if isinstance(controller, Adaptive) else np.zeros((agents.n_agents, 3)),
        q.shape,
    ).copy()
    state = State(q.copy(), p.copy(), theta0, np.zeros(q.shape[:-2] + (3,)))
    ops = EdgeOps(scenario.formation.edges, agents.n_agents)

    rec: dict[str, list] = {k: [] for k in ("t", "q", "p", "theta", "acc", "u", "lam")}
    use_numba = _use_numba(backend, controller)
    lead = q.shape[:-2]
    if use_numba:
        loop = CompiledLoop(agents, scenario.formation, controller, u_sat)
        flat = [np.ascontiguousarray(a.reshape((-1,) + a.shape[len(lead):])) for a in state]
        state = State(*flat)

    def advance(st: State, n: int):
        """Advance ``n`` steps; return the new state and the (u, lam) at its start."""
        if use_numba:
            st = State(*(a.copy() for a in st))
            u, lam, ur = loop.advance(st.q, st.p, st.theta, st.acc, n, dt, method)
            return st, StepInfo(*(a.reshape(lead + a.shape[1:]) for a in (u, lam, ur)))
        info = None
        for _ in range(n):
            st, inf = step(st, dt, agents, controller, None, u_sat, method)
            info = info or inf
        return st, info

    def unflat(a):
        return a.reshape(lead + a.shape[1:]) if use_numba else a

    n_chunks, rest = divmod(n_steps, every)
    chunks = [every] * n_chunks + ([rest] if rest else [])
    if progress:
        from tqdm.auto import tqdm

        chunks = tqdm(chunks, desc=f"{scenario.name}/{controller.name}", unit="sample",
                      mininterval=0.5, leave=False)
    k = 0
    for n in chunks:
        new, info = advance(state, n)
        if n == every:
            rec["t"].append(k * dt)
            for name, a in zip(("q", "p", "theta", "acc"), state, strict=True):
                rec[name].append(unflat(a))
            rec["u"].append(info.u)
            rec["lam"].append(info.lam)
        state = new
        k += n
        if not all(np.all(np.isfinite(a)) for a in state):
            raise SimulationDiverged(
                f"{scenario.name}/{controller.name}: the state became non-finite before "
                f"t = {k * dt:g} s (damping {agents.damping!r}"
                + (": this model is not passive, and a controller that does not cancel it can "
                   "let the velocity escape in finite time)" if agents.damping == "paper" else ")")
            )
    if n_steps % every == 0:
        # final sample, with the input at the final state
        _, info = advance(state, 1)
        rec["t"].append(n_steps * dt)
        for name, a in zip(("q", "p", "theta", "acc"), state, strict=True):
            rec[name].append(unflat(a))
        rec["u"].append(info.u)
        rec["lam"].append(info.lam)

    ax = q.ndim - 2  # insert the time axis after the batch dims
    stack = {k: np.stack(v, axis=ax) if k != "t" else np.asarray(v) for k, v in rec.items()}
    Q, P, TH, ACC = stack["q"], stack["p"], stack["theta"], stack["acc"]
    e = distance_errors(Q, scenario.formation, ops)
    dist = np.sqrt(np.sum(ops.gather(Q) ** 2, axis=-1)) - scenario.formation.d
    return Trajectory(
        t=stack["t"],
        q=Q,
        p=P,
        e=e,
        dist_err=dist,
        lam=stack["lam"],
        u=stack["u"],
        V=lyapunov(Q, P, TH, scenario, controller, ops),
        H=hamiltonian(Q, P, agents),
        dissipated=ACC[..., 0],
        effort=ACC[..., 2],
        theta=TH if isinstance(controller, Adaptive) else None,
    )


def settling_time(t: np.ndarray, signal: np.ndarray, frac: float = 0.01) -> float:
    """First time after which ``|signal|`` stays below ``frac * max|signal|`` (all components).

    ``signal`` has time as its first axis; returns ``inf`` if it never settles.
    """
    s = np.abs(np.asarray(signal)).reshape(len(t), -1).max(axis=1)
    thresh = frac * s.max()
    above = np.flatnonzero(s > thresh)
    if above.size == 0:
        return float(t[0])
    if above[-1] == len(t) - 1:
        return float("inf")
    return float(t[above[-1] + 1])
