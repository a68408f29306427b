"""The integrator on chunks of :data:`LANES` episodes held with the episode index innermost
(:func:`integrate_lanes`), so that its loops compile to vector instructions; the same numbers
as :func:`~formation_env.compiled.rows.integrate_rows` bit for bit (``tests/test_soa.py``)."""

from __future__ import annotations

import numpy as np

from .jit import _njit, _njit_inline
from .rows import _A5, _B5, _C5

LANES = 16
"""Episodes per chunk of :func:`integrate_lanes`: its episode loops run over up to LANES
contiguous float64 (four AVX2 registers)."""

# Rows of integrate_lanes' scratch array W (n + 1, 3, _NS, LANES): per agent a and axis x, one
# row of LANES episodes per quantity (per-agent quantities on axis 0, per-episode ones on agent
# 0). Two rows of one (a, x) are a compile-time constant apart (every dimension after the first
# is a constant), which is what lets LLVM prove that they do not overlap and vectorise the
# episode loops without runtime checks. The running sums over agents go from row a to row a + 1
# (a constant distance again): row n holds the sums over all agents.
_Q, _P, _T, _C, _UE, _UL = 0, 1, 2, 3, 4, 5  # state, damping coefficients, input, actuator
_QS, _PS, _TS, _GRAD = 6, 7, 8, 9  # stage input, spring gradient
_SQ, _SP, _ST = 10, 11, 12  # weighted sums of the stage rates (Euler: the rates)
_UU, _UR = 13, 14  # input and reference force at the stage
_M, _CY, _SY, _LL = 15, 16, 17, 18  # per agent (axis 0): mass, frame, constraint force
_ACC, _KA, _SA = 19, 20, 21  # per episode (agent 0, axis): integrals, their rates and sums
_ARD, _AR, _AU = 22, 23, 24  # the integrals' rates, summed over the agents (axis 0)
_NS = 25


@_njit_inline
def _rk5_lanes_stage(W, ks, ks_acc, i, h, n, nl):
    """rk5 in :func:`integrate_lanes`, after stage ``i``'s right-hand side: keep its rates
    (``W``'s rate rows) in ``ks``/``ks_acc``, then write stage i + 1's input
    ``x + h * (a_{i+1,0} k_0 + ...)`` into the stage-input rows (the nonzero terms of
    :data:`~formation_env.core.integrate.RK5_A` summed left to right, as
    :func:`~formation_env.compiled.rows._rk5_input_rows` sums them)."""
    a10 = _A5[1, 0]
    a20, a21 = _A5[2, 0], _A5[2, 1]
    a31, a32 = _A5[3, 1], _A5[3, 2]
    a40, a43 = _A5[4, 0], _A5[4, 3]
    a50, a51, a52, a53, a54 = _A5[5, 0], _A5[5, 1], _A5[5, 2], _A5[5, 3], _A5[5, 4]
    for x in range(3):
        for l in range(nl):
            ks_acc[x, i, l] = W[0, x, _KA, l]
    for a in range(n):
        for x in range(3):
            for c in range(3):
                src = _SQ + c  # the rate rows _SQ, _SP, _ST, in order
                dst = _QS + c  # the stage-input rows _QS, _PS, _TS
                base = _Q + c  # the state rows _Q, _P, _T
                o = 6 * c
                for l in range(nl):
                    ks[a, x, o + i, l] = W[a, x, src, l]
                if i == 0:
                    for l in range(nl):
                        W[a, x, dst, l] = W[a, x, base, l] + h * (a10 * ks[a, x, o, l])
                elif i == 1:
                    for l in range(nl):
                        W[a, x, dst, l] = W[a, x, base, l] + h * (
                            a20 * ks[a, x, o, l] + a21 * ks[a, x, o + 1, l])
                elif i == 2:
                    for l in range(nl):
                        W[a, x, dst, l] = W[a, x, base, l] + h * (
                            a31 * ks[a, x, o + 1, l] + a32 * ks[a, x, o + 2, l])
                elif i == 3:
                    for l in range(nl):
                        W[a, x, dst, l] = W[a, x, base, l] + h * (
                            a40 * ks[a, x, o, l] + a43 * ks[a, x, o + 3, l])
                elif i == 4:
                    for l in range(nl):
                        W[a, x, dst, l] = W[a, x, base, l] + h * (
                            a50 * ks[a, x, o, l] + a51 * ks[a, x, o + 1, l]
                            + a52 * ks[a, x, o + 2, l] + a53 * ks[a, x, o + 3, l]
                            + a54 * ks[a, x, o + 4, l])


@_njit_inline
def _rk5_lanes_step(W, ks, ks_acc, h, n, nl):
    """rk5's step in :func:`integrate_lanes`: ``x + (h / 90) * (7 k_0 + 32 k_2 + ...)`` (summed
    as :func:`~formation_env.compiled.rows._rk5_sum` sums), and the next step's stage-0 input (the new state)."""
    h90 = h / 90.0
    for a in range(n):
        for x in range(3):
            for l in range(nl):
                sq = _B5[0] * ks[a, x, 0, l]
                sp = _B5[0] * ks[a, x, 6, l]
                st = _B5[0] * ks[a, x, 12, l]
                for j in range(1, 6):
                    if _B5[j] != 0.0:
                        sq += _B5[j] * ks[a, x, j, l]
                        sp += _B5[j] * ks[a, x, 6 + j, l]
                        st += _B5[j] * ks[a, x, 12 + j, l]
                qn = W[a, x, _Q, l] + h90 * sq
                pn = W[a, x, _P, l] + h90 * sp
                tn = W[a, x, _T, l] + h90 * st
                W[a, x, _Q, l] = qn
                W[a, x, _P, l] = pn
                W[a, x, _T, l] = tn
                W[a, x, _QS, l] = qn
                W[a, x, _PS, l] = pn
                W[a, x, _TS, l] = tn
    for x in range(3):
        for l in range(nl):
            sa = _B5[0] * ks_acc[x, 0, l]
            for j in range(1, 6):
                if _B5[j] != 0.0:
                    sa += _B5[j] * ks_acc[x, j, l]
            W[0, x, _ACC, l] += h90 * sa


@_njit
def integrate_lanes(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                    n_steps, h, method, apply, rot, inv_tau,
                    planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat):
    """:func:`~formation_env.compiled.rows.integrate_rows` (the same arguments, the same numbers
    bit for bit) with the batch
    in chunks of :data:`LANES` episodes held with the episode index last (structure of arrays),
    so that the edge and agent loops run over contiguous episodes and compile to vector
    instructions (SIMD).

    Every episode goes through the operations of
    :func:`~formation_env.compiled.rows.integrate_rows` in the same order (no
    fastmath: LLVM neither reassociates nor contracts into FMAs); only independent episodes
    share a vector register. A branch on a per-agent or per-call flag inside an episode loop is
    a select (both sides computed, one kept), which keeps the loop straight-line. Only NaN
    payloads may differ (which NaN an operation with NaN operands returns is not fixed).
    """
    g, R_d, cg, cc, cRd, gamma, k_v = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5], vec[6]
    cm, usat = scal[0], scal[1]
    ei, ej = edge_idx[0], edge_idx[1]
    d, K = edge_val[0], edge_val[1]
    nb = q.shape[0]
    n = q.shape[1]
    ne = ei.shape[0]
    W = np.empty((n + 1, 3, _NS, LANES))
    rk4 = method == 0
    rk5 = method == 2
    n_stages = 4 if rk4 else (6 if rk5 else 1)
    # rk5: every stage's rates, (agent, axis, 6 q/p/theta + stage, lane), the integrals' (axis,
    # stage, lane) (constant dimensions after the first, as in W)
    ks = np.empty((n if rk5 else 0, 3, 18, LANES))
    ks_acc = np.empty((3, 6, LANES))
    # the springs' forces per edge, and each agent's incident edges in edge order (i's entry
    # before j's): the second pass of the edge loop below
    F = np.empty((ne, 3, LANES))
    inc_start = np.zeros(n + 1, dtype=np.int64)
    for k in range(ne):
        inc_start[ei[k] + 1] += 1
        inc_start[ej[k] + 1] += 1
    for a in range(n):
        inc_start[a + 1] += inc_start[a]
    inc_edge = np.empty(2 * ne, dtype=np.int64)
    inc_plus = np.empty(2 * ne, dtype=np.bool_)
    fill = inc_start[:n].copy()
    for k in range(ne):
        inc_edge[fill[ei[k]]] = k
        inc_plus[fill[ei[k]]] = True
        fill[ei[k]] += 1
        inc_edge[fill[ej[k]]] = k
        inc_plus[fill[ej[k]]] = False
        fill[ej[k]] += 1
    total = n_steps if n_steps > 0 else 1
    k1, k2, k3, on = kind == 1, kind == 2, kind == 3, kind != 0
    lagged = inv_tau > 0.0
    # the regressors' codes as flags (a branch on a code would become a switch, which the
    # vectoriser does not take)
    cr0, cr1, cr2 = creg == 0, creg == 1, creg == 2
    dm0, dm1, dm2 = damp == 0, damp == 1, damp == 2
    fe = float(ell)
    # without frames (or an actuator lag) the yaw's cos, sin (the lag's input) are never read:
    # their rows are set once to zeros instead of loaded for every chunk
    if not rot:
        W[:, 0, _CY, :] = 0.0
        W[:, 0, _SY, :] = 0.0
    if not lagged:
        W[:, :, _UL, :] = 0.0
    for b0 in range(0, nb, LANES):
        nl = min(LANES, nb - b0)
        for l in range(nl):
            b = b0 + l
            for a in range(n):
                W[a, 0, _M, l] = m[b, a]
                if rot:  # else not read (the rows keep the zeros set above)
                    W[a, 0, _CY, l] = cy[b, a]
                    W[a, 0, _SY, l] = sy[b, a]
                for x in range(3):
                    W[a, x, _Q, l] = q[b, a, x]
                    W[a, x, _P, l] = p[b, a, x]
                    W[a, x, _T, l] = th[b, a, x]
                    W[a, x, _C, l] = c[b, a, x]
                    W[a, x, _UE, l] = uext[b, a, x]
                    if lagged:
                        W[a, x, _UL, l] = ulag[b, a, x]
            for x in range(3):
                W[0, x, _ACC, l] = acc[b, x]
        for a in range(n):
            for x in range(3):
                for l in range(nl):
                    W[a, x, _QS, l] = W[a, x, _Q, l]
                    W[a, x, _PS, l] = W[a, x, _P, l]
                    W[a, x, _TS, l] = W[a, x, _T, l]
                    W[a, x, _GRAD, l] = 0.0
        for l in range(nl):
            W[0, 0, _ARD, l] = 0.0
            W[0, 0, _AR, l] = 0.0
            W[0, 0, _AU, l] = 0.0
        for s in range(total):
            for stage in range(n_stages):
                first = stage == 0
                # the rates' sums start afresh at every stage of rk5 (they are its rates)
                fresh = first or rk5
                if rk5:
                    w = _C5[stage] * h
                else:
                    w = 0.0 if first else (0.5 * h if stage < 3 else h)
                lagf = np.exp(-(s * h + w) * inv_tau) if lagged else 0.0
                wt = 1.0 if (stage == 0 or stage == 3) else 2.0
                # the next stage's input is written here (the stage input of stage 0 by the
                # update of the step before)
                nxt = rk4 and stage < 3
                wn = 0.5 * h if stage < 2 else h
                if on:
                    # the springs in two passes, so that every row is written by one loop and
                    # the lane loops vectorise without aliasing checks: each edge's force
                    # coef * z into F, then every agent's gradient as the sum of its incident
                    # edges' forces in edge order, i's + before j's - (the order of a single
                    # pass over the edges, so the same sums bit for bit)
                    for k in range(ne):
                        i = ei[k]
                        j = ej[k]
                        dk = d[k]
                        Kk = K[k]
                        if ell == 2:
                            for l in range(nl):
                                z0 = W[i, 0, _QS, l] - W[j, 0, _QS, l]
                                z1 = W[i, 1, _QS, l] - W[j, 1, _QS, l]
                                z2 = W[i, 2, _QS, l] - W[j, 2, _QS, l]
                                r2 = z0 * z0 + z1 * z1 + z2 * z2
                                coef = Kk * (r2 - dk * dk)
                                F[k, 0, l] = coef * z0
                                F[k, 1, l] = coef * z1
                                F[k, 2, l] = coef * z2
                        else:
                            for l in range(nl):
                                z0 = W[i, 0, _QS, l] - W[j, 0, _QS, l]
                                z1 = W[i, 1, _QS, l] - W[j, 1, _QS, l]
                                z2 = W[i, 2, _QS, l] - W[j, 2, _QS, l]
                                r2 = z0 * z0 + z1 * z1 + z2 * z2
                                if r2 > 0.0:
                                    r = np.sqrt(r2)
                                    coef = Kk * (r**fe - dk ** fe) * r ** (fe - 2.0)
                                else:
                                    coef = 0.0  # ell = 1 at coincident agents: no direction
                                F[k, 0, l] = coef * z0
                                F[k, 1, l] = coef * z1
                                F[k, 2, l] = coef * z2
                    for a in range(n):
                        for t in range(inc_start[a], inc_start[a + 1]):
                            k = inc_edge[t]
                            if inc_plus[t]:
                                for x in range(3):
                                    for l in range(nl):
                                        W[a, x, _GRAD, l] += F[k, x, l]
                            else:
                                for x in range(3):
                                    for l in range(nl):
                                        W[a, x, _GRAD, l] -= F[k, x, l]
                for a in range(n):
                    pl = planar[a]
                    ua = usat[a]
                    cca0, cca1, cca2 = cc[a, 0], cc[a, 1], cc[a, 2]
                    cra0, cra1, cra2 = cRd[a, 0], cRd[a, 1], cRd[a, 2]
                    ga0, ga1, ga2 = gamma[a, 0], gamma[a, 1], gamma[a, 2]
                    kv0, kv1, kv2 = k_v[a, 0], k_v[a, 1], k_v[a, 2]
                    base0, base1, base2 = cm[a] * cg[a, 0], cm[a] * cg[a, 1], cm[a] * cg[a, 2]
                    g0, g1, g2 = g[a, 0], g[a, 1], g[a, 2]
                    rd0, rd1, rd2 = R_d[a, 0], R_d[a, 1], R_d[a, 2]
                    for l in range(nl):
                        ma = W[a, 0, _M, l]
                        v0 = W[a, 0, _PS, l] / ma
                        v1 = W[a, 1, _PS, l] / ma
                        ps2 = W[a, 2, _PS, l]  # (read either way: see below)
                        v2 = 0.0 if pl else ps2 / ma
                        cya = W[a, 0, _CY, l]
                        sya = W[a, 0, _SY, l]
                        vb0 = cya * v0 + sya * v1 if rot else v0
                        vb1 = -sya * v0 + cya * v1 if rot else v1
                        vb2 = v2
                        # controller: body-axis terms, then gravity compensation and springs
                        xc0 = vb0 if cr0 else (abs(vb0) if cr1 else (1.0 if cr2 else 0.0))
                        xc1 = vb1 if cr0 else (abs(vb1) if cr1 else (1.0 if cr2 else 0.0))
                        xc2 = vb2 if cr0 else (abs(vb2) if cr1 else (1.0 if cr2 else 0.0))
                        ts0 = W[a, 0, _TS, l]
                        ts1 = W[a, 1, _TS, l]
                        ts2 = W[a, 2, _TS, l]
                        ub0 = ((cca0 * xc0 - cra0) * vb0 if k1 else
                               ((ts0 * xc0 - cra0) * vb0 if k2 else
                                (-kv0 * vb0 if k3 else 0.0)))
                        ub1 = ((cca1 * xc1 - cra1) * vb1 if k1 else
                               ((ts1 * xc1 - cra1) * vb1 if k2 else
                                (-kv1 * vb1 if k3 else 0.0)))
                        ub2 = ((cca2 * xc2 - cra2) * vb2 if k1 else
                               ((ts2 * xc2 - cra2) * vb2 if k2 else
                                (-kv2 * vb2 if k3 else 0.0)))
                        kt0 = -ga0 * xc0 * vb0 * vb0 if k2 else 0.0
                        kt1 = -ga1 * xc1 * vb1 * vb1 if k2 else 0.0
                        kt2 = -ga2 * xc2 * vb2 * vb2 if k2 else 0.0
                        xd0 = vb0 if dm0 else (abs(vb0) if dm1 else (1.0 if dm2 else 0.0))
                        xd1 = vb1 if dm0 else (abs(vb1) if dm1 else (1.0 if dm2 else 0.0))
                        xd2 = vb2 if dm0 else (abs(vb2) if dm1 else (1.0 if dm2 else 0.0))
                        rb0 = W[a, 0, _C, l] * xd0 * vb0
                        rb1 = W[a, 1, _C, l] * xd1 * vb1
                        rb2 = W[a, 2, _C, l] * xd2 * vb2
                        if rot:
                            wu0 = cya * ub0 - sya * ub1
                            wu1 = sya * ub0 + cya * ub1
                            wr0 = cya * rb0 - sya * rb1
                            wr1 = sya * rb0 + cya * rb1
                        else:
                            wu0 = ub0
                            wu1 = ub1
                            wr0 = rb0
                            wr1 = rb1
                        gr0, gr1, gr2 = W[a, 0, _GRAD, l], W[a, 1, _GRAD, l], W[a, 2, _GRAD, l]
                        ur0 = base0 + wu0 - gr0 if on else 0.0
                        ur1 = base1 + wu1 - gr1 if on else 0.0
                        ur2 = base2 + ub2 - gr2 if on else 0.0
                        W[a, 0, _GRAD, l] = 0.0  # for the next stage
                        W[a, 1, _GRAD, l] = 0.0
                        W[a, 2, _GRAD, l] = 0.0
                        e0 = W[a, 0, _UE, l]
                        e1 = W[a, 1, _UE, l]
                        e2 = W[a, 2, _UE, l]
                        # (the lag's rows are zeros without a lag: read either way, as every
                        # row here is; see the rates' sums below)
                        ul0, ul1, ul2 = W[a, 0, _UL, l], W[a, 1, _UL, l], W[a, 2, _UL, l]
                        if lagged:
                            e0 = e0 + (ul0 - e0) * lagf
                            e1 = e1 + (ul1 - e1) * lagf
                            e2 = e2 + (ul2 - e2) * lagf
                        u0 = ur0 + e0 if apply else e0
                        u1 = ur1 + e1 if apply else e1
                        u2 = ur2 + e2 if apply else e2
                        if has_sat:
                            nrm2 = 0.0
                            nrm2 += u0 * u0
                            nrm2 += u1 * u1
                            if not pl:
                                nrm2 += u2 * u2
                            nrm = np.sqrt(nrm2)
                            over = nrm > ua
                            scale = ua / nrm
                            u0 = u0 * scale if over else u0
                            u1 = u1 * scale if over else u1
                            u2 = u2 * scale if over and not pl else u2
                        W[a, 0, _UU, l] = u0
                        W[a, 1, _UU, l] = u1
                        W[a, 2, _UU, l] = u2
                        W[a, 0, _UR, l] = ur0
                        W[a, 1, _UR, l] = ur1
                        W[a, 2, _UR, l] = ur2
                        # plant; a planar agent's z force is taken by the constraint
                        f2 = u2 - ma * g2 - rb2
                        W[a, 0, _LL, l] = -f2 if pl else 0.0
                        kp0 = u0 - ma * g0 - wr0
                        kp1 = u1 - ma * g1 - wr1
                        kp2 = 0.0 if pl else f2
                        s_rd = W[a, 0, _ARD, l]
                        s_rd += v0 * rd0 * v0
                        s_rd += v1 * rd1 * v1
                        s_rd += v2 * rd2 * v2
                        W[a + 1, 0, _ARD, l] = s_rd
                        s_r = W[a, 0, _AR, l]
                        s_r += v0 * wr0
                        s_r += v1 * wr1
                        s_r += v2 * rb2
                        W[a + 1, 0, _AR, l] = s_r
                        s_u = W[a, 0, _AU, l]
                        s_u += u0 * u0
                        s_u += u1 * u1
                        if not pl:
                            s_u += u2 * u2
                        W[a + 1, 0, _AU, l] = s_u
                        # the rates' weighted sums (RK4; Euler's one stage: the rates)
                        # and the next stage's input
                        # every load and store in the lane loops is unconditional, with a
                        # select between values: under a flag, LLVM makes it a masked load or
                        # store (AVX2's vmaskmovpd), and with those the specialised period took
                        # twice as long on an AMD Zen 3 core (tests/test_specialise.py checks).
                        # Each row is read right before its store: with all of them read first
                        # (as tuples), the period took ~20% longer, 3 pairs of runs (not traced)
                        old = W[a, 0, _SQ, l]
                        W[a, 0, _SQ, l] = v0 if fresh else old + wt * v0
                        old = W[a, 1, _SQ, l]
                        W[a, 1, _SQ, l] = v1 if fresh else old + wt * v1
                        old = W[a, 2, _SQ, l]
                        W[a, 2, _SQ, l] = v2 if fresh else old + wt * v2
                        old = W[a, 0, _SP, l]
                        W[a, 0, _SP, l] = kp0 if fresh else old + wt * kp0
                        old = W[a, 1, _SP, l]
                        W[a, 1, _SP, l] = kp1 if fresh else old + wt * kp1
                        old = W[a, 2, _SP, l]
                        W[a, 2, _SP, l] = kp2 if fresh else old + wt * kp2
                        old = W[a, 0, _ST, l]
                        W[a, 0, _ST, l] = kt0 if fresh else old + wt * kt0
                        old = W[a, 1, _ST, l]
                        W[a, 1, _ST, l] = kt1 if fresh else old + wt * kt1
                        old = W[a, 2, _ST, l]
                        W[a, 2, _ST, l] = kt2 if fresh else old + wt * kt2
                        old = W[a, 0, _QS, l]
                        new = W[a, 0, _Q, l] + wn * v0
                        W[a, 0, _QS, l] = new if nxt else old
                        old = W[a, 1, _QS, l]
                        new = W[a, 1, _Q, l] + wn * v1
                        W[a, 1, _QS, l] = new if nxt else old
                        old = W[a, 2, _QS, l]
                        new = W[a, 2, _Q, l] + wn * v2
                        W[a, 2, _QS, l] = new if nxt else old
                        old = W[a, 0, _PS, l]
                        new = W[a, 0, _P, l] + wn * kp0
                        W[a, 0, _PS, l] = new if nxt else old
                        old = W[a, 1, _PS, l]
                        new = W[a, 1, _P, l] + wn * kp1
                        W[a, 1, _PS, l] = new if nxt else old
                        old = W[a, 2, _PS, l]
                        new = W[a, 2, _P, l] + wn * kp2
                        W[a, 2, _PS, l] = new if nxt else old
                        old = W[a, 0, _TS, l]
                        new = W[a, 0, _T, l] + wn * kt0
                        W[a, 0, _TS, l] = new if nxt else old
                        old = W[a, 1, _TS, l]
                        new = W[a, 1, _T, l] + wn * kt1
                        W[a, 1, _TS, l] = new if nxt else old
                        old = W[a, 2, _TS, l]
                        new = W[a, 2, _T, l] + wn * kt2
                        W[a, 2, _TS, l] = new if nxt else old
                for l in range(nl):
                    ka0 = W[n, 0, _ARD, l]
                    ka1 = W[n, 0, _AR, l]
                    ka2 = W[n, 0, _AU, l]
                    W[0, 0, _KA, l] = ka0
                    W[0, 1, _KA, l] = ka1
                    W[0, 2, _KA, l] = ka2
                    old = W[0, 0, _SA, l]
                    W[0, 0, _SA, l] = ka0 if fresh else old + wt * ka0
                    old = W[0, 1, _SA, l]
                    W[0, 1, _SA, l] = ka1 if fresh else old + wt * ka1
                    old = W[0, 2, _SA, l]
                    W[0, 2, _SA, l] = ka2 if fresh else old + wt * ka2
                if s == 0 and first:
                    for l in range(nl):
                        b = b0 + l
                        for a in range(n):
                            lam_first[b, a] = W[a, 0, _LL, l]
                            for x in range(3):
                                u_first[b, a, x] = W[a, x, _UU, l]
                                uref_first[b, a, x] = W[a, x, _UR, l]
                    if n_steps == 0:
                        break
                if rk5:
                    _rk5_lanes_stage(W, ks, ks_acc, stage, h, n, nl)
                    continue
                if not rk4:
                    break
            if n_steps == 0:
                break
            # the step; then the next step's stage-0 input (the new state)
            if rk4:
                h6 = h / 6.0
                for a in range(n):
                    for x in range(3):
                        for l in range(nl):
                            qn = W[a, x, _Q, l] + h6 * W[a, x, _SQ, l]
                            pn = W[a, x, _P, l] + h6 * W[a, x, _SP, l]
                            tn = W[a, x, _T, l] + h6 * W[a, x, _ST, l]
                            W[a, x, _Q, l] = qn
                            W[a, x, _P, l] = pn
                            W[a, x, _T, l] = tn
                            W[a, x, _QS, l] = qn
                            W[a, x, _PS, l] = pn
                            W[a, x, _TS, l] = tn
                for x in range(3):
                    for l in range(nl):
                        W[0, x, _ACC, l] += h6 * W[0, x, _SA, l]
            elif rk5:
                _rk5_lanes_step(W, ks, ks_acc, h, n, nl)
            else:  # semi-implicit Euler: momentum first, position with the new momentum
                for a in range(n):
                    for x in range(3):
                        zero_v = planar[a] and x == 2
                        for l in range(nl):
                            pn = W[a, x, _P, l] + h * W[a, x, _SP, l]
                            v_new = pn / W[a, 0, _M, l]
                            qn = W[a, x, _Q, l] + h * (0.0 if zero_v else v_new)
                            tn = W[a, x, _T, l] + h * W[a, x, _ST, l]
                            W[a, x, _Q, l] = qn
                            W[a, x, _P, l] = pn
                            W[a, x, _T, l] = tn
                            W[a, x, _QS, l] = qn
                            W[a, x, _PS, l] = pn
                            W[a, x, _TS, l] = tn
                for x in range(3):
                    for l in range(nl):
                        W[0, x, _ACC, l] += h * W[0, x, _KA, l]
        if n_steps > 0:
            for l in range(nl):
                b = b0 + l
                for a in range(n):
                    for x in range(3):
                        q[b, a, x] = W[a, x, _Q, l]
                        p[b, a, x] = W[a, x, _P, l]
                        th[b, a, x] = W[a, x, _T, l]
                for x in range(3):
                    acc[b, x] = W[0, x, _ACC, l]
