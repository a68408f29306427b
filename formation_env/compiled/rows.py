"""The integrator one episode after the other, in the batch's (B, N, 3) layout
(:func:`integrate_rows`: small batches, single envs), and the rk5 tableau both layouts use."""

from __future__ import annotations

import numpy as np

from ..core.integrate import RK5_A, RK5_B, RK5_C
from .jit import _njit

# the rk5 tableau of formation_env.core.integrate, dense (numba freezes global arrays as
# constants): row i of _A5 gives stage i's input, _B5 the step (times 90), _C5 the stage times
_A5 = np.zeros((6, 6))
for _i, _row in enumerate(RK5_A):
    for _j, _a in _row:
        _A5[_i, _j] = _a
_B5 = np.zeros(6)
for _j, _b in RK5_B:
    _B5[_j] = _b
_C5 = np.array(RK5_C)
del _i, _row, _j, _a, _b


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
def _rk5_sum(k):
    """``7 k_0 + 32 k_2 + 12 k_3 + 32 k_4 + 7 k_5`` (:data:`~formation_env.core.integrate.RK5_B`)
    of the 6 stage rates ``k``, left to right."""
    out = _B5[0] * k[0]
    for j in range(1, 6):
        if _B5[j] != 0.0:
            out += _B5[j] * k[j]
    return out


@_njit
def _rk5_input_rows(q, p, th, qs, ps, ts, ks, i, h):
    """Stage ``i``'s input ``x + h * (a_i0 k_0 + ...)`` of one episode (N, 3) from the stage
    rates ``ks`` (6, 3, N, 3), the sum left to right over the nonzero a_ij."""
    n = q.shape[0]
    for a in range(n):
        for x in range(3):
            sq = 0.0
            sp = 0.0
            st = 0.0
            started = False
            for j in range(i):
                aij = _A5[i, j]
                if aij == 0.0:
                    continue
                if started:
                    sq += aij * ks[j, 0, a, x]
                    sp += aij * ks[j, 1, a, x]
                    st += aij * ks[j, 2, a, x]
                else:
                    sq = aij * ks[j, 0, a, x]
                    sp = aij * ks[j, 1, a, x]
                    st = aij * ks[j, 2, a, x]
                    started = True
            qs[a, x] = q[a, x] + h * sq
            ps[a, x] = p[a, x] + h * sp
            ts[a, x] = th[a, x] + h * st


@_njit
def integrate_rows(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                   n_steps, h, method, apply, rot, inv_tau,
                   planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat):
    """Advance a batch (B, N, 3) in place by ``n_steps`` steps of size ``h``, one episode after
    the other (the episode's arrays in the (B, N, 3) layout).

    ``uext`` (B, N, 3) is the commanded external input. With ``inv_tau > 0`` a first-order
    actuator lag of time constant ``1 / inv_tau`` acts on it: at time t after the start the input
    is ``uext + (ulag - uext) exp(-t inv_tau)`` (exact for a command held over the call), with
    ``ulag`` the actuator's output at the start.

    ``kind`` is the controller's law (:class:`~formation_env.core.controllers.CompiledForm`),
    ``cm, cg, cc, cRd`` its model's parameters, ``creg`` its regressor's damping code.
    ``m`` (B, N) and ``c`` (B, N, 3) are per element, ``cy``/``sy`` (B, N). ``u_first``,
    ``uref_first`` (B, N, 3) and ``lam_first`` (B, N) receive the input, the controller's force
    and the constraint force at the start of the first step (``n_steps=0`` only evaluates them).

    The constant arrays come stacked by the index they run over
    (:class:`~formation_env.compiled.loop.CompiledLoop` builds
    them once; a call from Python unboxes every array argument, ~60 ns each): ``vec`` (7, N, 3)
    holds :data:`~formation_env.compiled.loop.PLANT_VEC`, ``scal`` (2, N)
    :data:`~formation_env.compiled.loop.PLANT_SCALAR`, ``edge_idx`` (2, E) the edges'
    ends ``ei, ej``, ``edge_val`` (2, E) their ``d, K``.

    The right-hand side is written out once inside the stage loop rather than called: a call
    with this many array arguments costs more than one evaluation's arithmetic.
    """
    g, R_d, cg, cc, cRd, gamma, k_v = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5], vec[6]
    cm, usat = scal[0], scal[1]
    ei, ej = edge_idx[0], edge_idx[1]
    d, K = edge_val[0], edge_val[1]
    nb = q.shape[0]
    n = q.shape[1]
    ne = ei.shape[0]
    # scratch, in two allocations (one per array costs more than a step of a small formation).
    # The next stage's input, the weighted sums of the rates and the state update are formed
    # agent by agent right after the agent's rates (one pass over the agents per stage: a
    # large formation's arrays outgrow the caches); only rk5 keeps every stage's rates.
    work = np.empty((7, n, 3))
    grad, qs, ps, ts = work[0], work[1], work[2], work[3]  # spring gradient, stage input
    sq, sp, st = work[4], work[5], work[6]  # weighted sums of the rates
    small = np.empty((11, 3))
    v, vb, ub, rb = small[0], small[1], small[2], small[3]
    uu, ur = small[4], small[5]  # the agent's input and reference force at the stage
    kq, kp, kt = small[6], small[7], small[8]  # the agent's stage rates
    ka, sa = small[9], small[10]  # the integrals' rates and their weighted sums
    rk4 = method == 0
    rk5 = method == 2
    n_stages = 4 if rk4 else (6 if rk5 else 1)
    # rk5: every stage's rates (q, p, theta; the integrals' rates in ks_acc)
    ks = np.empty((6 if rk5 else 0, 3, n, 3))
    ks_acc = np.empty((6 if rk5 else 0, 3))
    total = n_steps if n_steps > 0 else 1
    for b in range(nb):
        for a in range(n):
            for x in range(3):
                qs[a, x] = q[b, a, x]
                ps[a, x] = p[b, a, x]
                ts[a, x] = th[b, a, x]
                grad[a, x] = 0.0
        for s in range(total):
            for stage in range(n_stages):
                # stage input: the state (stage 0), q + w k_prev (RK4, formed by the stage
                # before), q + h sum_j a_ij k_j (rk5)
                if rk5:
                    w = _C5[stage] * h
                else:
                    w = 0.0 if stage == 0 else (0.5 * h if stage < 3 else h)
                # RK4: the weight of the next stage's input
                w_next = 0.5 * h if stage < 2 else h
                lagf = np.exp(-(s * h + w) * inv_tau) if inv_tau > 0.0 else 0.0
                if stage > 0 and rk5:
                    _rk5_input_rows(q[b], p[b], th[b], qs, ps, ts, ks, stage, h)
                if kind != 0:
                    for k in range(ne):
                        i = ei[k]
                        j = ej[k]
                        z0 = qs[i, 0] - qs[j, 0]
                        z1 = qs[i, 1] - qs[j, 1]
                        z2 = qs[i, 2] - qs[j, 2]
                        r2 = z0 * z0 + z1 * z1 + z2 * z2
                        if ell == 2:
                            coef = K[k] * (r2 - d[k] * d[k])
                        elif r2 > 0.0:
                            # float exponents: an integer power here costs ~10x the whole loop
                            fe = float(ell)
                            r = np.sqrt(r2)
                            coef = K[k] * (r**fe - d[k] ** fe) * r ** (fe - 2.0)
                        else:
                            coef = 0.0  # ell = 1 at coincident agents: no direction
                        grad[i, 0] += coef * z0
                        grad[i, 1] += coef * z1
                        grad[i, 2] += coef * z2
                        grad[j, 0] -= coef * z0
                        grad[j, 1] -= coef * z1
                        grad[j, 2] -= coef * z2
                a_rd = 0.0
                a_r = 0.0
                a_u = 0.0
                first = s == 0 and stage == 0
                for a in range(n):
                    nfree = 2 if planar[a] else 3
                    for x in range(3):
                        v[x] = ps[a, x] / m[b, a]
                    if planar[a]:
                        v[2] = 0.0
                    if rot:
                        vb[0] = cy[b, a] * v[0] + sy[b, a] * v[1]
                        vb[1] = -sy[b, a] * v[0] + cy[b, a] * v[1]
                        vb[2] = v[2]
                    else:
                        for x in range(3):
                            vb[x] = v[x]
                    # controller: body-axis terms ub, then gravity compensation and springs
                    for x in range(3):
                        if kind == 1:
                            ub[x] = (cc[a, x] * _xi(vb[x], creg) - cRd[a, x]) * vb[x]
                            kt[x] = 0.0
                        elif kind == 2:
                            xv = _xi(vb[x], creg)
                            ub[x] = (ts[a, x] * xv - cRd[a, x]) * vb[x]
                            kt[x] = -gamma[a, x] * xv * vb[x] * vb[x]
                        elif kind == 3:
                            ub[x] = -k_v[a, x] * vb[x]
                            kt[x] = 0.0
                        else:
                            ub[x] = 0.0
                            kt[x] = 0.0
                        rb[x] = c[b, a, x] * _xi(vb[x], damp) * vb[x]
                    if rot:
                        u0 = cy[b, a] * ub[0] - sy[b, a] * ub[1]
                        u1 = sy[b, a] * ub[0] + cy[b, a] * ub[1]
                        ub[0] = u0
                        ub[1] = u1
                        r0 = cy[b, a] * rb[0] - sy[b, a] * rb[1]
                        r1 = sy[b, a] * rb[0] + cy[b, a] * rb[1]
                        rb[0] = r0
                        rb[1] = r1
                    for x in range(3):
                        if kind != 0:
                            ur[x] = cm[a] * cg[a, x] + ub[x] - grad[a, x]
                        else:
                            ur[x] = 0.0
                        ue = uext[b, a, x]
                        if inv_tau > 0.0:
                            ue = ue + (ulag[b, a, x] - ue) * lagf
                        if apply:
                            uu[x] = ur[x] + ue
                        else:
                            uu[x] = ue
                    if has_sat:
                        nrm2 = 0.0
                        for x in range(nfree):
                            nrm2 += uu[x] * uu[x]
                        nrm = np.sqrt(nrm2)
                        if nrm > usat[a]:
                            scale = usat[a] / nrm
                            for x in range(nfree):
                                uu[x] *= scale
                    # plant
                    lam = 0.0
                    for x in range(3):
                        f = uu[x] - m[b, a] * g[a, x] - rb[x]
                        if planar[a] and x == 2:
                            lam = -f
                            f = 0.0
                        kq[x] = v[x]
                        kp[x] = f
                        a_rd += v[x] * R_d[a, x] * v[x]
                        a_r += v[x] * rb[x]
                        if x < nfree:
                            a_u += uu[x] * uu[x]
                    if first:
                        lam_first[b, a] = lam
                        for x in range(3):
                            u_first[b, a, x] = uu[x]
                            uref_first[b, a, x] = ur[x]
                    if n_steps == 0:
                        continue
                    # the agent's part of the step: its rates are all the rest needs
                    for x in range(3):
                        grad[a, x] = 0.0  # for the next stage
                    if rk5:
                        for x in range(3):
                            ks[stage, 0, a, x] = kq[x]
                            ks[stage, 1, a, x] = kp[x]
                            ks[stage, 2, a, x] = kt[x]
                        if stage == 5:  # the step
                            h90 = h / 90.0
                            for x in range(3):
                                q[b, a, x] += h90 * _rk5_sum(ks[:, 0, a, x])
                                p[b, a, x] += h90 * _rk5_sum(ks[:, 1, a, x])
                                th[b, a, x] += h90 * _rk5_sum(ks[:, 2, a, x])
                    elif rk4:
                        wt = 1.0 if (stage == 0 or stage == 3) else 2.0
                        for x in range(3):
                            if stage == 0:
                                sq[a, x] = kq[x]
                                sp[a, x] = kp[x]
                                st[a, x] = kt[x]
                            else:
                                sq[a, x] += wt * kq[x]
                                sp[a, x] += wt * kp[x]
                                st[a, x] += wt * kt[x]
                            if stage < 3:  # the next stage's input
                                qs[a, x] = q[b, a, x] + w_next * kq[x]
                                ps[a, x] = p[b, a, x] + w_next * kp[x]
                                ts[a, x] = th[b, a, x] + w_next * kt[x]
                            else:  # the step
                                q[b, a, x] += (h / 6.0) * sq[a, x]
                                p[b, a, x] += (h / 6.0) * sp[a, x]
                                th[b, a, x] += (h / 6.0) * st[a, x]
                    else:  # semi-implicit Euler: momentum first, position with the new momentum
                        for x in range(3):
                            p[b, a, x] += h * kp[x]
                            v_new = p[b, a, x] / m[b, a]
                            if planar[a] and x == 2:
                                v_new = 0.0
                            q[b, a, x] += h * v_new
                            th[b, a, x] += h * kt[x]
                    if stage == n_stages - 1:  # the step is made: the next step's stage-0 input
                        for x in range(3):
                            qs[a, x] = q[b, a, x]
                            ps[a, x] = p[b, a, x]
                            ts[a, x] = th[b, a, x]
                if n_steps == 0:
                    break
                ka[0] = a_rd
                ka[1] = a_r
                ka[2] = a_u
                if rk5:
                    for x in range(3):
                        ks_acc[stage, x] = ka[x]
                    if stage == 5:
                        for x in range(3):
                            acc[b, x] += (h / 90.0) * _rk5_sum(ks_acc[:, x])
                elif rk4:
                    wt = 1.0 if (stage == 0 or stage == 3) else 2.0
                    for x in range(3):
                        if stage == 0:
                            sa[x] = ka[x]
                        else:
                            sa[x] += wt * ka[x]
                    if stage == 3:
                        for x in range(3):
                            acc[b, x] += (h / 6.0) * sa[x]
                else:
                    for x in range(3):
                        acc[b, x] += h * ka[x]
            if n_steps == 0:
                break
