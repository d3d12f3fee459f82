"""Compiled CPU visibility kernel of the mesh rasteriser (numba).

The vectorised torch rasteriser in :mod:`reliefops.ops.raster` runs on any device, but on the
CPU its ~60 whole-array passes cost far more than the arithmetic: a scanline loop over the
triangles, compiled, does the same work in one pass and keeps a warped 256x256 texel grid
within a small multiple of ``cv2.warpFrame``.  Both produce the same thing, per covered
sample: the winning triangle's three vertex ids and barycentrics; the attribute
interpolation that follows is shared torch code (so gradients w.r.t. attributes flow the same
way).  The two engines are tested against each other.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a declared dependency; the import guard only keeps `import reliefops` light.
    import numba

    _njit = numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy")
    _prange = numba.prange
    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    AVAILABLE = False
    _prange = range

    def _njit(f):
        return f


_EDGE_EPS = 1e-4


@_njit
def _visibility(px, py, weight, valid, front, ho, wo, best_w, best_tri, best_bary):  # noqa: C901
    """Z-buffered scanline rasterisation of the two triangles of every cell.

    px, py, weight: (B, Hv, Wv) float64; valid: (B, Hv, Wv) bool; front: (B,) float64.
    Writes best_w (B, ho, wo) (0 = empty), best_tri (B, ho, wo) (cell*2 + k, -1 = empty),
    best_bary (B, ho, wo, 3).
    """
    batch, hv, wv = px.shape
    for b in _prange(batch):
        for i in range(hv - 1):
            for j in range(wv - 1):
                for k in range(2):
                    if k == 0:
                        i0, j0, i1, j1, i2, j2 = i, j, i, j + 1, i + 1, j
                    else:
                        i0, j0, i1, j1, i2, j2 = i + 1, j + 1, i + 1, j, i, j + 1
                    if not (valid[b, i0, j0] and valid[b, i1, j1] and valid[b, i2, j2]):
                        continue
                    x0, y0 = px[b, i0, j0], py[b, i0, j0]
                    x1, y1 = px[b, i1, j1], py[b, i1, j1]
                    x2, y2 = px[b, i2, j2], py[b, i2, j2]
                    e1x, e1y = x1 - x0, y1 - y0
                    e2x, e2y = x2 - x0, y2 - y0
                    det = e1x * e2y - e2x * e1y
                    if det * front[b] <= 1e-12:
                        continue
                    ymin = min(y0, min(y1, y2))
                    ymax = max(y0, max(y1, y2))
                    r0 = max(int(math.ceil(ymin - _EDGE_EPS)), 0)
                    r1 = min(int(math.floor(ymax + _EDGE_EPS)), ho - 1)
                    if r1 < r0:
                        continue
                    xmin_t = min(x0, min(x1, x2))
                    xmax_t = max(x0, max(x1, x2))
                    if xmax_t + _EDGE_EPS < 0 or xmin_t - _EDGE_EPS > wo - 1:
                        continue
                    w0, w1, w2 = weight[b, i0, j0], weight[b, i1, j1], weight[b, i2, j2]
                    tri = (i * (wv - 1) + j) * 2 + k
                    for r in range(r0, r1 + 1):
                        yr = float(r)
                        lo = np.inf
                        hi = -np.inf
                        for e in range(3):
                            if e == 0:
                                xa, ya, xb, yb = x0, y0, x1, y1
                            elif e == 1:
                                xa, ya, xb, yb = x1, y1, x2, y2
                            else:
                                xa, ya, xb, yb = x2, y2, x0, y0
                            # canonical edge order: both triangles sharing an edge compute
                            # bit-identical crossings, so inclusive rounding leaves no cracks
                            if ya > yb or (ya == yb and xa > xb):
                                xa, ya, xb, yb = xb, yb, xa, ya
                            if yr < ya - _EDGE_EPS or yr > yb + _EDGE_EPS:
                                continue
                            span = yb - ya
                            if span <= 0:
                                lo = min(lo, xa)
                                hi = max(hi, xb)
                            else:
                                t = (yr - ya) / span
                                t = min(max(t, 0.0), 1.0)
                                xc = xa + t * (xb - xa)
                                lo = min(lo, xc)
                                hi = max(hi, xc)
                        if hi < lo:
                            continue
                        c0 = max(int(math.ceil(lo - _EDGE_EPS)), 0)
                        c1 = min(int(math.floor(hi + _EDGE_EPS)), wo - 1)
                        for c in range(c0, c1 + 1):
                            dx = c - x0
                            dy = yr - y0
                            l1 = (dx * e2y - e2x * dy) / det
                            l2 = (e1x * dy - dx * e1y) / det
                            l1 = min(max(l1, 0.0), 1.0)
                            l2 = min(max(l2, 0.0), 1.0)
                            l0 = max(1.0 - l1 - l2, 0.0)
                            norm = l0 + l1 + l2
                            l0 /= norm
                            l1 /= norm
                            l2 /= norm
                            wfrag = l0 * w0 + l1 * w1 + l2 * w2
                            if wfrag > best_w[b, r, c]:
                                best_w[b, r, c] = wfrag
                                best_tri[b, r, c] = tri
                                best_bary[b, r, c, 0] = l0
                                best_bary[b, r, c, 1] = l1
                                best_bary[b, r, c, 2] = l2


def visibility(px: np.ndarray, py: np.ndarray, weight: np.ndarray, valid: np.ndarray,
               front: np.ndarray, size: tuple[int, int]):
    """Run the kernel; returns ``(best_w, best_tri, best_bary)`` NumPy arrays."""
    batch = px.shape[0]
    ho, wo = size
    best_w = np.zeros((batch, ho, wo), dtype=np.float64)
    best_tri = np.full((batch, ho, wo), -1, dtype=np.int64)
    best_bary = np.zeros((batch, ho, wo, 3), dtype=np.float64)
    _visibility(np.ascontiguousarray(px, dtype=np.float64),
                np.ascontiguousarray(py, dtype=np.float64),
                np.ascontiguousarray(weight, dtype=np.float64),
                np.ascontiguousarray(valid, dtype=np.bool_),
                np.ascontiguousarray(front, dtype=np.float64), ho, wo, best_w, best_tri, best_bary)
    return best_w, best_tri, best_bary
