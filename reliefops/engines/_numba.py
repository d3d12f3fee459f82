"""The compiler of the CPU kernels: numba's ``njit`` with the options every kernel uses.

numba is a declared dependency; where it is missing (``AVAILABLE`` False) the decorators are
the identity and :func:`reliefops.engines.select` never picks a compiled kernel, so the torch
references do all the work.
"""

from __future__ import annotations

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

__all__ = ["AVAILABLE", "njit", "njit_inline"]
