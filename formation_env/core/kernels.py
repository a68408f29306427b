"""Compiled closed-loop integrator (numba), the fast path of :mod:`formation_env.core.integrate`.

It computes exactly what :func:`~formation_env.core.integrate.rk4_step` /
:func:`~formation_env.core.integrate.euler_step` compute (tests check agreement to rounding), but
loops over batch, stages, agents and edges in machine code, so many small steps cost
microseconds instead of milliseconds. Install the ``fast`` extra (``numba``) to use it; without
it :func:`available` is ``False`` and callers fall back to the numpy path.

Damping models are passed as integer codes (:data:`DAMPING_CODE`), controllers as their
:meth:`~formation_env.core.controllers.Controller.compiled` form (a law code and its arrays); a
controller without one has no compiled path.

The integrator comes in two layouts with the same numbers bit for bit (``tests/test_soa.py``):
:func:`integrate_rows` steps one episode after the other in the batch's (B, N, 3) layout (small
batches, single envs); :func:`integrate_lanes` holds chunks of :data:`LANES` episodes with the
episode index innermost, so its loops compile to vector instructions (batches from
:data:`LANES_MIN_BATCH` episodes on). :func:`integrate` picks one by batch size.
"""

from __future__ import annotations

import os
import threading

import numpy as np

from .controllers import CompiledForm, Controller
from .integrate import RK5_A, RK5_B, RK5_C
from .params import AgentParams, Formation

DAMPING_CODE = {"paper": 0, "quadratic": 1, "linear": 2, "none": 3}
"""The kernels' integer code of each damping model of :data:`~formation_env.core.params.DAMPING_MODELS`."""
METHOD_CODE = {"rk4": 0, "euler": 1, "rk5": 2}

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

try:  # pragma: no cover - exercised when numba is installed
    import numba as _nb

    # error_model="numpy": a float division by zero gives inf or NaN, as numpy does (the
    # default raises, which costs a branch at every division of the integrator)
    _njit = _nb.njit(cache=True, nogil=True, error_model="numpy")
    # helpers of the vectorised kernel, inlined into it at numba's level: called, they would see
    # its scratch arrays with unknown shapes, and their loops would not vectorise
    _njit_inline = _nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    HAVE_NUMBA = True

    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _fetch_add(typingctx, counter, inc):
        """``counter[0] += inc`` as one atomic operation (LLVM's ``atomicrmw add``, sequentially
        consistent); returns the value before. ``counter``: a writable, non-empty, 1-D
        C-contiguous int64 array (its emptiness is not checked: the callers make it)."""
        i64 = _nb.types.int64
        if not (isinstance(counter, _nb.types.Array) and counter.dtype == i64
                and counter.ndim == 1 and counter.layout == "C" and counter.mutable
                and isinstance(inc, _nb.types.Integer)):
            return None  # numba then reports the call as a typing error

        def codegen(context, builder, signature, args):
            aty = signature.args[0]
            ary = context.make_array(aty)(context, builder, args[0])
            ptr = _cgutils.get_item_pointer(context, builder, aty, ary,
                                            [context.get_constant(_nb.types.intp, 0)])
            val = context.cast(builder, args[1], signature.args[1], i64)
            return builder.atomic_rmw("add", ptr, val, "seq_cst")

        return i64(counter, inc), codegen

    @_intrinsic
    def _load_acquire(typingctx, counter):
        """``counter[0]`` read as one atomic load (acquire: what the thread that stored it with
        :func:`_fetch_add` wrote before is visible after it). ``counter`` as for
        :func:`_fetch_add`."""
        i64 = _nb.types.int64
        if not (isinstance(counter, _nb.types.Array) and counter.dtype == i64
                and counter.ndim == 1 and counter.layout == "C"):
            return None

        def codegen(context, builder, signature, args):
            aty = signature.args[0]
            ary = context.make_array(aty)(context, builder, args[0])
            ptr = _cgutils.get_item_pointer(context, builder, aty, ary,
                                            [context.get_constant(_nb.types.intp, 0)])
            return builder.load_atomic(ptr, "acquire", 8)

        return i64(counter), codegen

    import platform as _platform

    _PAUSE = _platform.machine().lower() in ("x86_64", "amd64", "i686", "x86")

    @_intrinsic
    def _cpu_relax(typingctx):
        """The body of a spin loop: x86's ``pause`` (it tells the core, and a hypervisor, that
        this thread is waiting), nothing on other machines."""

        def codegen(context, builder, signature, args):
            if _PAUSE:
                from llvmlite import ir as _ir

                fn = _cgutils.get_or_insert_function(
                    builder.module, _ir.FunctionType(_ir.VoidType(), []), "llvm.x86.sse2.pause")
                builder.call(fn, [])
            return context.get_dummy_value()

        return _nb.types.void(), codegen

    # NUMBA_DISABLE_JIT=1 runs the njit functions as Python, where the intrinsics above do not
    # run: they get the Python forms below
    _JIT = not _nb.config.DISABLE_JIT
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False
    _JIT = False

    def _njit(f):
        return f

    _njit_inline = _njit

if not _JIT:  # pragma: no cover - without numba, or with NUMBA_DISABLE_JIT=1
    _FETCH_LOCK = threading.Lock()

    def _fetch_add(counter, inc):
        with _FETCH_LOCK:
            old = int(counter[0])
            counter[0] = old + inc
        return old

    def _load_acquire(counter):
        with _FETCH_LOCK:
            return int(counter[0])

    def _cpu_relax():
        pass


def available() -> bool:
    """True when numba is installed and the compiled path can be used."""
    return HAVE_NUMBA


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
# slices them for the thread pool; the claimed drivers of envs/compiled.py take chunks of them).

PLANT_VEC = ("g", "R_d", "cg", "cc", "cRd", "gamma", "k_v")
"""Rows of CompiledLoop's (7, N, 3) pack: the plant's gravity and damping injection, then the
controller's gravity, damping, injection, adaptation gains and velocity gains (the arguments of
:func:`integrate` by these names)."""
PLANT_SCALAR = ("cm", "usat")
"""Rows of CompiledLoop's (2, N) pack: the controller's masses, the saturation limits."""
OBS_AGENT = ("planar", "n_free", "v_col")
"""Rows of Observer's (3, N) int pack (the arguments of :func:`observe_batch` by these names)."""
OBS_AGENT_VEC = ("g", "gamma")
"""Rows of Observer's (2, N, 3) pack."""
OBS_PAIR = ("pair_i", "pair_j", "nbr_col")
"""Rows of Observer's (3, P) int pack."""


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
def integrate(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
              n_steps, h, method, apply, rot, inv_tau,
              planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat, lanes_min):
    """Advance a batch (B, N, 3) in place by ``n_steps`` steps of size ``h``: the arguments of
    :func:`integrate_rows`, then ``lanes_min``: batches of at least this many episodes run on
    :func:`integrate_lanes` (the same numbers, vectorised over episodes), smaller ones on
    :func:`integrate_rows` (:class:`CompiledLoop` sets it from :data:`LANES_MIN_BATCH` and
    :data:`LANES_MAX_AGENTS`)."""
    if q.shape[0] >= lanes_min:
        integrate_lanes(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                        n_steps, h, method, apply, rot, inv_tau,
                        planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat)
    else:
        integrate_rows(q, p, th, acc, uext, m, c, cy, sy, u_first, uref_first, lam_first, ulag,
                       n_steps, h, method, apply, rot, inv_tau,
                       planar, vec, scal, edge_idx, edge_val, damp, kind, creg, ell, has_sat)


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

    The constant arrays come stacked by the index they run over (:class:`CompiledLoop` builds
    them once; a call from Python unboxes every array argument, ~60 ns each): ``vec`` (7, N, 3)
    holds :data:`PLANT_VEC`, ``scal`` (2, N) :data:`PLANT_SCALAR`, ``edge_idx`` (2, E) the edges'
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
    :func:`_rk5_input_rows` sums them)."""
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
    as :func:`_rk5_sum` sums), and the next step's stage-0 input (the new state)."""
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
    """:func:`integrate_rows` (the same arguments, the same numbers bit for bit) with the batch
    in chunks of :data:`LANES` episodes held with the episode index last (structure of arrays),
    so that the edge and agent loops run over contiguous episodes and compile to vector
    instructions (SIMD).

    Every episode goes through the operations of :func:`integrate_rows` in the same order (no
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


@_njit
def row_max_abs(x):
    """``np.abs(x).max(axis=1)`` of a (B, K) array, K >= 1, with numpy's numbers (NaN when a row
    holds a NaN) without numpy's per-row reduction overhead on short rows."""
    nb, nk = x.shape
    out = np.empty(nb)
    for b in range(nb):
        big = 0.0
        for k in range(nk):
            v = abs(x[b, k])
            if v != v:
                big = np.nan
                break
            if v > big:
                big = v
        out[b] = big
    return out

LANES_MIN_BATCH = 4
"""Batches of at least this many episodes are integrated by :func:`integrate_lanes` (below,
:func:`integrate_rows`, which is as fast or faster there). Read when a :class:`CompiledLoop` is
built."""
LANES_MAX_AGENTS = 128
"""Formations of more agents are always integrated by :func:`integrate_rows`:
:func:`integrate_lanes` keeps ~11 kB of scratch per agent, which no longer fits in cache."""

PARALLEL_MIN_BATCH = 256
"""Batches at least this large are split over threads (the kernels release the GIL): whole
compiled rollouts (:func:`~formation_env.evaluation.rollout`, which hand their chunks to the
pool once, not once a step) and the kernel calls of :class:`CompiledLoop`
(:func:`run_split`). Below it :func:`run_claimed` and :func:`run_batched` run one call."""

STEP_PARALLEL_MIN_BATCH = 1024
"""A step of the batched envs' compiled control period
(:class:`~formation_env.envs.compiled.CompiledPeriod`) is split over threads from this many
episodes. Below it the handoff to the pool and the join, every step, cost more than the second
thread saves: on the 2-vCPU AMD Zen 3 machine of docs/performance.md two threads ran the step
at 0.60x to 0.89x of one thread's speed at 256 and 384 episodes, 0.99x to 1.03x at 512, 0.84x
to 1.53x at 768 and 1.05x to 1.23x at 1024."""

_POOL = None


THREADS_VAR = "FORMATION_ENV_THREADS"
_parsed: dict[tuple[str | None, int], int] = {}  # (variable, usable CPUs) -> threads


def n_threads() -> int:
    """Threads for large batches: ``FORMATION_ENV_THREADS`` (an integer >= 1) or the CPUs this
    process may run on (``_usable_cpus()``), and never more than those.

    Read at every call (a change takes effect at the next step). A value that is not an integer
    >= 1 is ignored with one warning naming the variable, and the usable CPUs are used; a value
    above them is capped at them with one warning (99999 threads used to be spawned: a step
    of 1024 episodes took seconds instead of milliseconds).
    """
    raw, cpus = os.environ.get(THREADS_VAR), _usable_cpus()
    k = _parsed.get((raw, cpus))
    if k is None:
        if raw is None:
            k = cpus
        else:
            import warnings

            try:
                k = int(raw.strip())
            except ValueError:  # not an integer (or one of more than 4300 digits)
                k = 0
            shown = raw if len(raw) <= 40 else f"{raw[:37]}..."
            if k < 1:
                warnings.warn(f"{THREADS_VAR} must be an integer >= 1, got {shown!r}; using "
                              f"{cpus} (the CPUs this process may use)", RuntimeWarning,
                              stacklevel=2)
                k = cpus
            elif k > cpus:
                warnings.warn(f"{THREADS_VAR}={shown} is more than the {cpus} CPUs this process "
                              f"may use; using {cpus}", RuntimeWarning, stacklevel=2)
                k = cpus
        _parsed[raw, cpus] = k
    return k


def _pool(k: int):
    """The package's thread pool, of ``k`` threads (made anew when ``k`` changes)."""
    global _POOL
    if _POOL is None or _POOL._max_workers != k:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=k, thread_name_prefix="formation_env")
    return _POOL


def run_batched(fn, nb: int) -> None:
    """Call ``fn(sl)`` over the batch: once with ``sl=None`` (the whole batch), or for large
    batches with one contiguous slice per thread (the thread count is read only for those),
    the first on the calling thread and the others on the pool, joined as in
    :func:`run_claimed`. Batches below :data:`PARALLEL_MIN_BATCH` run as one call."""
    if nb < PARALLEL_MIN_BATCH:
        fn(None)
        return
    k = n_threads()
    if k <= 1:
        fn(None)
        return
    bounds = np.linspace(0, nb, k + 1).astype(int)
    slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    _on_threads(lambda i: fn(slices[i]), k, cancel_unstarted=False)


def _wait_all(futures, first_error=None) -> None:
    """Wait for every future, then raise ``first_error`` if given, else the first future's
    error: no thread is still writing into the caller's arrays when this returns or raises."""
    from concurrent.futures import wait

    wait(futures)
    if first_error is not None:
        raise first_error
    for f in futures:
        f.result()


@_njit
def claim(counter) -> int:
    """The next unclaimed chunk's index from ``counter`` (int64, (1,)), shared by the threads
    that run one batch (:func:`run_claimed`): each index is handed out once."""
    return _fetch_add(counter, 1)


JOIN_SPINS = 1 << 13
"""How long the calling thread of :func:`run_claimed` and :func:`run_batched` spins (``pause``
loops, without the GIL) for the pool threads' last chunks or slices before it blocks: ~0.23 ms
on the AMD Zen 4 machine of docs/performance.md (28 ns a spin), past the 0.13 ms by which the
pool thread finished after the calling thread in nine steps of ten there. Blocking costs a
wake-up of the waiting thread on top (~0.1 ms there). With more threads than the CPUs this process may run on
(``_usable_cpus``) it does not spin: its core may be what a pool thread waits for. Without
the JIT (``NUMBA_DISABLE_JIT=1``) it blocks at once."""


@_njit
def _spin_until(counter, target, spins) -> bool:
    """Whether ``counter[0]`` reaches ``target`` (atomic loads) within ``spins`` tries."""
    for _ in range(spins):
        if _load_acquire(counter) >= target:
            return True
        _cpu_relax()
    return _load_acquire(counter) >= target


@_njit
def _mark_done(counter) -> None:
    _fetch_add(counter, 1)


def _usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS tells it, else the count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def run_claimed(driver, chunk: int, args: tuple) -> None:
    """``driver(counter, chunk, *args)`` on the calling thread and on :func:`n_threads` - 1 pool
    threads, for a batch (the leading axis of ``args[0]``) whose chunks the driver claims one at
    a time (:func:`claim`) until none is left: a thread slowed by other work on its core takes
    fewer chunks (fixed slices would make the batch wait for the slowest).

    ``chunk`` is the largest chunk, in episodes (>= 1); a batch too small for two chunks per
    thread gets smaller ones (multiples of :data:`LANES`). Below :data:`PARALLEL_MIN_BATCH`
    episodes, or on one thread, one call runs every chunk. A pool thread that has not started
    when the calling thread runs out of chunks is cancelled (it would find none left: so two
    callers sharing the pool, or a call from a pool thread, do not wait for each other's queued
    work). Every started thread's driver has returned when this returns or raises (the calling
    thread's error first, else the first pool thread's): each pool thread counts itself done
    once its driver returns, and the calling thread waits for that count, spinning for up to
    :data:`JOIN_SPINS` (when there are no more threads than usable CPUs) before it blocks on the
    pool's futures."""
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 episode, got {chunk}")
    nb = args[0].shape[0]
    counter = np.zeros(1, dtype=np.int64)
    k = n_threads() if nb >= PARALLEL_MIN_BATCH else 1
    if k <= 1:
        driver(counter, chunk, *args)
        return
    chunk = min(chunk, LANES * -(-nb // (2 * k * LANES)))  # at least two chunks per thread
    # the calling thread claims chunks too, from the start; a pool thread that has not started
    # when it runs out would find none left
    _on_threads(lambda i: driver(counter, chunk, *args), k, cancel_unstarted=True)


def _on_threads(work, k: int, cancel_unstarted: bool) -> None:
    """``work(i)`` for ``i`` in ``range(k)``: ``work(0)`` on the calling thread, the others on
    the pool's threads (``cancel_unstarted``: those that have not started once ``work(0)`` has
    returned are cancelled). Returns or raises once every started call has returned: each pool
    thread counts itself done, and the calling thread waits for that count, spinning for up to
    :data:`JOIN_SPINS` (when there are no more threads than usable CPUs) before it blocks on
    the futures. Raises the calling thread's error first, else the first pool thread's."""
    pool = _pool(k)
    done = np.zeros(1, dtype=np.int64)
    errors: list = [None] * (k - 1)

    def on_pool(i):
        try:
            work(i + 1)
        except BaseException as exc:  # raised by the calling thread
            errors[i] = exc
        finally:  # the work's stores come before this count (release, then acquire)
            _mark_done(done)

    futures = [pool.submit(on_pool, i) for i in range(k - 1)]
    error = None
    try:
        work(0)
    except BaseException as exc:  # re-raised once every started call has returned
        error = exc
    started = [f for f in futures if not f.cancel()] if cancel_unstarted else futures
    spins = JOIN_SPINS if _JIT and k <= _usable_cpus() else 0
    if not _spin_until(done, len(started), spins):
        _wait_all(started)
    if error is not None:
        raise error
    for exc in errors:
        if exc is not None:
            raise exc


def run_split(kernel, per_episode: tuple, shared: tuple) -> None:
    """``kernel(*per_episode, *shared)`` over the batch (the leading axis of the ``per_episode``
    arrays): one call, or one per contiguous slice on the thread pool (:func:`run_batched`)."""
    nb = per_episode[0].shape[0]
    if nb < PARALLEL_MIN_BATCH:
        kernel(*per_episode, *shared)
        return
    run_batched(lambda sl: kernel(*(per_episode if sl is None else [a[sl] for a in per_episode]),
                                  *shared), nb)


def _own(a, dtype=None) -> np.ndarray:
    """A writable C-contiguous copy: the compiled signature then survives pickling (a read-only
    view would come back writable after a copy and trigger a second compilation)."""
    return np.array(a, dtype=dtype, order="C", copy=True)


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
        self.packed = (self.planar, _own(np.stack([self.g, self.R_d, cg, cc, cRd, gamma, k_v])),
                       _own(np.stack([cm, self.usat])), _own(np.stack([ei, ej])),
                       _own(np.stack([d, K])), self.damp, kind, creg, ell, self.has_sat,
                       self.lanes_min)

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


@_njit
def observe_batch(q, p, theta, c, m, cy, sy, nv, nr, obs, err_out, stats,
                  rot, agent, agent_vec, pair, pair_d, pair_start, edge_idx, edge_val, ell,
                  adaptive, coll):
    """Observations and summaries of a batch after a step, in one pass.

    Writes each agent's own velocity (``n_free[i]`` entries from column ``v_col[i]``) and, per
    neighbour pair k, the relative position and its distance error (4 entries from column
    ``nbr_col[k]``) into ``obs`` (B, total), columns from
    :class:`~formation_env.envs.layout.ObsLayout` (noise ``nv`` (B, N, 3), ``nr`` (B, P, 3) is
    added in the world frame first, then vectors are turned into the agent's frame).
    ``err_out`` (B, E) gets :math:`\\|z_k\\| - d_k`; ``stats`` (B, 7) gets the columns of
    :class:`~formation_env.envs.task.Stat`, in order: kinetic energy, H_s, estimate term of V,
    gravity potential, min distance over the pairs (pi, pj), max |entry| of q, p, theta (NaN if
    any is NaN), -mean_k (\\|z_k\\| - d_k)^2.

    The constant arrays come stacked by the index they run over (:class:`Observer` builds them
    once): ``agent`` (3, N) holds :data:`OBS_AGENT`, ``agent_vec`` (2, N, 3)
    :data:`OBS_AGENT_VEC`, ``pair`` (3, P) :data:`OBS_PAIR`, ``edge_idx`` (2, E) ``ei, ej``,
    ``edge_val`` (2, E) ``d, K``, ``coll`` (2, C) the collision pairs ``pi, pj``.
    """
    planar, n_free, v_col = agent[0], agent[1], agent[2]
    g, gamma = agent_vec[0], agent_vec[1]
    pair_i, pair_j, nbr_col = pair[0], pair[1], pair[2]
    ei, ej = edge_idx[0], edge_idx[1]
    d, K = edge_val[0], edge_val[1]
    pi, pj = coll[0], coll[1]
    nb = q.shape[0]
    n = q.shape[1]
    ne = ei.shape[0]
    for b in range(nb):
        kin = 0.0
        pot = 0.0
        est = 0.0
        for a in range(n):
            base = v_col[a]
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
            for k in range(pair_start[a], pair_start[a + 1]):
                off = nbr_col[k]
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
            for x in range(3):
                kin += 0.5 * p[b, a, x] * p[b, a, x] / m[b, a]
                pot += m[b, a] * g[a, x] * q[b, a, x]
                if adaptive:
                    dth = theta[b, a, x] - c[b, a, x]
                    est += dth * dth / (2.0 * gamma[a, x])
        big = 0.0
        nan_seen = False
        for a in range(n):
            for x in range(3):
                qx = q[b, a, x]
                px = p[b, a, x]
                tx = theta[b, a, x]
                if qx != qx or px != px or tx != tx:
                    nan_seen = True  # kept apart: a later finite entry must not hide it
                av = max(abs(qx), abs(px), abs(tx))
                if av > big:
                    big = av
        if nan_seen:
            big = np.nan  # NaN anywhere makes the state non-finite
        hs = 0.0
        sq_err = 0.0
        for k in range(ne):
            z0 = q[b, ei[k], 0] - q[b, ej[k], 0]
            z1 = q[b, ei[k], 1] - q[b, ej[k], 1]
            z2 = q[b, ei[k], 2] - q[b, ej[k], 2]
            r = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
            err_out[b, k] = r - d[k]
            sq_err += (r - d[k]) * (r - d[k])
            if ell == 2:
                e = z0 * z0 + z1 * z1 + z2 * z2 - d[k] * d[k]
            else:
                fe = float(ell)
                e = r**fe - d[k] ** fe
            hs += K[k] * e * e
        dmin = np.inf
        for k in range(pi.shape[0]):
            z0 = q[b, pi[k], 0] - q[b, pj[k], 0]
            z1 = q[b, pi[k], 1] - q[b, pj[k], 1]
            z2 = q[b, pi[k], 2] - q[b, pj[k], 2]
            r2 = z0 * z0 + z1 * z1 + z2 * z2
            if r2 < dmin or r2 != r2:  # a NaN distance must not be skipped
                dmin = r2
                if r2 != r2:
                    break
        stats[b, 0] = kin
        stats[b, 1] = hs / (2.0 * ell)
        stats[b, 2] = est
        stats[b, 3] = pot
        stats[b, 4] = np.sqrt(dmin)
        stats[b, 5] = big
        stats[b, 6] = -sq_err / ne


class Observer:
    """The constant arrays of :func:`observe_batch` for one observation layout, packed once.

    Arguments by the names of :func:`observe_batch` (``ei, ej, d, K, ell``: the formation whose
    edge errors and spring energy are summarised; ``pi, pj``: the collision pairs).
    """

    def __init__(self, planar, n_free, v_col, g, gamma, adaptive, pair_i, pair_j, nbr_col,
                 pair_d, pair_start, ei, ej, d, K, ell, pi, pj):
        i64, f64 = np.int64, np.float64
        self.packed = (_own(np.stack([planar, n_free, v_col]), i64),
                       _own(np.stack([g, gamma]), f64),
                       _own(np.stack([pair_i, pair_j, nbr_col]), i64), _own(pair_d, f64),
                       _own(pair_start, i64), _own(np.stack([ei, ej]), i64),
                       _own(np.stack([d, K]), f64), int(ell), bool(adaptive),
                       _own(np.stack([pi, pj]), i64))

    def observe(self, q, p, theta, c, m, cy, sy, rot: bool, nv, nr, obs, err, stats) -> None:
        """Write the observations, edge errors and statistics of a batch into ``obs``, ``err``,
        ``stats`` (see :func:`observe_batch`)."""
        run_split(observe_batch, (q, p, theta, c, m, cy, sy, nv, nr, obs, err, stats),
                  (rot, *self.packed))
