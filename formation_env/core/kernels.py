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
           k_v, ei, ej, d, K, ell, usat, has_sat, apply, rot, cy, sy, dq, dp, dth, dacc, u_out,
           uref_out, lam_out, grad):
    """Derivatives of one batch element (see :func:`formation_env.core.integrate.rates`).

    ``m`` (N,), ``c`` (N, 3) are this element's plant parameters; ``cy``, ``sy`` (N,) the cosine
    and sine of each agent's yaw (used when ``rot``).
    """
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
    v = np.empty(3)
    vb = np.empty(3)
    ub = np.empty(3)
    rb = np.empty(3)
    for a in range(n):
        nfree = 2 if planar[a] else 3
        for x in range(3):
            v[x] = p[a, x] / m[a]
        if planar[a]:
            v[2] = 0.0
        if rot:
            vb[0] = cy[a] * v[0] + sy[a] * v[1]
            vb[1] = -sy[a] * v[0] + cy[a] * v[1]
            vb[2] = v[2]
        else:
            for x in range(3):
                vb[x] = v[x]
        # controller: body-axis terms ub, then gravity compensation and springs
        for x in range(3):
            if kind == 1:
                ub[x] = (cc[a, x] * _xi(vb[x], creg) - cRd[a, x]) * vb[x]
                dth[a, x] = 0.0
            elif kind == 2:
                xv = _xi(vb[x], creg)
                ub[x] = (th[a, x] * xv - cRd[a, x]) * vb[x]
                dth[a, x] = -gamma[a, x] * xv * vb[x] * vb[x]
            elif kind == 3:
                ub[x] = -k_v[a, x] * vb[x]
                dth[a, x] = 0.0
            else:
                ub[x] = 0.0
                dth[a, x] = 0.0
            rb[x] = c[a, x] * _xi(vb[x], damp) * vb[x]
        if rot:
            u0 = cy[a] * ub[0] - sy[a] * ub[1]
            u1 = sy[a] * ub[0] + cy[a] * ub[1]
            ub[0] = u0
            ub[1] = u1
            r0 = cy[a] * rb[0] - sy[a] * rb[1]
            r1 = sy[a] * rb[0] + cy[a] * rb[1]
            rb[0] = r0
            rb[1] = r1
        for x in range(3):
            if kind != 0:
                uref_out[a, x] = cm[a] * cg[a, x] + ub[x] - grad[a, x]
            else:
                uref_out[a, x] = 0.0
            if apply:
                u_out[a, x] = uref_out[a, x] + uext[a, x]
            else:
                u_out[a, x] = uext[a, x]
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
            f = u_out[a, x] - m[a] * g[a, x] - rb[x]
            if planar[a] and x == 2:
                lam_out[a] = -f
                f = 0.0
            dq[a, x] = v[x]
            dp[a, x] = f
            a_rd += v[x] * R_d[a, x] * v[x]
            a_r += v[x] * rb[x]
            if x < nfree:
                a_u += u_out[a, x] * u_out[a, x]
        if not planar[a]:
            lam_out[a] = 0.0
    dacc[0] = a_rd
    dacc[1] = a_r
    dacc[2] = a_u


@_njit
def integrate(q, p, th, acc, n_steps, h, method, uext, m, planar, g, c, R_d, damp, kind, cm, cg,
              cc, cRd, creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, apply, rot, cy, sy,
              u_first, uref_first, lam_first):
    """Advance a batch (B, N, 3) in place by ``n_steps`` steps of size ``h``.

    ``m`` (B, N) and ``c`` (B, N, 3) are per element, ``cy``/``sy`` (B, N). ``u_first``,
    ``uref_first`` (B, N, 3) and ``lam_first`` (B, N) receive the input, the controller's force
    and the constraint force at the start of the first step (``n_steps=0`` only evaluates them).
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
    ur = np.empty((n, 3))
    ll = np.empty(n)
    for b in range(nb):
        mb = m[b]
        cb = c[b]
        if n_steps == 0:  # evaluate only
            _deriv(q[b], p[b], th[b], uext[b], mb, planar, g, cb, R_d, damp, kind, cm, cg, cc,
                   cRd, creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, apply, rot, cy[b],
                   sy[b], k1q, k1p, k1t, k1a, uu, ur, ll, grad)
            u_first[b] = uu
            uref_first[b] = ur
            lam_first[b] = ll
        for s in range(n_steps):
            _deriv(q[b], p[b], th[b], uext[b], mb, planar, g, cb, R_d, damp, kind, cm, cg, cc,
                   cRd, creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, apply, rot, cy[b],
                   sy[b], k1q, k1p, k1t, k1a, uu, ur, ll, grad)
            if s == 0:
                u_first[b] = uu
                uref_first[b] = ur
                lam_first[b] = ll
            if method == 1:  # semi-implicit Euler
                for a in range(n):
                    for x in range(3):
                        p[b, a, x] += h * k1p[a, x]
                        v = p[b, a, x] / mb[a]
                        if planar[a] and x == 2:
                            v = 0.0
                        q[b, a, x] += h * v
                        th[b, a, x] += h * k1t[a, x]
                for x in range(3):
                    acc[b, x] += h * k1a[x]
                continue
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
                _deriv(qs, ps, ts, uext[b], mb, planar, g, cb, R_d, damp, kind, cm, cg, cc, cRd,
                       creg, gamma, k_v, ei, ej, d, K, ell, usat, has_sat, apply, rot, cy[b],
                       sy[b], kq, kp, kt, ka, uu, ur, ll, grad)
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
        self.m = np.ascontiguousarray(agents.m, f64)
        self.c = np.ascontiguousarray(agents.c, f64)
        self.planar = np.ascontiguousarray(agents.planar)
        self.g = np.ascontiguousarray(agents.g, f64)
        self.R_d = np.ascontiguousarray(agents.R_d, f64)
        self.damp = DAMPING_CODE[agents.damping]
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
        if controller is not None:
            formation = controller.formation
        self.ctrl = (kind, np.ascontiguousarray(model.m, f64), np.ascontiguousarray(model.g, f64),
                     np.ascontiguousarray(model.c, f64), np.ascontiguousarray(model.R_d, f64),
                     creg, gamma, k_v)
        e = formation.edges
        self.edges = (np.ascontiguousarray(e[:, 0]), np.ascontiguousarray(e[:, 1]),
                      np.ascontiguousarray(formation.d, f64),
                      np.ascontiguousarray(formation.K, f64), int(formation.ell))
        self.has_sat = u_sat is not None
        self.usat = (np.ascontiguousarray(np.broadcast_to(np.asarray(u_sat, f64), (n,)))
                     if u_sat is not None else np.zeros(n))

    def advance(self, q, p, theta, acc, n_steps: int, h: float, method: str = "rk4", u_ext=None,
                *, m=None, c=None, yaw=None, apply_controller: bool = True):
        """Advance (B, N, 3) arrays in place; returns ``(u, lam, u_ref)`` at the start.

        ``m`` (B, N) and ``c`` (B, N, 3) override the plant's masses and damping coefficients per
        batch element; ``yaw`` (B, N) turns each agent's damping axes (body frame).
        """
        nb = q.shape[0]
        n = self.n_agents
        if u_ext is None:
            u_ext = np.zeros_like(q)
        m = np.broadcast_to(self.m if m is None else m, (nb, n))
        c = np.broadcast_to(self.c if c is None else c, (nb, n, 3))
        rot = yaw is not None
        if rot:
            yaw = np.broadcast_to(yaw, (nb, n))
            cy, sy = np.cos(yaw), np.sin(yaw)
        else:
            cy = sy = np.zeros((1, 1))
            cy = np.broadcast_to(cy, (nb, n))
            sy = cy
        u0 = np.empty_like(q)
        ur0 = np.empty_like(q)
        lam0 = np.empty(q.shape[:2])
        integrate(q, p, theta, acc, int(n_steps), float(h), METHOD_CODE[method], u_ext, m,
                  self.planar, self.g, c, self.R_d, self.damp, *self.ctrl, *self.edges,
                  self.usat, self.has_sat, bool(apply_controller), rot, cy, sy, u0, ur0, lam0)
        return u0, lam0, ur0


@_njit
def observe_batch(q, p, theta, c, m, planar, cy, sy, rot, pair_i, pair_j, pair_d, pair_start,
                  n_free, obs_off, nv, nr, ei, ej, d, K, ell, gamma, adaptive, pi, pj,
                  g, obs, err_out, stats):
    """Observations and summaries of a batch after a step, in one pass.

    Writes each agent's own velocity and, per neighbour pair, the relative position and its
    distance error into ``obs`` (B, total) at ``obs_off[i]`` (noise ``nv`` (B, N, 3), ``nr``
    (B, P, 3) is added in the world frame first, then vectors are turned into the agent's frame).
    ``err_out`` (B, E) gets :math:`\\|z_k\\| - d_k`; ``stats`` (B, 5) gets [kinetic energy,
    H_s, estimate term of V, gravity potential, min distance over the pairs (pi, pj)].
    """
    nb = q.shape[0]
    n = q.shape[1]
    ne = ei.shape[0]
    for b in range(nb):
        kin = 0.0
        pot = 0.0
        est = 0.0
        for a in range(n):
            base = obs_off[a]
            vx = p[b, a, 0] / m[b, a] + nv[b, a, 0]
            vy = p[b, a, 1] / m[b, a] + nv[b, a, 1]
            vz = 0.0 if planar[a] else p[b, a, 2] / m[b, a] + nv[b, a, 2]
            if rot:
                ox = cy[b, a] * vx + sy[b, a] * vy
                oy = -sy[b, a] * vx + cy[b, a] * vy
            else:
                ox = vx
                oy = vy
            obs[b, base] = ox
            obs[b, base + 1] = oy
            if n_free[a] == 3:
                obs[b, base + 2] = vz
            off = base + n_free[a]
            for k in range(pair_start[a], pair_start[a + 1]):
                i = pair_i[k]
                j = pair_j[k]
                rx = q[b, j, 0] - q[b, i, 0] + nr[b, k, 0]
                ry = q[b, j, 1] - q[b, i, 1] + nr[b, k, 1]
                rz = q[b, j, 2] - q[b, i, 2] + nr[b, k, 2]
                if rot:
                    tx = cy[b, i] * rx + sy[b, i] * ry
                    ty = -sy[b, i] * rx + cy[b, i] * ry
                    rx = tx
                    ry = ty
                obs[b, off] = rx
                obs[b, off + 1] = ry
                obs[b, off + 2] = rz
                obs[b, off + 3] = np.sqrt(rx * rx + ry * ry + rz * rz) - pair_d[k]
                off += 4
            for x in range(3):
                kin += 0.5 * p[b, a, x] * p[b, a, x] / m[b, a]
                pot += m[b, a] * g[a, x] * q[b, a, x]
                if adaptive:
                    dth = theta[b, a, x] - c[b, a, x]
                    est += dth * dth / (2.0 * gamma[a, x])
        hs = 0.0
        for k in range(ne):
            z0 = q[b, ei[k], 0] - q[b, ej[k], 0]
            z1 = q[b, ei[k], 1] - q[b, ej[k], 1]
            z2 = q[b, ei[k], 2] - q[b, ej[k], 2]
            r = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
            err_out[b, k] = r - d[k]
            e = r**ell - d[k] ** ell
            hs += K[k] * e * e
        dmin = np.inf
        for k in range(pi.shape[0]):
            z0 = q[b, pi[k], 0] - q[b, pj[k], 0]
            z1 = q[b, pi[k], 1] - q[b, pj[k], 1]
            z2 = q[b, pi[k], 2] - q[b, pj[k], 2]
            r2 = z0 * z0 + z1 * z1 + z2 * z2
            if r2 < dmin:
                dmin = r2
        stats[b, 0] = kin
        stats[b, 1] = hs / (2.0 * ell)
        stats[b, 2] = est
        stats[b, 3] = pot
        stats[b, 4] = np.sqrt(dmin)
