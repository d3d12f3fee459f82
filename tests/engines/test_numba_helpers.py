"""The compiler helpers of the CPU kernels (``reliefops.engines._numba``): ``prefetch`` and
``prefetch_write`` are hints that change no value and never fault, whatever the index (in
the array, past its end, negative, or from a NaN); ``index`` reads the same element as a
signed index."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reliefops.engines import _numba

pytestmark = pytest.mark.skipif(not _numba.AVAILABLE, reason="numba is not installed")


@_numba.njit
def _sum_with_hints(values, offsets, write):
    total = 0.0
    for k in range(values.size):
        ahead = k + offsets[k % offsets.size]
        if write:
            _numba.prefetch_write(values, ahead)
        else:
            _numba.prefetch(values, ahead)
        total += values[k]
    return total


@_numba.njit
def _hint_from_float(values, x):
    # a NaN or an infinite point turned into an index, as a kernel's unchecked tap would be
    _numba.prefetch(values, int(x))
    return values[_numba.index(1)]


@pytest.mark.parametrize("write", [False, True])
def test_prefetch_changes_nothing_and_never_faults(write):
    values = np.arange(1000, dtype=np.float64)
    before = values.copy()
    # in range, just past the end, far past it, negative, far negative
    offsets = np.array([0, 7, 1000, 1 << 40, -5, -(1 << 40)], dtype=np.int64)
    assert _sum_with_hints(values, offsets, write) == before.sum()
    assert np.array_equal(values, before)


@pytest.mark.parametrize("x", [math.nan, math.inf, -math.inf, 1e300, -1e300])
def test_prefetch_of_an_index_from_a_non_finite_point_reads_nothing_wrong(x):
    values = np.arange(4, dtype=np.float32)
    assert _hint_from_float(values, x) == 1.0


@_numba.njit
def _signed_and_unsigned(values, k):
    return values[k], values[_numba.index(k)]


def test_unsigned_index_reads_the_element_a_signed_one_does():
    values = np.arange(10.0) * 3
    for k in range(10):
        signed, unsigned = _signed_and_unsigned(values, k)
        assert signed == unsigned == values[k]
