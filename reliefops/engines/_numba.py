"""The compiler of the CPU kernels: numba's ``njit`` with the options every kernel uses.

numba is a declared dependency; where it is missing (``AVAILABLE`` False) the decorators are
the identity and :func:`reliefops.engines.select` never picks a compiled kernel, so the torch
references do all the work.
"""

from __future__ import annotations

import numpy as np

try:
    import numba

    # cache: compiled once per machine; nogil: the kernels run on a thread pool (_threads.py);
    # error_model="numpy": a division by zero gives inf/NaN as in NumPy, no exception check.
    # njit_inline: the small helpers of the hot loops, inlined by LLVM (alwaysinline), which
    # keeps the loops as fast as numba's own IR inlining (inline="always") at a fraction of
    # its compile time: that one deep-copies the helper's IR at every call site, and a cold
    # compile of the kernels took minutes.
    njit = numba.njit(cache=True, nogil=True, error_model="numpy")
    njit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", forceinline=True)
    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    AVAILABLE = False

    def njit(f):
        return f

    njit_inline = njit

if AVAILABLE:
    from llvmlite import ir
    from numba.core import cgutils
    from numba.extending import intrinsic

    def _prefetch_intrinsic(for_write: int):
        def prefetch(typingctx, array, flat_index):
            if not isinstance(array, numba.types.Array) or not isinstance(
                    flat_index, numba.types.Integer):
                return None

            def codegen(context, builder, signature, args):
                data = context.make_array(signature.args[0])(context, builder, args[0]).data
                pointer = builder.bitcast(builder.gep(data, [args[1]]),
                                          ir.IntType(8).as_pointer())
                i32 = ir.IntType(32)
                hint = cgutils.get_or_insert_function(
                    builder.module,
                    ir.FunctionType(ir.VoidType(), [pointer.type, i32, i32, i32]),
                    "llvm.prefetch.p0")
                # read (0) or write (1), kept in every cache level (3), data (1)
                builder.call(hint, [pointer, ir.Constant(i32, for_write), ir.Constant(i32, 3),
                                    ir.Constant(i32, 1)])
                return context.get_dummy_value()

            return numba.types.void(array, flat_index), codegen

        return intrinsic(prefetch)

    # Ask the CPU to bring element ``flat_index`` of a C-contiguous array into its caches,
    # to read it or to write it (LLVM's llvm.prefetch): a hint, which never faults (an
    # index outside the array included) and changes no value.  For the lines a kernel
    # reads or writes next, which have left the caches (see docs/design-decisions.md).
    prefetch = _prefetch_intrinsic(0)
    prefetch_write = _prefetch_intrinsic(1)
else:  # pragma: no cover - exercised only where numba is missing

    def prefetch(array, flat_index):
        """A hint to the CPU's caches (see above): nothing to do without numba."""

    prefetch_write = prefetch

# An array index known to be in range, given to numba as an unsigned integer: numba wraps a
# signed index at every access (a negative one counts from the end), in code the compiler
# removes only where it can prove the index non-negative (a loop counter); at a computed
# index (a texel, a block of a pyramid) it doubled the instructions of a bilinear fetch.
# Only at the index itself: numba's sum of an unsigned and a signed integer is a float.
index = np.uint64

__all__ = ["AVAILABLE", "index", "njit", "njit_inline", "prefetch", "prefetch_write"]
