"""Compiled closed-loop integrator (numba), the fast path of :mod:`formation_env.core.integrate`.

It computes exactly what :func:`~formation_env.core.integrate.rk4_step` /
:func:`~formation_env.core.integrate.euler_step` compute (tests check agreement to rounding), but
loops over batch, stages, agents and edges in machine code, so many small steps cost
microseconds instead of milliseconds. Install the ``fast`` extra (``numba``) to use it; without
it :func:`available` is ``False`` and callers fall back to the numpy path.

Damping models and controllers are passed as integer codes (:data:`DAMPING_CODE`,
:data:`CONTROLLER_CODE`).
"""

from __future__ import annotations

import numpy as np

from .controllers import Adaptive, Controller, Gradient, IdaPbc, ZeroController
from .params import AgentParams, Formation

DAMPING_CODE = {"paper": 0, "quadratic": 1, "linear": 2, "none": 3}
CONTROLLER_CODE = {"zero": 0, "ida-pbc": 1, "adaptive": 2, "gradient": 3}
METHOD_CODE = {"rk4": 0, "euler": 1}

try:  # pragma: no cover - exercised when numba is installed
    import numba as _nb

    _njit = _nb.njit(cache=True, nogil=True)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def _njit(f):
        return f


def available() -> bool:
    """True when numba is installed and the compiled path can be used."""
    return HAVE_NUMBA


@_njit
def _xi(v, model):
    if model == 0:
        return v
    if model == 1:
        return abs(v)
    if model == 2:
        return 1.0
    return 0.0


@_njit
def _deriv(q, p, th, uext, m, planar, g, c, R_d, damp, kind, cm, cg, cc, cRd, creg, gamma,
           k_v, ei, ej, d, K, ell, usat, has_sat, dq, dp, dth, dacc, u_out, lam_out, grad):
    """Derivatives of one batch element; fills dq, dp, dth (N,3), dacc (3,), u_out, lam_out."""
    n = q.shape[0]
    ne = ei.shape[0]
    for a in range(n):
        for x in range(3):
            grad[a, x] = 0.0
    if kind != 0:
        for k in range(ne):
            i = ei[k]
            j = ej[k]
            z0 = q[i, 0] - q[j, 0]
            z1 = q[i, 1] - q[j, 1]
            z2 = q[i, 2] - q[j, 2]
            r2 = z0 * z0 + z1 * z1 + z2 * z2
            if ell == 2:
                coef = K[k] * (r2 - d[k] * d[k])
            else:
                r = np.sqrt(r2)
                coef = K[k] * (r**ell - d[k] ** ell) * r ** (ell - 2)
            grad[i, 0] += coef * z0
            grad[i, 1] += coef * z1
            grad[i, 2] += coef * z2
            grad[j, 0] -= coef * z0
            grad[j, 1] -= coef * z1
            grad[j, 2] -= coef * z2
    a_rd = 0.0
    a_r = 0.0
    a_u = 0.0
    for a in range(n):
        nfree = 2 if planar[a] else 3
        # controller, from the measured velocity
        for x in range(3):
            v = p[a, x] / m[a]
            if planar[a] and x == 2:
                v = 0.0
            if kind == 1:
                u = cm[a] * cg[a, x] + (cc[a, x] * _xi(v, creg) - cRd[a, x]) * v - grad[a, x]
                dth[a, x] = 0.0
            elif kind == 2:
                xv = _xi(v, creg)
                u = cm[a] * cg[a, x] + (th[a, x] * xv - cRd[a, x]) * v - grad[a, x]
                dth[a, x] = -gamma[a, x] * xv * v * v
            elif kind == 3:
                u = cm[a] * cg[a, x] - k_v[a, x] * v - grad[a, x]
                dth[a, x] = 0.0
            else:
                u = 0.0
                dth[a, x] = 0.0
            u_out[a, x] = u + uext[a, x]
        if has_sat:
            nrm2 = 0.0
            for x in range(nfree):
                nrm2 += u_out[a, x] * u_out[a, x]
            nrm = np.sqrt(nrm2)
            if nrm > usat[a]:
                s = usat[a] / nrm
                for x in range(nfree):
                    u_out[a, x] *= s
        # plant
        for x in range(3):
            v = p[a, x] / m[a]
            if planar[a] and x == 2:
                v = 0.0
            rv = c[a, x] * _xi(v, damp) * v
            f = u_out[a, x] - m[a] * g[a, x] - rv
            if planar[a] and x == 2:
                lam_out[a] = -f
                f = 0.0
            dq[a, x] = v
            dp[a, x] = f
            a_rd += v * R_d[a, x] * v
            a_r += v * rv
            if x < nfree:
                a_u += u_out[a, x] * u_out[a, x]
        if not planar[a]:
            lam_out[a] = 0.0
    dacc[0] = a_rd
    dacc[1] = a_r
    dacc[2] = a_u


@_njit
def integrate(q, p, th, acc, n_steps, h, method, uext, m, planar, g, c, R_d, damp, kind, cm, cg,
              cc, cRd, creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, u_first, lam_first):
    """Advance a batch (B, N, 3) in place by ``n_steps`` steps of size ``h``.

    ``u_first``/``lam_first`` (B, N, 3)/(B, N) receive the input and constraint force at the
    start of the first step.
    """
    nb = q.shape[0]
    n = q.shape[1]
    grad = np.empty((n, 3))
    k1q = np.empty((n, 3))
    k1p = np.empty((n, 3))
    k1t = np.empty((n, 3))
    k1a = np.empty(3)
    kq = np.empty((n, 3))
    kp = np.empty((n, 3))
    kt = np.empty((n, 3))
    ka = np.empty(3)
    qs = np.empty((n, 3))
    ps = np.empty((n, 3))
    ts = np.empty((n, 3))
    sq = np.empty((n, 3))
    sp = np.empty((n, 3))
    st = np.empty((n, 3))
    uu = np.empty((n, 3))
    ll = np.empty(n)
    for b in range(nb):
        for s in range(n_steps):
            _deriv(q[b], p[b], th[b], uext[b], m, planar, g, c, R_d, damp, kind, cm, cg, cc, cRd,
                   creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, k1q, k1p, k1t, k1a,
                   uu, ll, grad)
            if s == 0:
                u_first[b] = uu
                lam_first[b] = ll
            if method == 1:  # semi-implicit Euler
                for a in range(n):
                    for x in range(3):
                        p[b, a, x] += h * k1p[a, x]
                        v = p[b, a, x] / m[a]
                        if planar[a] and x == 2:
                            v = 0.0
                        q[b, a, x] += h * v
                        th[b, a, x] += h * k1t[a, x]
                for x in range(3):
                    acc[b, x] += h * k1a[x]
                continue
            # accumulate the RK4 combination in (sq, sp, st) as increments
            for a in range(n):
                for x in range(3):
                    sq[a, x] = k1q[a, x]
                    sp[a, x] = k1p[a, x]
                    st[a, x] = k1t[a, x]
            sa0 = k1a[0]
            sa1 = k1a[1]
            sa2 = k1a[2]
            for stage in range(3):
                w = 0.5 * h if stage < 2 else h
                src_q = k1q if stage == 0 else kq
                src_p = k1p if stage == 0 else kp
                src_t = k1t if stage == 0 else kt
                for a in range(n):
                    for x in range(3):
                        qs[a, x] = q[b, a, x] + w * src_q[a, x]
                        ps[a, x] = p[b, a, x] + w * src_p[a, x]
                        ts[a, x] = th[b, a, x] + w * src_t[a, x]
                _deriv(qs, ps, ts, uext[b], m, planar, g, c, R_d, damp, kind, cm, cg, cc, cRd,
                       creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, kq, kp, kt, ka, uu,
                       ll, grad)
                wt = 2.0 if stage < 2 else 1.0
                for a in range(n):
                    for x in range(3):
                        sq[a, x] += wt * kq[a, x]
                        sp[a, x] += wt * kp[a, x]
                        st[a, x] += wt * kt[a, x]
                sa0 += wt * ka[0]
                sa1 += wt * ka[1]
                sa2 += wt * ka[2]
            for a in range(n):
                for x in range(3):
                    q[b, a, x] += (h / 6.0) * sq[a, x]
                    p[b, a, x] += (h / 6.0) * sp[a, x]
                    th[b, a, x] += (h / 6.0) * st[a, x]
            acc[b, 0] += (h / 6.0) * sa0
            acc[b, 1] += (h / 6.0) * sa1
            acc[b, 2] += (h / 6.0) * sa2


class CompiledLoop:
    """Packs a plant and a controller into the arrays :func:`integrate` takes.

    ``controller=None`` means no feedback (only the external input acts).
    """

    def __init__(self, agents: AgentParams, formation: Formation, controller: Controller | None,
                 u_sat=None):
        n = agents.n_agents
        self.n_agents = n
        f64 = np.float64
        self.plant = (np.ascontiguousarray(agents.m, f64), np.ascontiguousarray(agents.planar),
                      np.ascontiguousarray(agents.g, f64), np.ascontiguousarray(agents.c, f64),
                      np.ascontiguousarray(agents.R_d, f64), DAMPING_CODE[agents.damping])
        model = agents if controller is None else controller.model
        gamma = np.ones((n, 3))
        k_v = np.ascontiguousarray(model.R_d, f64)
        creg = DAMPING_CODE[model.damping]
        if controller is None or isinstance(controller, ZeroController):
            kind = 0
        elif isinstance(controller, Adaptive):
            kind = 2
            gamma = np.ascontiguousarray(controller.gamma, f64)
            creg = DAMPING_CODE[controller.regressor]
        elif isinstance(controller, IdaPbc):
            kind = 1
        elif isinstance(controller, Gradient):
            kind = 3
            k_v = np.ascontiguousarray(np.broadcast_to(controller.k_v, (n, 3)), f64)
        else:
            raise TypeError(f"no compiled form for controller {type(controller).__name__}")
        if controller is not None and controller.formation is not formation:
            formation = controller.formation
        self.ctrl = (kind, np.ascontiguousarray(model.m, f64), np.ascontiguousarray(model.g, f64),
                     np.ascontiguousarray(model.c, f64), np.ascontiguousarray(model.R_d, f64),
                     creg, gamma, k_v)
        e = formation.edges
        self.edges = (np.ascontiguousarray(e[:, 0]), np.ascontiguousarray(e[:, 1]),
                      np.ascontiguousarray(formation.d, f64), np.ascontiguousarray(formation.K, f64),
                      int(formation.ell))
        self.has_sat = u_sat is not None
        self.usat = (np.ascontiguousarray(np.broadcast_to(np.asarray(u_sat, f64), (n,)))
                     if u_sat is not None else np.zeros(n))

    def advance(self, q, p, theta, acc, n_steps: int, h: float, method: str = "rk4", u_ext=None):
        """Advance (B, N, 3) arrays in place; returns ``(u, lam)`` at the start."""
        nb = q.shape[0]
        if u_ext is None:
            u_ext = np.zeros_like(q)
        u0 = np.empty_like(q)
        lam0 = np.empty(q.shape[:2])
        integrate(q, p, theta, acc, int(n_steps), float(h), METHOD_CODE[method], u_ext,
                  *self.plant, *self.ctrl, *self.edges, self.usat, self.has_sat, u0, lam0)
        assert u0.shape[0] == nb
        return u0, lam0
