"""The closed loop's packed arguments (:class:`CompiledLoop`) and the integrator that picks a
layout by batch size (:func:`integrate`), the compiled twin of
:mod:`formation_env.core.integrate`.

It computes exactly what :func:`~formation_env.core.integrate.rk4_step` /
:func:`~formation_env.core.integrate.euler_step` compute (tests check agreement to rounding), but
loops over batch, stages, agents and edges in machine code, so many small steps cost
microseconds instead of milliseconds. Install the ``fast`` extra (``numba``) to use it; without
it :func:`~formation_env.compiled.jit.available` is ``False`` and callers fall back to the numpy path.

Damping models are passed as integer codes (:data:`DAMPING_CODE`), controllers as their
:meth:`~formation_env.core.controllers.Controller.compiled` form (a law code and its arrays); a
controller without one has no compiled path.

The integrator comes in two layouts with the same numbers bit for bit (``tests/test_soa.py``):
:func:`~.rows.integrate_rows` steps one episode after the other in the batch's (B, N, 3) layout (small
batches, single envs); :func:`~.lanes.integrate_lanes` holds chunks of :data:`~.lanes.LANES` episodes with the
episode index innermost, so its loops compile to vector instructions (batches from
:data:`LANES_MIN_BATCH` episodes on). :func:`integrate` picks one by batch size.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..core.controllers import CompiledForm, Controller
from ..core.params import AgentParams, Formation
from .jit import _njit, _own, available
from .lanes import integrate_lanes
from .rows import integrate_rows
from .threads import run_split

DAMPING_CODE = {"paper": 0, "quadratic": 1, "linear": 2, "none": 3}
"""The kernels' integer code of each damping model of :data:`~formation_env.core.params.DAMPING_MODELS`."""
METHOD_CODE = {"rk4": 0, "euler": 1, "rk5": 2}
"""The kernels' integer code of each integrator method."""


def use_compiled(backend: str, controller: Controller | None, option: str = "controller") -> bool:
    """Whether ``backend`` (``"auto"``, ``"numba"`` or ``"numpy"``) runs ``controller`` on the
    compiled path.

    ``"numba"`` raises ``ImportError`` without numba, and ``ValueError`` naming the controller
    and ``option`` (the argument that chose it) when the controller has no
    :meth:`~formation_env.core.controllers.Controller.compiled` form. ``"auto"`` takes the
    compiled path when numba is installed and the controller has a compiled form; without one it
    warns once, naming the controller, and takes the numpy path.
    """
    compiled = controller is None or controller.compiled() is not None
    if backend == "numba":
        if not available():
            raise ImportError("backend='numba' needs numba (a core dependency): pip install numba")
        if not compiled:
            raise ValueError(f"{option}={controller.name!r} ({type(controller).__name__}) has no "
                             "compiled form, so backend='numba' cannot run it; use "
                             "backend='auto' or backend='numpy'")
        return True
    if backend != "auto" or not available():
        return False
    if not compiled:
        import warnings

        warnings.warn(f"{option}={controller.name!r} ({type(controller).__name__}) has no compiled "
                      "form; it runs on the numpy path (slower than the compiled one)",
                      RuntimeWarning, stacklevel=3)
    return compiled


# -- packed arguments ----------------------------------------------------------------------------
# numba's dispatcher unboxes every array argument of a call from Python (~60 ns each: with the
# ~60 arrays of a control period, more than its arithmetic for a small formation), so the kernels
# take their constant arrays stacked by the index they run over, built once (CompiledLoop.packed,
# Observer.packed), and name the rows first thing. Per-episode arrays come first (run_split
# slices them for the thread pool; the claimed drivers of compiled/period.py take chunks of them).

PLANT_VEC = ("g", "R_d", "cg", "cc", "cRd", "gamma", "k_v")
"""Rows of CompiledLoop's (7, N, 3) pack: the plant's gravity and damping injection, then the
controller's gravity, damping, injection, adaptation gains and velocity gains (the arguments of
:func:`integrate` by these names)."""
PLANT_SCALAR = ("cm", "usat")
"""Rows of CompiledLoop's (2, N) pack: the controller's masses, the saturation limits."""


@_njit
def integrate(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
              n_steps, h, method, apply, rot, inv_tau,
              planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat, lanes_min):
    """Advance a batch (B, N, 3) in place by ``n_steps`` steps of size ``h``: the arguments of
    :func:`~formation_env.compiled.rows.integrate_rows`, then ``lanes_min``: batches of at least
    this many episodes run on
    :func:`~formation_env.compiled.lanes.integrate_lanes` (the same numbers, vectorised over episodes), smaller ones on
    :func:`~formation_env.compiled.rows.integrate_rows` (:class:`CompiledLoop` sets it from :data:`LANES_MIN_BATCH` and
    :data:`LANES_MAX_AGENTS`)."""
    if q.shape[0] >= lanes_min:
        integrate_lanes(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                        n_steps, h, method, apply, rot, inv_tau,
                        planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat)
    else:
        integrate_rows(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                       n_steps, h, method, apply, rot, inv_tau,
                       planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat)



LANES_MIN_BATCH = 4
"""Batches of at least this many episodes are integrated by
:func:`~formation_env.compiled.lanes.integrate_lanes` (below,
:func:`~formation_env.compiled.rows.integrate_rows`, which is as fast or faster there). Read when
a :class:`CompiledLoop` is
built."""
LANES_MAX_AGENTS = 128
"""Formations of more agents are always integrated by :func:`~formation_env.compiled.rows.integrate_rows`:
:func:`~formation_env.compiled.lanes.integrate_lanes` keeps ~11 kB of scratch per agent, which no
longer fits in cache."""


class LoopPack(NamedTuple):
    """The constant arguments of :func:`integrate` after ``inv_tau``, by their parameter names
    (``CompiledLoop.packed``; ``tests/test_compiled_period.py`` holds the names to the
    signature). A tuple: ``integrate(..., *pack)`` passes them in order."""

    planar: np.ndarray
    vec: np.ndarray
    scal: np.ndarray
    edge_idx: np.ndarray
    edge_val: np.ndarray
    damp: int
    kind: int
    creg: int
    ell: int
    has_sat: bool
    lanes_min: int


class CompiledLoop:
    """Packs a plant and a controller into the arrays :func:`integrate` takes.

    ``controller=None`` means no feedback (only the external input acts). A controller whose
    :meth:`~formation_env.core.controllers.Controller.compiled` is ``None`` raises ``TypeError``
    (see :func:`use_compiled`).
    """

    def __init__(self, agents: AgentParams, formation: Formation, controller: Controller | None,
                 u_sat=None):
        n = agents.n_agents
        self.n_agents = n
        f64 = np.float64
        self.m = _own(agents.m, f64)
        self.c = _own(agents.c, f64)
        self.planar = _own(agents.planar)
        self.g = _own(agents.g, f64)
        self.R_d = _own(agents.R_d, f64)
        self.damp = DAMPING_CODE[agents.damping]
        model = agents if controller is None else controller.model
        form = CompiledForm(kind=0) if controller is None else controller.compiled()
        if form is None:
            raise TypeError(f"no compiled form for controller {type(controller).__name__} "
                            f"({controller.name!r}); run it on the numpy path")
        gamma = np.ones((n, 3)) if form.gamma is None else _own(form.gamma, f64)
        k_v = _own(model.R_d if form.k_v is None else np.broadcast_to(form.k_v, (n, 3)), f64)
        creg = DAMPING_CODE[model.damping if form.regressor is None else form.regressor]
        if controller is not None:
            formation = controller.formation
        self.ctrl = (int(form.kind), _own(model.m, f64), _own(model.g, f64),
                     _own(model.c, f64), _own(model.R_d, f64),
                     creg, gamma, k_v)
        e = formation.edges
        self.edges = (_own(e[:, 0]), _own(e[:, 1]),
                      _own(formation.d, f64),
                      _own(formation.K, f64), int(formation.ell))
        self._zero_cache: dict[int, np.ndarray] = {}
        self.has_sat = u_sat is not None
        self.usat = (_own(np.broadcast_to(np.asarray(u_sat, f64), (n,)))
                     if u_sat is not None else np.zeros(n))
        # the same arrays packed for integrate (see PLANT_VEC, PLANT_SCALAR)
        kind, cm, cg, cc, cRd, creg, gamma, k_v = self.ctrl
        ei, ej, d, K, ell = self.edges
        # batches from this size on take the vectorised integrator (never, for formations too
        # large for its scratch to stay in cache)
        self.lanes_min = (int(LANES_MIN_BATCH) if n <= LANES_MAX_AGENTS
                          else np.iinfo(np.int64).max)
        self.packed = LoopPack(
            self.planar, _own(np.stack([self.g, self.R_d, cg, cc, cRd, gamma, k_v])),
            _own(np.stack([cm, self.usat])), _own(np.stack([ei, ej])), _own(np.stack([d, K])),
            self.damp, kind, creg, ell, self.has_sat, self.lanes_min)

    def _zeros(self, nb: int) -> np.ndarray:
        z = self._zero_cache.get(nb)
        if z is None:
            z = self._zero_cache[nb] = np.zeros((nb, self.n_agents))
        return z

    def advance(self, q, p, theta, acc, n_steps: int, h: float, method: str = "rk4", u_ext=None,
                *, m=None, c=None, yaw=None, apply_controller: bool = True, u_lag=None,
                tau: float = 0.0):
        """Advance (B, N, 3) arrays in place; returns ``(u, lam, u_ref)`` at the start.

        ``m`` (B, N) and ``c`` (B, N, 3) override the plant's masses and damping coefficients per
        batch element; ``yaw`` (B, N) turns each agent's damping axes (body frame). ``tau > 0``:
        ``u_ext`` is the command of a first-order actuator whose output starts at ``u_lag``.
        """
        nb = q.shape[0]
        n = self.n_agents
        if u_ext is None:
            u_ext = np.zeros_like(q)
        m = self.m if m is None else m
        if m.shape != (nb, n):
            m = np.broadcast_to(m, (nb, n)).copy()  # writable C arrays: one compiled signature
        c = self.c if c is None else c
        if c.shape != (nb, n, 3):
            c = np.broadcast_to(c, (nb, n, 3)).copy()
        rot = yaw is not None
        if rot:
            yaw = np.broadcast_to(yaw, (nb, n))
            cy, sy = np.cos(yaw), np.sin(yaw)
        else:
            cy = sy = self._zeros(nb)
        u0 = np.empty_like(q)
        ur0 = np.empty_like(q)
        lam0 = np.empty(q.shape[:2])
        inv_tau = 1.0 / tau if tau > 0 else 0.0
        if u_lag is None:
            u_lag = u_ext
        run_split(integrate, (q, p, theta, acc, u_ext, m, c, cy, sy, u0, ur0, lam0, u_lag),
                  (int(n_steps), float(h), METHOD_CODE[method], bool(apply_controller), rot,
                   inv_tau, *self.packed))
        return u0, lam0, ur0

