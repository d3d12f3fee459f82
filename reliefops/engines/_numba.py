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

# An array index known to be in range, given to numba as an unsigned integer: numba wraps a
# signed index at every access (a negative one counts from the end), in code the compiler
# removes only where it can prove the index non-negative (a loop counter); at a computed
# index (a texel, a block of a pyramid) it doubled the instructions of a bilinear fetch.
# Only at the index itself: numba's sum of an unsigned and a signed integer is a float.
index = np.uint64

__all__ = ["AVAILABLE", "index", "njit", "njit_inline"]
