"""numba's decorators as the compiled kernels use them, the atomic operations of the thread
pool's counters, and the fallbacks without numba (or with ``NUMBA_DISABLE_JIT=1``)."""

from __future__ import annotations

import threading

import numpy as np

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



def _own(a, dtype=None) -> np.ndarray:
    """A writable C-contiguous copy: the compiled signature then survives pickling (a read-only
    view would come back writable after a copy and trigger a second compilation)."""
    return np.array(a, dtype=dtype, order="C", copy=True)

