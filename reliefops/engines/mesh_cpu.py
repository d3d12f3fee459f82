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

import functools
import math

import numpy as np

from reliefops.engines import _threads
from reliefops.engines._numba import AVAILABLE  # noqa: F401  (re-exported)
from reliefops.engines._numba import index as _index
from reliefops.engines._numba import njit as _njit
from reliefops.engines._numba import njit_inline as _njit_inline
from reliefops.engines._numba import prefetch as _prefetch
from reliefops.engines._scratch import ScratchPool
from reliefops.engines._sync import claim, item_done, team_begin, team_end, wait_done
from reliefops.engines._threads import run_tasks, run_team

_EDGE_EPS = 1e-4
# Whether render_mesh z-tests the single-sample cells in their own vectorised pass (the
# kernel's ``single_pass``): always, but for the tests that compare it with drawing those
# cells cell by cell, bit for bit.
SINGLE_SAMPLE_PASS = True
# Barycentric tolerance of the small-triangle path (same role as _EDGE_EPS).
_BARY_EPS = 1e-7


@_njit_inline
def _row_span(x0, y0, x1, y1, x2, y2, yr):
    """The x-interval of triangle (x0, y0), (x1, y1), (x2, y2) on the row ``y = yr``
    (``lo > hi`` when the row misses it), from the crossings of its three edges.

    Each edge is put in a canonical order (by y, then x), so the two triangles that share an
    edge compute bit-identical crossings: with the callers' inclusive rounding (and
    ``_EDGE_EPS``) a sample on a shared edge is covered by at least one of them, no cracks.
    """
    lo = np.inf
    hi = -np.inf
    for e in range(3):
        if e == 0:
            xa, ya, xb, yb = x0, y0, x1, y1
        elif e == 1:
            xa, ya, xb, yb = x1, y1, x2, y2
        else:
            xa, ya, xb, yb = x2, y2, x0, y0
        if ya > yb or (ya == yb and xa > xb):
            xa, ya, xb, yb = xb, yb, xa, ya
        if yr < ya - _EDGE_EPS or yr > yb + _EDGE_EPS:
            continue
        span = yb - ya
        if span <= 0:  # a horizontal edge on the row covers its whole extent
            lo = min(lo, xa)
            hi = max(hi, xb)
        else:
            t = min(max((yr - ya) / span, 0.0), 1.0)
            xc = xa + t * (xb - xa)
            lo = min(lo, xc)
            hi = max(hi, xc)
    return lo, hi


@_njit_inline
def _clamped_barycentric(dx, dy, e1x, e1y, e2x, e2y, det):
    """Barycentrics of the point ``(x0 + dx, y0 + dy)`` in the triangle with edges ``e1``,
    ``e2`` from vertex 0 (``det = e1 x e2``), clamped into the triangle and renormalised:
    samples the conservative rasteriser admits just outside an edge interpolate as if on it."""
    l1 = min(max((dx * e2y - e2x * dy) / det, 0.0), 1.0)
    l2 = min(max((e1x * dy - dx * e1y) / det, 0.0), 1.0)
    l0 = max(1.0 - l1 - l2, 0.0)
    norm = l0 + l1 + l2
    return l0 / norm, l1 / norm, l2 / norm


@_njit
def _visibility_crossing(b, tri, hom, near, weight, i0, j0, i1, j1, i2, j2, front, ho, wo,
                         poly_x, poly_y, best_w, best_tri, best_bary):
    """:func:`_visibility` of a triangle with one or two vertices behind the near plane:
    rasterised homogeneously over its clipped polygon (see :func:`_raster_crossing`); the
    barycentrics handed back are ``l_i / w_i`` (``l_i`` the homogeneous ones times ``1/z``),
    so that the caller's interpolation with the vertex weights (nonzero) is perspective
    correct."""
    ax, ay, az = hom[b, 0, i0, j0], hom[b, 1, i0, j0], hom[b, 2, i0, j0]
    bx, by, bz = hom[b, 0, i1, j1], hom[b, 1, i1, j1], hom[b, 2, i1, j1]
    cx, cy, cz = hom[b, 0, i2, j2], hom[b, 1, i2, j2], hom[b, 2, i2, j2]
    e0x, e0y, e0z, e1x, e1y, e1z, e2x, e2y, e2z, det, ok = _homogeneous_setup(
        ax, ay, az, bx, by, bz, cx, cy, cz, front)
    if not ok or not _clip_to_near(ax, ay, az, bx, by, bz, cx, cy, cz, near, poly_x, poly_y):
        return
    w0, w1, w2 = weight[b, i0, j0], weight[b, i1, j1], weight[b, i2, j2]
    r0, r1 = _sample_bounds(min(min(poly_y[0], poly_y[1]), min(poly_y[2], poly_y[3])),
                            max(max(poly_y[0], poly_y[1]), max(poly_y[2], poly_y[3])), ho)
    for r in range(r0, r1 + 1):
        yr = float(r)
        lo, hi = _polygon_row_span(poly_x, poly_y, yr)
        if hi < lo:
            continue
        s0, s1 = _sample_bounds(lo, hi, wo)
        for c in range(s0, s1 + 1):
            lw0, lw1, lw2 = _homogeneous_weights(float(c), yr, e0x, e0y, e0z, e1x, e1y, e1z,
                                                 e2x, e2y, e2z, det)
            wfrag = lw0 + lw1 + lw2
            if wfrag > 0 and wfrag > best_w[b, r, c]:
                best_w[b, r, c] = wfrag
                best_tri[b, r, c] = tri
                best_bary[b, r, c, 0] = lw0 / w0
                best_bary[b, r, c, 1] = lw1 / w1
                best_bary[b, r, c, 2] = lw2 / w2


@_njit_inline
def _cell_triangle(i, j, along_ad, k):
    """Vertex indices ``(i0, j0, i1, j1, i2, j2)`` of triangle ``k`` (0 or 1) of cell
    ``(i, j)``: ``v[i,j] v[i,j+1] v[i+1,j]`` and ``v[i+1,j+1] v[i+1,j] v[i,j+1]``, or, split
    along A-D, ``v[i,j] v[i,j+1] v[i+1,j+1]`` and ``v[i,j] v[i+1,j+1] v[i+1,j]``."""
    if along_ad:
        if k == 0:
            return i, j, i, j + 1, i + 1, j + 1
        return i, j, i + 1, j + 1, i + 1, j
    if k == 0:
        return i, j, i, j + 1, i + 1, j
    return i + 1, j + 1, i + 1, j, i, j + 1


@_njit
def _visibility(px, py, weight, valid, front, diagonal, ho, wo, best_w, best_tri,
                best_bary, hom, near, drop):  # noqa: C901
    """Z-buffered scanline rasterisation of the two triangles of every cell.

    px, py, weight: (B, Hv, Wv) float64; valid: (B, Hv, Wv) bool; front: (B,) float64;
    diagonal: (B, Hv-1, Wv-1) bool (True: the cell is split along v[i,j]-v[i+1,j+1], see
    :func:`reliefops.ops.raster.rasterize_grid_mesh` for the vertex order);
    hom: (B, 3, Hv, Wv) homogeneous pixels (third component camera z), or (0, 3, 1, 1)
    when every vertex is in front: then a vertex is behind the near plane where
    ``hom[:, 2] <= near``, triangles with one or two such vertices are rasterised
    homogeneously (:func:`_visibility_crossing`) and those with three dropped.
    drop: (B, Hv-1, Wv-1, 2) bool, True for the triangles not to draw, or (0, 1, 1, 2) for
    none.
    Writes best_w (B, ho, wo) (0 = empty), best_tri (B, ho, wo) (cell*2 + k, -1 = empty),
    best_bary (B, ho, wo, 3).
    """
    batch, hv, wv = px.shape
    has_hom = hom.shape[0] > 0
    has_drop = drop.shape[0] > 0
    poly_x, poly_y = np.empty(4), np.empty(4)
    for b in range(batch):
        for i in range(hv - 1):
            for j in range(wv - 1):
                along_ad = diagonal[b, i, j]
                for k in range(2):
                    i0, j0, i1, j1, i2, j2 = _cell_triangle(i, j, along_ad, k)
                    if not (valid[b, i0, j0] and valid[b, i1, j1] and valid[b, i2, j2]):
                        continue
                    if has_drop and drop[b, i, j, k]:
                        continue
                    if has_hom:
                        behind = ((hom[b, 2, i0, j0] <= near) + (hom[b, 2, i1, j1] <= near)
                                  + (hom[b, 2, i2, j2] <= near))
                        if behind == 3:
                            continue
                        if behind > 0:
                            _visibility_crossing(b, (i * (wv - 1) + j) * 2 + k, hom, near,
                                                 weight, i0, j0, i1, j1, i2, j2, front[b],
                                                 ho, wo, poly_x, poly_y, best_w, best_tri,
                                                 best_bary)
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
                        lo, hi = _row_span(x0, y0, x1, y1, x2, y2, yr)
                        if hi < lo:
                            continue
                        c0 = max(int(math.ceil(lo - _EDGE_EPS)), 0)
                        c1 = min(int(math.floor(hi + _EDGE_EPS)), wo - 1)
                        for c in range(c0, c1 + 1):
                            l0, l1, l2 = _clamped_barycentric(c - x0, yr - y0, e1x, e1y,
                                                              e2x, e2y, det)
                            wfrag = l0 * w0 + l1 * w1 + l2 * w2
                            if wfrag > best_w[b, r, c]:
                                best_w[b, r, c] = wfrag
                                best_tri[b, r, c] = tri
                                best_bary[b, r, c, 0] = l0
                                best_bary[b, r, c, 1] = l1
                                best_bary[b, r, c, 2] = l2


def visibility(px: np.ndarray, py: np.ndarray, weight: np.ndarray, valid: np.ndarray,
               front: np.ndarray, size: tuple[int, int], diagonal: np.ndarray,
               homogeneous: np.ndarray | None = None, near: float = 0.0,
               drop: np.ndarray | None = None):
    """Run the kernel; returns ``(best_w, best_tri, best_bary)`` NumPy arrays.
    ``homogeneous``: None, or ``(B, 3, Hv, Wv)`` homogeneous pixels whose third component
    is camera z, for triangles crossing the plane ``z = near`` (see :func:`_visibility`);
    ``drop``: None, or ``(B, Hv-1, Wv-1, 2)`` bool, the triangles not to draw."""
    if homogeneous is None:
        homogeneous = np.zeros((0, 3, 1, 1))
    if drop is None:
        drop = np.zeros((0, 1, 1, 2), dtype=np.bool_)
    batch = px.shape[0]
    ho, wo = size
    best_w = np.zeros((batch, ho, wo), dtype=np.float64)
    best_tri = np.full((batch, ho, wo), -1, dtype=np.int64)
    best_bary = np.zeros((batch, ho, wo, 3), dtype=np.float64)
    _visibility(np.ascontiguousarray(px, dtype=np.float64),
                np.ascontiguousarray(py, dtype=np.float64),
                np.ascontiguousarray(weight, dtype=np.float64),
                np.ascontiguousarray(valid, dtype=np.bool_),
                np.ascontiguousarray(front, dtype=np.float64),
                np.ascontiguousarray(diagonal, dtype=np.bool_), ho, wo, best_w, best_tri,
                best_bary, np.ascontiguousarray(homogeneous, dtype=np.float64), float(near),
                np.ascontiguousarray(drop, dtype=np.bool_))
    return best_w, best_tri, best_bary


@_njit_inline
def _sample_bounds(lo, hi, size):
    """The integer samples ``ceil(lo - eps) .. floor(hi + eps)`` clipped to ``[0, size)``;
    clamped before the integer conversion (a vertex near the camera plane may project
    arbitrarily far, and a float beyond int64 has no integer)."""
    first = max(int(math.ceil(max(lo - _EDGE_EPS, -1.0))), 0)
    last = min(int(math.floor(min(hi + _EDGE_EPS, size + 1.0))), size - 1)
    return first, last


@_njit_inline
def _perspective_attributes(lw0, lw1, lw2, inv, u0, v0, d0, u1, v1, d1, u2, v2, d2):
    """The perspective-correct ``u, v, d`` of a fragment with barycentrics times vertex
    ``w`` ``lw`` and ``inv`` = 1 / their sum (the fragment's ``z``)."""
    return ((lw0 * u0 + lw1 * u1 + lw2 * u2) * inv, (lw0 * v0 + lw1 * v1 + lw2 * v2) * inv,
            (lw0 * d0 + lw1 * d1 + lw2 * d2) * inv)


@_njit_inline
def _write_fragment(r, c, lw0, lw1, lw2, u0, v0, d0, u1, v1, d1, u2, v2, d2, out_u, out_v,
                    out_d, best_w):
    """The z-test of a fragment with barycentrics ``l`` times vertex ``w = 1/z`` (``lw``):
    its ``1/z`` is their sum; if nearer than the pixel's, write it and the
    perspective-correct attributes."""
    wfrag = lw0 + lw1 + lw2
    if wfrag > best_w[r, c]:
        best_w[r, c] = wfrag
        out_u[r, c], out_v[r, c], out_d[r, c] = _perspective_attributes(
            lw0, lw1, lw2, 1.0 / wfrag, u0, v0, d0, u1, v1, d1, u2, v2, d2)


@_njit_inline
def _edge_functions(r, c, x0, y0, e1x, e1y, e2x, e2y, det, front):
    """The unnormalised barycentrics ``det * l1``, ``det * l2`` of sample ``(c, r)`` in the
    triangle of vertex 0 and edges ``e1``, ``e2`` (``det = e1 x e2``, of the sign
    ``front``), and whether the sample lies outside it (a barycentric below
    ``-_BARY_EPS``)."""
    dy = r - y0
    dx = c - x0
    a1 = dx * e2y - e2x * dy
    a2 = e1x * dy - dx * e1y
    a0 = det - a1 - a2
    # Scaled by ``front`` (the sign of ``det``) the edge functions are ``|det| * l``: the
    # test must see them so, or for a clockwise triangle the minimum picks the wrong one.
    return a1, a2, min(a0 * front, min(a1 * front, a2 * front)) < -_BARY_EPS * det * front


@_njit_inline
def _vertex_weights(a1, a2, det, w0, w1, w2):
    """The barycentrics of :func:`_edge_functions`, clamped to 0 from below, times the
    vertices' ``w = 1/z``."""
    inv_det = 1.0 / det
    l1 = a1 * inv_det
    l2 = a2 * inv_det
    return max(1.0 - l1 - l2, 0.0) * w0, max(l1, 0.0) * w1, max(l2, 0.0) * w2


@_njit_inline
def _sample_triangle(r, c, x0, y0, w0, u0, v0, d0, e1x, e1y, e2x, e2y, det, front, w1, u1, v1,
                     d1, w2, u2, v2, d2, out_u, out_v, out_d, best_w):
    """z-test sample ``(c, r)`` against the triangle of vertex 0 and edges ``e1``, ``e2``
    (``det = e1 x e2``, of the sign ``front``) and write its perspective-correct attributes
    if it wins.

    Inside means barycentrics >= -_BARY_EPS, a tolerance that includes samples on shared
    edges from both sides (no cracks).  It is tested on the unnormalised edge functions
    ``det * l``, so the division by ``det`` happens only for samples inside (most tested
    samples are not, and a branch waiting on a division is a slow branch to mispredict).
    """
    a1, a2, outside = _edge_functions(r, c, x0, y0, e1x, e1y, e2x, e2y, det, front)
    if outside:
        return
    lw0, lw1, lw2 = _vertex_weights(a1, a2, det, w0, w1, w2)
    _write_fragment(r, c, lw0, lw1, lw2, u0, v0, d0, u1, v1, d1, u2, v2, d2, out_u, out_v,
                    out_d, best_w)


@_njit_inline
def _raster_triangle(x0, y0, w0, u0, v0, d0, x1, y1, w1, u1, v1, d1, x2, y2, w2, u2, v2, d2,
                     front, ho, wo, out_u, out_v, out_d, best_w):
    """One triangle whose cell covers many samples (magnified): conservative scanline
    spans (:func:`_row_span`), or its box's samples when that box is small."""
    e1x, e1y = x1 - x0, y1 - y0
    e2x, e2y = x2 - x0, y2 - y0
    det = e1x * e2y - e2x * e1y
    if det * front <= 1e-12 or not min(w0, min(w1, w2)) > 0:  # back face, or unusable vertex
        return
    r0, r1 = _sample_bounds(min(y0, min(y1, y2)), max(y0, max(y1, y2)), ho)
    c0, c1 = _sample_bounds(min(x0, min(x1, x2)), max(x0, max(x1, x2)), wo)
    if r1 < r0 or c1 < c0:
        return
    if (r1 - r0 + 1) * (c1 - c0 + 1) <= 16:
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                _sample_triangle(r, c, x0, y0, w0, u0, v0, d0, e1x, e1y, e2x, e2y, det, front,
                                 w1, u1, v1, d1, w2, u2, v2, d2, out_u, out_v, out_d, best_w)
        return
    for r in range(r0, r1 + 1):
        yr = float(r)
        lo, hi = _row_span(x0, y0, x1, y1, x2, y2, yr)
        if hi < lo:
            continue
        s0, s1 = _sample_bounds(lo, hi, wo)
        for c in range(s0, s1 + 1):
            l0, l1, l2 = _clamped_barycentric(c - x0, yr - y0, e1x, e1y, e2x, e2y, det)
            _write_fragment(r, c, l0 * w0, l1 * w1, l2 * w2, u0, v0, d0, u1, v1, d1, u2, v2,
                            d2, out_u, out_v, out_d, best_w)


@_njit_inline
def _polygon_row_span(poly_x, poly_y, yr):
    """:func:`_row_span` of the convex polygon ``poly_x, poly_y`` (4 vertices in order; a
    triangle repeats one): the x-interval it covers on the row ``y = yr``."""
    lo = np.inf
    hi = -np.inf
    for e in range(4):
        xa, ya = poly_x[e], poly_y[e]
        xb, yb = poly_x[(e + 1) % 4], poly_y[(e + 1) % 4]
        if ya > yb or (ya == yb and xa > xb):
            xa, ya, xb, yb = xb, yb, xa, ya
        if yr < ya - _EDGE_EPS or yr > yb + _EDGE_EPS:
            continue
        span = yb - ya
        if span <= 0:
            lo = min(lo, xa)
            hi = max(hi, xb)
        else:
            t = min(max((yr - ya) / span, 0.0), 1.0)
            xc = xa + t * (xb - xa)
            lo = min(lo, xc)
            hi = max(hi, xc)
    return lo, hi


@_njit_inline
def _clip_to_near(ax, ay, az, bx, by, bz, cx, cy, cz, near, poly_x, poly_y):
    """The part of triangle ``a, b, c`` (homogeneous pixels, third component camera z) in
    front of the plane ``z = near`` (Sutherland-Hodgman), projected to pixels into
    ``poly_x, poly_y``: 3 or 4 vertices in order, the last repeated to make 4.  For a
    triangle with one or two vertices behind the plane.  Returns False when nothing is
    left."""
    count = 0
    for e in range(3):
        if e == 0:
            px, py, pz, qx, qy, qz = ax, ay, az, bx, by, bz
        elif e == 1:
            px, py, pz, qx, qy, qz = bx, by, bz, cx, cy, cz
        else:
            px, py, pz, qx, qy, qz = cx, cy, cz, ax, ay, az
        if pz > near and count < 4:
            poly_x[count] = px / pz
            poly_y[count] = py / pz
            count += 1
        if (pz > near) != (qz > near) and count < 4:
            t = (near - pz) / (qz - pz)
            poly_x[count] = (px + t * (qx - px)) / near
            poly_y[count] = (py + t * (qy - py)) / near
            count += 1
    if count < 3:
        return False
    if count == 3:
        poly_x[3] = poly_x[2]
        poly_y[3] = poly_y[2]
    return True


@_njit_inline
def _homogeneous_setup(ax, ay, az, bx, by, bz, cx, cy, cz, front):
    """Homogeneous rasterisation (Olano & Greer 1997) of triangle ``a, b, c`` (homogeneous
    pixels ``h = K (R X + t)``): with ``M = [a b c]``, pixel ``p = (x, y, 1)`` has
    ``M^-1 p = adj(M) p / det M``, whose rows are ``b x c``, ``c x a``, ``a x b``.  Returns
    those rows, ``det M`` and whether the triangle faces the viewer: ``det M`` is
    ``z_a z_b z_c`` times the 2D signed area when all three are in front, so ``det M`` of
    the sign ``front`` is the 2D rule continued through the near plane."""
    e0x, e0y, e0z = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
    e1x, e1y, e1z = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax
    e2x, e2y, e2z = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    det = ax * e0x + ay * e0y + az * e0z
    scale = (math.sqrt(ax * ax + ay * ay + az * az) * math.sqrt(bx * bx + by * by + bz * bz)
             * math.sqrt(cx * cx + cy * cy + cz * cz))
    ok = det * front > 1e-12 * scale
    return e0x, e0y, e0z, e1x, e1y, e1z, e2x, e2y, e2z, det, ok


@_njit_inline
def _homogeneous_weights(c, r, e0x, e0y, e0z, e1x, e1y, e1z, e2x, e2y, e2z, det):
    """Barycentrics times ``1/z`` of pixel ``(c, r)`` in a triangle set up by
    :func:`_homogeneous_setup` (``l = M^-1 p``: perspective-correct barycentrics
    ``l / sum(l)``, ``sum(l) = 1/z``), clamped into the triangle; ``(0, 0, 0)`` outside it or
    behind the camera.  Inside is tested on the barycentrics with the tolerance
    ``_BARY_EPS`` of the 2D path (samples on an edge shared by two crossing triangles give
    exactly opposite edge functions, so both take them: no cracks)."""
    l0 = e0x * c + e0y * r + e0z
    l1 = e1x * c + e1y * r + e1z
    l2 = e2x * c + e2y * r + e2z
    total = l0 + l1 + l2
    if not total * det > 0:  # behind the camera (or on its plane)
        return 0.0, 0.0, 0.0
    tol = -_BARY_EPS * abs(total)
    if total < 0:
        l0, l1, l2, total = -l0, -l1, -l2, -total
    if min(l0, min(l1, l2)) < tol:
        return 0.0, 0.0, 0.0
    l0, l1, l2 = max(l0, 0.0), max(l1, 0.0), max(l2, 0.0)
    inv_z = total / abs(det)
    norm = inv_z / (l0 + l1 + l2)
    return l0 * norm, l1 * norm, l2 * norm


@_njit_inline
def _raster_crossing(ax, ay, az, ua, va, da, bx, by, bz, ub, vb, db, cx, cy, cz, uc, vc, dc,
                     front, near, ho, wo, poly_x, poly_y, out_u, out_v, out_d, best_w):
    """A triangle with one or two vertices behind the near plane (homogeneous pixels
    ``a, b, c``): its part in front of the plane, rasterised homogeneously over the rows
    and spans of that clipped polygon (clamped to the image)."""
    e0x, e0y, e0z, e1x, e1y, e1z, e2x, e2y, e2z, det, ok = _homogeneous_setup(
        ax, ay, az, bx, by, bz, cx, cy, cz, front)
    if not ok or not _clip_to_near(ax, ay, az, bx, by, bz, cx, cy, cz, near, poly_x, poly_y):
        return
    r0, r1 = _sample_bounds(min(min(poly_y[0], poly_y[1]), min(poly_y[2], poly_y[3])),
                            max(max(poly_y[0], poly_y[1]), max(poly_y[2], poly_y[3])), ho)
    for r in range(r0, r1 + 1):
        yr = float(r)
        lo, hi = _polygon_row_span(poly_x, poly_y, yr)
        if hi < lo:
            continue
        s0, s1 = _sample_bounds(lo, hi, wo)
        for c in range(s0, s1 + 1):
            lw0, lw1, lw2 = _homogeneous_weights(float(c), yr, e0x, e0y, e0z, e1x, e1y, e1z,
                                                 e2x, e2y, e2z, det)
            if lw0 + lw1 + lw2 > 0:
                _write_fragment(r, c, lw0, lw1, lw2, ua, va, da, ub, vb, db, uc, vc, dc,
                                out_u, out_v, out_d, best_w)


@_njit_inline
def _split_along_ad(da, db, dc, dd, ok_a, ok_b, ok_c, ok_d):
    """The diagonal rule of :func:`reliefops.ops.raster.cell_diagonals` for one cell with
    corners A = (i, j), B = (i, j + 1), C = (i + 1, j), D = (i + 1, j + 1): True to split
    along A-D.  Float64 on the same values, so the same choice bit for bit."""
    invalid = 4 - (int(ok_a) + int(ok_b) + int(ok_c) + int(ok_d))
    if invalid == 1:
        return not (ok_b and ok_c)
    gap_ad = abs(da - dd)
    gap_bc = abs(db - dc)
    return gap_ad < gap_bc or (gap_ad == gap_bc and da + dd > db + dc)


@_njit_inline
def _split_along_ad_flat(da, db, dc, dd, ok_a, ok_b, ok_c, ok_d):
    """:func:`_split_along_ad` without branches (bitwise operators on booleans: ``^ True``
    negates, where ``~`` would be Python's integer complement), for the vectorised row loop;
    the same choice bit for bit."""
    one_invalid = (ok_a ^ ok_b ^ ok_c ^ ok_d) & ((ok_a & ok_b) | (ok_c & ok_d))
    gap_ad = abs(da - dd)
    gap_bc = abs(db - dc)
    by_gap = (gap_ad < gap_bc) | ((gap_ad == gap_bc) & (da + dd > db + dc))
    return (one_invalid & ((ok_b & ok_c) ^ True)) | ((one_invalid ^ True) & by_gap)


@_njit_inline
def _either(condition, p, q):
    """Vertex ``p`` where ``condition``, else ``q`` (``(x, y, w, u, v, d)`` tuples), value by
    value: selects, not a branch, so a loop over cells that calls it still vectorises."""
    return (p[0] if condition else q[0], p[1] if condition else q[1],
            p[2] if condition else q[2], p[3] if condition else q[3],
            p[4] if condition else q[4], p[5] if condition else q[5])


@_njit_inline
def _cell_triangles(px0, py0, pw0, pd0, px1, py1, pw1, pd1, us, j, v0, v1, along_ad):
    """The two triangles of cell ``j`` between vertex rows 0 and 1 (pixel ``x, y``, ``w``
    and displacement per vertex; ``us`` the vertices' ``u``, ``v0``, ``v1`` the rows' ``v``),
    each three ``(x, y, w, u, v, d)`` vertices: with A = (0, j), B = (0, j + 1),
    C = (1, j), D = (1, j + 1), ABD and ADC when ``along_ad``, else ABC and DCB."""
    a = (px0[j], py0[j], pw0[j], us[j], v0, pd0[j])
    b = (px0[j + 1], py0[j + 1], pw0[j + 1], us[j + 1], v0, pd0[j + 1])
    c = (px1[j], py1[j], pw1[j], us[j], v1, pd1[j])
    d = (px1[j + 1], py1[j + 1], pw1[j + 1], us[j + 1], v1, pd1[j + 1])
    return ((a, b, _either(along_ad, d, c)),
            (_either(along_ad, a, d), _either(along_ad, d, c), _either(along_ad, c, b)))


@_njit_inline
def _raster_cell(px0, py0, pw0, pd0, px1, py1, pw1, pd1, us, j, v0, v1, r0, r1, c0, c1, front,
                 along_ad, out_u, out_v, out_d, best_w):
    """The two triangles of cell ``j`` between vertex rows 0 and 1 (A = (0, j),
    B = (0, j + 1), C = (1, j), D = (1, j + 1)): ABC and DCB, or ABD and ADC when
    ``along_ad``; the cell's box holds the samples ``r0..r1`` x ``c0..c1`` (not empty).

    A small box is tested sample by sample against both triangles.  Returns True when the
    box is too large for that and the caller must rasterise the two triangles by
    scanlines."""
    if (r1 - r0 + 1) * (c1 - c0 + 1) > 16:
        return True
    # The two triangles' vertices are selected first and sampled by one loop: a loop per
    # split doubled the inlined body of the hot row loop and cost about a fifth of the
    # kernel's time.
    first, second = _cell_triangles(px0, py0, pw0, pd0, px1, py1, pw1, pd1, us, j, v0, v1,
                                    along_ad)
    (xa, ya, wa, ua, sa, da), (xb, yb, wb, ub, sb, db), (x2, y2, w2, u2, s2, d2) = first
    ((qx0, qy0, qw0, qu0, qs0, qd0), (qx1, qy1, qw1, qu1, qs1, qd1),
     (qx2, qy2, qw2, qu2, qs2, qd2)) = second
    e1x, e1y = xb - xa, yb - ya
    e2x, e2y = x2 - xa, y2 - ya
    det0 = e1x * e2y - e2x * e1y
    f1x, f1y = qx1 - qx0, qy1 - qy0
    f2x, f2y = qx2 - qx0, qy2 - qy0
    det1 = f1x * f2y - f2x * f1y
    # front-facing, and no unusable vertex (w = 0)
    ok0 = det0 * front > 1e-12 and min(wa, min(wb, w2)) > 0
    ok1 = det1 * front > 1e-12 and min(qw0, min(qw1, qw2)) > 0
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            if ok0:
                _sample_triangle(r, c, xa, ya, wa, ua, sa, da, e1x, e1y, e2x, e2y, det0, front,
                                 wb, ub, sb, db, w2, u2, s2, d2, out_u, out_v, out_d, best_w)
            if ok1:
                _sample_triangle(r, c, qx0, qy0, qw0, qu0, qs0, qd0, f1x, f1y, f2x, f2y, det1,
                                 front, qw1, qu1, qs1, qd1, qw2, qu2, qs2, qd2, out_u, out_v,
                                 out_d, best_w)
    return False


@_njit_inline
def _single_sample(j, x0, y0, w0, d0, x1, y1, w1, d1, us, v0, v1, r, c, along_ad, front):
    """The fragment of cell ``j`` (vertex rows 0 and 1, corners as :func:`_raster_cell`) at
    its one sample ``(c, r)``: ``(1/z, u, v, displacement)``, 1/z -1.0 where neither of its
    triangles holds the sample.

    :func:`_raster_cell`'s two z-tests of that sample, without a branch: the same values bit
    for bit, and the same winner (the second triangle where its 1/z is strictly larger, as
    its z-test after the first's), so that the loop over a row's cells vectorises.  At 1-2x
    magnification nearly every cell holds one sample or none, and the two branches per
    cell of the sampled path (which triangle holds it) went either way half the time."""
    first, second = _cell_triangles(x0, y0, w0, d0, x1, y1, w1, d1, us, j, v0, v1, along_ad)
    (xa, ya, wa, ua, sa, da), (xb, yb, wb, ub, sb, db), (x2, y2, w2, u2, s2, d2) = first
    ((qx0, qy0, qw0, qu0, qs0, qd0), (qx1, qy1, qw1, qu1, qs1, qd1),
     (qx2, qy2, qw2, qu2, qs2, qd2)) = second
    w_first, u_first, v_first, d_first = _sample_weights(
        r, c, xa, ya, wa, ua, sa, da, xb - xa, yb - ya, x2 - xa, y2 - ya, front, wb, ub, sb, db,
        w2, u2, s2, d2)
    w_second, u_second, v_second, d_second = _sample_weights(
        r, c, qx0, qy0, qw0, qu0, qs0, qd0, qx1 - qx0, qy1 - qy0, qx2 - qx0, qy2 - qy0, front,
        qw1, qu1, qs1, qd1, qw2, qu2, qs2, qd2)
    take_second = w_second > w_first
    return (w_second if take_second else w_first, u_second if take_second else u_first,
            v_second if take_second else v_first, d_second if take_second else d_first)


@_njit_inline
def _sample_weights(r, c, x0, y0, w0, u0, v0, d0, e1x, e1y, e2x, e2y, front, w1, u1, v1, d1,
                    w2, u2, v2, d2):
    """:func:`_sample_triangle`'s fragment at ``(c, r)`` without a branch: ``(1/z, u, v,
    displacement)`` by the same expressions, 1/z -1.0 where it writes nothing (back face,
    unusable vertex, sample outside, or a 1/z that is not a number)."""
    det = e1x * e2y - e2x * e1y
    usable = (det * front > 1e-12) & (min(w0, min(w1, w2)) > 0)
    a1, a2, outside = _edge_functions(r, c, x0, y0, e1x, e1y, e2x, e2y, det, front)
    lw0, lw1, lw2 = _vertex_weights(a1, a2, det, w0, w1, w2)
    wfrag = lw0 + lw1 + lw2
    u, v, d = _perspective_attributes(lw0, lw1, lw2, 1.0 / wfrag, u0, v0, d0, u1, v1, d1,
                                      u2, v2, d2)
    # a NaN 1/z fails every z-test: the same as no fragment
    keep = usable & (outside ^ True) & (wfrag == wfrag)
    return wfrag if keep else -1.0, u, v, d


@_njit  # not inlined: rarely called, and kept out of the hot row loop's code
def _raster_crossing_cells(x0, y0, hz0, d0, t0, x1, y1, hz1, d1, t1, us, va, vc, near, front,
                           ho, wo, poly_x, poly_y, out_u, out_v, out_d, best_w):
    """The triangles of a row of cells (vertex rows 0 and 1, as :func:`_raster_cell`) that
    cross the near plane: those of the texture (no masked vertex) with one or two vertices
    behind it, which the 2D path dropped (their vertices behind have w = 0).  ``x, y``:
    pixels in front of the plane, homogeneous components behind it; ``hz``: camera z."""
    for j in range(x0.shape[0] - 1):
        ba, bb = hz0[j] <= near, hz0[j + 1] <= near
        bc, bd = hz1[j] <= near, hz1[j + 1] <= near
        if not (ba or bb or bc or bd) or (ba and bb and bc and bd):
            continue
        along_ad = _split_along_ad(d0[j], d0[j + 1], d1[j], d1[j + 1], t0[j], t0[j + 1],
                                   t1[j], t1[j + 1])
        ua, ub = us[j], us[j + 1]
        ok_a, ok_b, ok_c, ok_d = t0[j], t0[j + 1], t1[j], t1[j + 1]
        for k in range(2):
            # the vertex order of the 2D path: ABD and ADC, or ABC and DCB
            if along_ad:
                if k == 0:
                    first, second, third = 0, 1, 3
                else:
                    first, second, third = 0, 3, 2
            elif k == 0:
                first, second, third = 0, 1, 2
            else:
                first, second, third = 3, 2, 1
            n_behind = 0
            usable = True
            for corner in (first, second, third):
                if corner == 0:
                    n_behind += ba
                    usable &= ok_a
                elif corner == 1:
                    n_behind += bb
                    usable &= ok_b
                elif corner == 2:
                    n_behind += bc
                    usable &= ok_c
                else:
                    n_behind += bd
                    usable &= ok_d
            if not usable or n_behind == 0 or n_behind == 3:
                continue
            # corner attributes: A = (0, j), B = (0, j + 1), C = (1, j), D = (1, j + 1)
            if first == 0:
                p = (x0[j], y0[j], hz0[j], ua, va, d0[j])
            else:
                p = (x1[j + 1], y1[j + 1], hz1[j + 1], ub, vc, d1[j + 1])
            if second == 1:
                q = (x0[j + 1], y0[j + 1], hz0[j + 1], ub, va, d0[j + 1])
            elif second == 3:
                q = (x1[j + 1], y1[j + 1], hz1[j + 1], ub, vc, d1[j + 1])
            else:
                q = (x1[j], y1[j], hz1[j], ua, vc, d1[j])
            if third == 3:
                o = (x1[j + 1], y1[j + 1], hz1[j + 1], ub, vc, d1[j + 1])
            elif third == 2:
                o = (x1[j], y1[j], hz1[j], ua, vc, d1[j])
            else:
                o = (x0[j + 1], y0[j + 1], hz0[j + 1], ub, va, d0[j + 1])
            # homogeneous pixels: (x z, y z, z) in front of the plane, as stored behind it
            ps = p[2] if p[2] > near else 1.0
            qs = q[2] if q[2] > near else 1.0
            os = o[2] if o[2] > near else 1.0
            _raster_crossing(p[0] * ps, p[1] * ps, p[2], p[3], p[4], p[5],
                             q[0] * qs, q[1] * qs, q[2], q[3], q[4], q[5],
                             o[0] * os, o[1] * os, o[2], o[3], o[4], o[5], front, near, ho, wo,
                             poly_x, poly_y, out_u, out_v, out_d, best_w)


@_njit_inline
def _store_vertex(j, hx, hy, hz, d, near, x, y, w, disp, hz_row):
    """Vertex ``j`` of a row from its homogeneous pixel ``(hx, hy, hz)``: pixel ``x, y`` and
    ``w = 1/z`` in front of the near plane; behind it ``w = 0`` and ``x, y`` keep the
    homogeneous components (the 2D path never reads them, the triangles crossing the plane
    do).  Branch-free, so that the row loops calling it vectorise."""
    inv_z = 1.0 / hz if hz > near else 0.0
    scale = inv_z if hz > near else 1.0
    x[j] = hx * scale
    y[j] = hy * scale
    w[j] = inv_z
    disp[j] = d
    hz_row[j] = hz


@_njit_inline
def _draw_cells(cells, count, along_ad, x0, y0, w0, d0, x1, y1, w1, d1, us, va, vc, box_r0,
                box_r1, box_c0, box_c1, front, ho, wo, out_u, out_v, out_d, best_w):
    """Draw the cells ``cells[:count]`` of the row between vertex rows 0 and 1, all split
    along A-D (``along_ad``) or all along B-C: small boxes sample by sample, large ones as
    two triangles by scanlines."""
    for k in range(count):
        j = cells[k]
        if not _raster_cell(x0, y0, w0, d0, x1, y1, w1, d1, us, j, va, vc, box_r0[j],
                            box_r1[j], box_c0[j], box_c1[j], front, along_ad, out_u, out_v,
                            out_d, best_w):
            continue
        ua, ub = us[j], us[j + 1]
        if along_ad:  # ABD and ADC
            _raster_triangle(x0[j], y0[j], w0[j], ua, va, d0[j],
                             x0[j + 1], y0[j + 1], w0[j + 1], ub, va, d0[j + 1],
                             x1[j + 1], y1[j + 1], w1[j + 1], ub, vc, d1[j + 1],
                             front, ho, wo, out_u, out_v, out_d, best_w)
            _raster_triangle(x0[j], y0[j], w0[j], ua, va, d0[j],
                             x1[j + 1], y1[j + 1], w1[j + 1], ub, vc, d1[j + 1],
                             x1[j], y1[j], w1[j], ua, vc, d1[j],
                             front, ho, wo, out_u, out_v, out_d, best_w)
        else:  # ABC and DCB
            _raster_triangle(x0[j], y0[j], w0[j], ua, va, d0[j],
                             x0[j + 1], y0[j + 1], w0[j + 1], ub, va, d0[j + 1],
                             x1[j], y1[j], w1[j], ua, vc, d1[j],
                             front, ho, wo, out_u, out_v, out_d, best_w)
            _raster_triangle(x1[j + 1], y1[j + 1], w1[j + 1], ub, vc, d1[j + 1],
                             x1[j], y1[j], w1[j], ua, vc, d1[j],
                             x0[j + 1], y0[j + 1], w0[j + 1], ub, va, d0[j + 1],
                             front, ho, wo, out_u, out_v, out_d, best_w)


@_njit_inline
def _ring_offset(offset, edge, side):
    """The offset across the border of a ring vertex whose edge texel has ``offset`` across
    it (:func:`reliefops.ops.prewarp.vertex_offsets`): on the border (0), or, where the edge
    texel's vertex is moved, on that vertex (``edge`` +0.5 for the first ring, -0.5 for the
    last; clamped to the border on ``side``)."""
    if offset == 0.0:
        return 0.0
    if side < 0:
        return max(offset + edge, 0.0)
    return min(offset + edge, 0.0)


@_njit_inline
def _vertex_coordinate(k, count, size):
    """Source coordinate of vertex ``k`` of ``count`` along an axis of ``size`` texels: the
    texel centres, with the quad's border for the ring (0 and ``size``)."""
    return 0.0 if k == 0 else (float(size) if k == count - 1 else k - 0.5)


@_njit_inline
def _project_row(row, cb, drow, orow, mrow, has_offset, has_mask, hv, wv, height, width, us,
                 near, x1, y1, w1, d1, t1, hz1, off_u, off_v):
    """Project vertex row ``row`` (texel row ``drow`` of the displacement; ``orow`` its
    offsets when ``has_offset``, ``mrow`` its mask when ``has_mask``) into the row buffers
    ``x1, y1, w1, d1, t1, hz1`` (see :func:`_render_mesh`); ``off_u, off_v`` scratch."""
    ti = min(max(row - 1, 0), height - 1)
    v = _vertex_coordinate(row, hv, height)
    # row constants: x_h = base + u cu + d cd
    bx = cb[0, 0] + v * cb[2, 0]
    by = cb[0, 1] + v * cb[2, 1]
    bz = cb[0, 2] + v * cb[2, 2]
    # Branch-free, so that the compiler vectorises the row (w = 0 marks a vertex
    # behind the near plane; its x, y keep the homogeneous components, which the
    # 2D path never reads but the triangles crossing the plane do).
    # the coefficients in locals: read in the loop, they were read again at every vertex
    # (the compiler cannot tell that the row's stores leave them alone)
    cu0, cu1, cu2 = cb[1, 0], cb[1, 1], cb[1, 2]
    cd0, cd1, cd2 = cb[3, 0], cb[3, 1], cb[3, 2]
    if not has_offset:
        # The ring's two vertices read the edge texels; between them vertex j reads texel
        # j - 1, a plain stride the compiler vectorises (the clamped index kept the whole
        # row scalar).
        for j in (0, wv - 1):
            d = drow[min(max(j - 1, 0), width - 1)]
            u = us[j]
            _store_vertex(j, bx + u * cu0 + d * cd0, by + u * cu1 + d * cd1,
                          bz + u * cu2 + d * cd2, d, near, x1, y1, w1, d1, hz1)
        for j in range(1, wv - 1):
            d = drow[j - 1]
            u = us[j]
            hx = bx + u * cu0 + d * cd0
            hy = by + u * cu1 + d * cd1
            hz = bz + u * cu2 + d * cd2
            _store_vertex(j, hx, hy, hz, d, near, x1, y1, w1, d1, hz1)
    else:
        # Lateral offsets: the row's offsets with the ring's rules first (a short
        # loop with branches), then the same branch-free projection at the moved
        # (u, v): x_h = base + (u + ou) cu + ov cv + d cd.
        for j in range(wv):
            jj = min(max(j - 1, 0), width - 1)
            ou = float(orow[0, ti, jj])
            ov = float(orow[1, ti, jj])
            if j == 0:
                ou = _ring_offset(ou, 0.5, -1)
            elif j == wv - 1:
                ou = _ring_offset(ou, -0.5, 1)
            if row == 0:
                ov = _ring_offset(ov, 0.5, -1)
            elif row == hv - 1:
                ov = _ring_offset(ov, -0.5, 1)
            off_u[j] = ou
            off_v[j] = ov
        for j in range(wv):
            d = drow[min(max(j - 1, 0), width - 1)]
            u = us[j] + off_u[j]
            ov = off_v[j]
            hx = bx + u * cu0 + d * cd0 + ov * cb[2, 0]
            hy = by + u * cu1 + d * cd1 + ov * cb[2, 1]
            hz = bz + u * cu2 + d * cd2 + ov * cb[2, 2]
            _store_vertex(j, hx, hy, hz, d, near, x1, y1, w1, d1, hz1)
    if has_mask:  # masked-out texels are unusable vertices too
        for j in range(wv):
            t1[j] = mrow[min(max(j - 1, 0), width - 1)]
            if not t1[j]:
                x1[j] = 0.0
                y1[j] = 0.0
                w1[j] = 0.0


@_njit_inline
def bilinear_taps(x, y, width, height):
    """The bilinear footprint of point ``(x, y)`` (texel or pixel centres at integers, within
    ``0 <= x <= W - 1``, ``0 <= y <= H - 1``): ``(ix0, iy0, w_nw, w_ne, w_sw, w_se, right,
    below)``, the upper-left tap, the four weights, and whether the right and lower taps lie
    in the image (where they do not, their weight is 0 and ``grid_sample``'s zero padding
    adds nothing for them).  The tap is clamped into the image all the same: the callers
    index with it unchecked (and unsigned), so a point that broke the contract (a NaN)
    reads a wrong texel rather than memory outside the image."""
    ix0 = min(max(int(x), 0), width - 1)  # x >= 0: the floor
    iy0 = min(max(int(y), 0), height - 1)
    tx, ty = x - ix0, y - iy0
    return (ix0, iy0, (1.0 - tx) * (1.0 - ty), tx * (1.0 - ty), (1.0 - tx) * ty, tx * ty,
            ix0 + 1 < width, iy0 + 1 < height)


@_njit_inline
def prefetch_footprint(image, x, y):
    """Ask for the lines of the bilinear footprint of point ``(x, y)`` (texel centres at
    integers) in ``image`` ``(C, H, W)``, C-contiguous: both of its rows, every channel
    (:func:`reliefops.engines._numba.prefetch`).  The point is clamped into the image in
    an order that takes a NaN to 0, so an unwritten or empty pixel's point asks for a
    texel of the image, and the hint never changes a value."""
    height, width = image.shape[1], image.shape[2]
    tap = (int(min(height - 1.0, max(0.0, y))) * width
           + int(min(width - 1.0, max(0.0, x))))
    plane = height * width
    for ch in range(image.shape[0]):
        _prefetch(image, ch * plane + tap)
        _prefetch(image, ch * plane + tap + width)


@_njit_inline
def _fetch_texel(color, x, y, out, r, c):
    """``color`` ``(C, H, W)`` bilinearly at texel ``(x, y)`` (texel centres at integers,
    within ``0 <= x <= W - 1``, ``0 <= y <= H - 1``) into ``out[:, r, c]``: what
    ``grid_sample(align_corners=False, padding_mode="zeros")`` gives at that point (the right
    and lower neighbours beyond the last centre, whose weight is 0 there, add nothing)."""
    ix0, iy0, w_nw, w_ne, w_sw, w_se, right, below = bilinear_taps(
        x, y, color.shape[2], color.shape[1])
    # unsigned indices (see reliefops.engines._numba.index)
    x0, y0 = _index(ix0), _index(iy0)
    x1, y1 = _index(ix0 + 1), _index(iy0 + 1)
    for ch in range(color.shape[0]):
        value = color[ch, y0, x0] * w_nw
        if right:
            value += color[ch, y0, x1] * w_ne
        if below:
            value += color[ch, y1, x0] * w_sw
            if right:
                value += color[ch, y1, x1] * w_se
        out[ch, r, c] = value


# How many rows ahead of the one it fetches the output pass asks for the texture's lines
# (prefetch_rows_ahead), and for every how many pixels of that row.
FETCH_AHEAD_ROWS = 2
FETCH_AHEAD_STEP = 4


@_njit_inline
def prefetch_rows_ahead(texture, out_u, out_v, drawn, r, r_stop, c_begin, c_end, span_u,
                        span_v):
    """Ask for the texture's lines that row ``r + FETCH_AHEAD_ROWS`` will fetch (if it is
    below ``r_stop``), at every ``FETCH_AHEAD_STEP``-th pixel drawn there (``drawn > 0``:
    the mesh's ``1/z``, the splat's winner id, never 0 since that padded vertex is the
    ring's), at its ``u, v`` clamped as the fetch clamps them: by the time the output pass
    reaches that row, the lines have come.  A hint: it changes no value.  The fetch's
    loads were its stalls (the texture leaves the caches during the raster); on a loaded
    machine, where a miss costs most, the mesh kernel took 0.80-0.93x its time with this,
    0.99-1.00x at a quiet minute (paired)."""
    ra = r + FETCH_AHEAD_ROWS
    if ra >= r_stop:
        return
    row_u, row_v, row_drawn = out_u[ra], out_v[ra], drawn[ra]
    for c in range(c_begin, c_end, FETCH_AHEAD_STEP):
        if row_drawn[c] > 0:
            prefetch_footprint(texture, min(max(row_u[c], 0.5), span_u - 0.5) - 0.5,
                               min(max(row_v[c], 0.5), span_v - 0.5) - 0.5)


@_njit_inline
def _finish_rows(b, width, height, out_u, out_v, out_d, best_w, grid, mask, r_begin,
                 r_end, c_begin, c_end, color, out_color, r_stop):
    """The z-buffer held 1/z; hand back camera depth, +inf where nothing was drawn, and
    the normalised sampling grid of the fetch (view ``b``, within rows
    ``r_begin:r_end`` and columns ``c_begin:c_end``).  With a ``color`` ``(Bc, C, H, W)``
    (``Bc`` 0: none) its fetch instead of the grid: ``out_color[b]`` ``(C, ho, wo)``, 0
    where empty (:func:`_fetch_texel` at the grid's point), the texture's lines asked for
    a few rows ahead (:func:`prefetch_rows_ahead`; rows up to ``r_stop`` are drawn)."""
    sx, sy = 2.0 / width, 2.0 / height
    span_u, span_v = float(width), float(height)
    fetch = color.shape[0] > 0
    if fetch:
        texture = color[b if color.shape[0] > 1 else 0]
        fetched = out_color[b]
    for r in range(r_begin, r_end):
        if fetch:
            prefetch_rows_ahead(texture, out_u, out_v, best_w, r, r_stop, c_begin, c_end,
                                span_u, span_v)
        for c in range(c_begin, c_end):
            wz = best_w[r, c]
            mask[b, 0, r, c] = wz > 0
            if wz > 0:
                best_w[r, c] = 1.0 / wz
                # a weighted mean of border vertices can round past the border by an
                # ulp: the contract is coords within [0, W] x [0, H]
                u = min(max(out_u[r, c], 0.0), span_u)
                v = min(max(out_v[r, c], 0.0), span_v)
                out_u[r, c] = u
                out_v[r, c] = v
                uc = min(max(u, 0.5), span_u - 0.5)
                vc = min(max(v, 0.5), span_v - 0.5)
                if fetch:
                    _fetch_texel(texture, uc - 0.5, vc - 0.5, fetched, r, c)
                else:
                    grid[b, r, c, 0] = uc * sx - 1.0
                    grid[b, r, c, 1] = vc * sy - 1.0
            else:  # the public convention of an empty pixel
                best_w[r, c] = np.inf
                out_u[r, c] = np.nan
                out_v[r, c] = np.nan
                out_d[r, c] = 0.0
                if fetch:
                    for ch in range(fetched.shape[0]):
                        fetched[ch, r, c] = 0.0
                else:
                    grid[b, r, c, 0] = -3.0
                    grid[b, r, c, 1] = -3.0


@_njit
def _render_mesh(disp, valid_tex, coeffs, front, ho, wo, near, out, grid, mask,  # noqa: C901
                 offset, touched, color, out_color, first_cells, last_cells, finish,
                 single_pass):
    """Fused CPU path of ``render(method="mesh")``: project, rasterise, interpolate.

    disp: (Bd, H, W) displacement (float32 or float64);
    valid_tex: (Bm, H, W) bool (Bm = 0: no mask);
    coeffs: (B, 4, 3) with x_h = c0 + u c1 + v c2 + d c3 the homogeneous pixel of texel
    (u, v, d) (its third component is camera z); front: (B,) orientation of front faces.
    out: (B, 4, ho, wo): on return source u, v (NaN where empty), displacement seen (0 where
    empty) and camera depth (+inf where empty); slot 3 zero-filled on entry (the kernel
    z-tests on 1/z there), the others need no initial value.
    grid: (B, ho, wo, 2), any initial value; on return the ``grid_sample`` grid
    (``align_corners=False``) of the source texels, clamped to the texel centres (which is
    ``padding_mode="border"``) and far outside the image where empty, so
    ``padding_mode="zeros"`` fetches exactly 0 there.
    mask: (B, 1, ho, wo) bool, on return True where something was drawn.
    offset: (Bo, 2, H, W) lateral vertex offsets in texels (Bo = 0: none): the vertex of
    texel (u, v) is projected at (u + offset_u, v + offset_v), its attributes unchanged; the
    border ring as :func:`reliefops.ops.prewarp.vertex_offsets`.
    touched: (B, 4) int64, or (0, 4) for the whole view: on return each view's box of
    pixels its cells could draw, rows ``[0]:[1]`` and columns ``[2]:[3]`` (half-open; empty
    where nothing could be drawn); out, grid and mask are then written inside that box
    only (outside it nothing was drawn and they keep what they held: for a caller that
    reads the box alone, as :func:`reliefops.objects.render_object`'s composite, a view
    that covers a third of the image is finished in a third of the time).
    color: (Bc, C, H, W) the texture's colour to fetch (Bc 1 broadcasts), or (0, 1, 1, 1)
    for none; with it out_color (B, C, ho, wo) receives each pixel's bilinear fetch at its
    texel (0 where empty; ``grid_sample`` on the grid gives the same to rounding) and the
    grid is not written (any shape).
    first_cells, last_cells: the rows of cells drawn, ``first_cells <= k < last_cells``
    (row ``k`` between vertex rows ``k`` and ``k + 1``; all of them: 0 and ``H + 1``).
    finish: False leaves the z-buffer as drawn, for :func:`_merge_finish` (``out`` holds
    u, v, displacement and 1/z of each pixel's nearest fragment, 1/z 0 where none; grid,
    mask and out_color are not written); True finishes the pixels.
    single_pass: the cells whose box holds one sample z-tested from the branch-free pass
    (:func:`_single_sample`); False draws them cell by cell like the others, for the tests
    that hold the pass to that path (:data:`SINGLE_SAMPLE_PASS`).
    The vertex grid (texel centres plus the quad's border ring) is projected one row at a
    time into two row buffers that swap (whole-grid scratch arrays would be fresh pages
    every call, and first-touch page faults cost more than the projection itself); each new
    row then rasterises the row of cells above it.

    One view split between threads: each thread draws a contiguous range of the rows of
    cells into a z-buffer of its own (``finish`` False), and :func:`_merge_finish` takes at
    each pixel the fragment the single-threaded z-test keeps (see there): the same bits.
    """
    batch = coeffs.shape[0]
    bd, height, width = disp.shape
    bm = valid_tex.shape[0]
    bo = offset.shape[0]
    hv, wv = height + 2, width + 2
    us = np.empty(wv)
    vs = np.empty(hv)
    for j in range(wv):
        us[j] = _vertex_coordinate(j, wv, width)
    for i in range(hv):
        vs[i] = _vertex_coordinate(i, hv, height)
    # previous (x0 ...) and current (x1 ...) vertex row: pixel x, y, w = 1/z (0 for an
    # unusable vertex: behind the near plane or masked out), displacement
    x0, y0, w0, d0 = np.empty(wv), np.empty(wv), np.empty(wv), np.empty(wv)
    x1, y1, w1, d1 = np.empty(wv), np.empty(wv), np.empty(wv), np.empty(wv)
    # the texture's validity of the two vertex rows (the cells' diagonal rule reads it; w = 0
    # also marks vertices behind the near plane, which must not change the surface)
    t0, t1 = np.ones(wv, np.bool_), np.ones(wv, np.bool_)
    # camera z of the two vertex rows: the triangles that cross the near plane are
    # rasterised from the vertices' homogeneous pixels, (x z, y z, z) in front and (x, y, z)
    # behind, where x, y hold the homogeneous components rather than a pixel
    hz0, hz1 = np.empty(wv), np.empty(wv)
    poly_x, poly_y = np.empty(4), np.empty(4)
    # per cell of a row: its box of samples, and the list of cells with a sample
    box_r0, box_r1 = np.empty(wv, np.int64), np.empty(wv, np.int64)
    box_c0, box_c1 = np.empty(wv, np.int64), np.empty(wv, np.int64)
    cells, cells_ad = np.empty(wv, np.int64), np.empty(wv, np.int64)
    diagonal = np.empty(wv, np.bool_)  # per cell of a row: split along A-D
    # per cell of a row whose box holds one sample: its fragment there (1/z -1 for none)
    single_w, single_u = np.empty(wv), np.empty(wv)
    single_v, single_d = np.empty(wv), np.empty(wv)
    cells_one = np.empty(wv, np.int64)
    off_u, off_v = np.zeros(wv), np.zeros(wv)  # a vertex row's offsets (ring rules applied)
    no_offset = np.zeros((2, 1, 1), dtype=offset.dtype)
    track = touched.shape[0] > 0
    for b in range(batch):
        min_x, max_x, min_y, max_y = np.inf, -np.inf, np.inf, -np.inf
        crossing = False
        cb = coeffs[b]
        bb = b if bd > 1 else 0
        front_b = front[b]
        out_u, out_v, out_d, best_w = out[b, 0], out[b, 1], out[b, 2], out[b, 3]
        orows = offset[b if bo > 1 else 0] if bo > 0 else no_offset
        behind1 = 0
        for row in range(first_cells, last_cells + 1):
            x0, x1 = x1, x0
            y0, y1 = y1, y0
            w0, w1 = w1, w0
            d0, d1 = d1, d0
            t0, t1 = t1, t0
            hz0, hz1 = hz1, hz0
            ti = min(max(row - 1, 0), height - 1)
            mrow = valid_tex[b if bm > 1 else 0, ti] if bm > 0 else t1
            _project_row(row, cb, disp[bb, ti], orows, mrow, bo > 0, bm > 0, hv, wv,
                         height, width, us, near, x1, y1, w1, d1, t1, hz1, off_u, off_v)
            # how many of the row's vertices lie behind the near plane (a count vectorises,
            # where the minimum of the z's, a NaN-aware reduction, did not)
            behind0 = behind1
            behind1 = 0
            for j in range(wv):
                behind1 += hz1[j] <= near
            if track:
                # the hull of the usable vertices holds every triangle the 2D path draws (a
                # triangle with an unusable vertex, w = 0, is not drawn)
                for j in range(wv):
                    if w1[j] > 0:
                        min_x, max_x = min(min_x, x1[j]), max(max_x, x1[j])
                        min_y, max_y = min(min_y, y1[j]), max(max_y, y1[j])
            if row == first_cells:
                continue
            # The sample box of every cell of the row, in a loop the compiler vectorises;
            # then the cells whose box holds a sample are listed without a branch (at 1-2x
            # magnification a third to a half of the cells hold none, in no predictable
            # pattern).
            for j in range(wv - 1):
                box_r0[j], box_r1[j] = _sample_bounds(
                    min(min(y0[j], y0[j + 1]), min(y1[j], y1[j + 1])),
                    max(max(y0[j], y0[j + 1]), max(y1[j], y1[j + 1])), ho)
                box_c0[j], box_c1[j] = _sample_bounds(
                    min(min(x0[j], x0[j + 1]), min(x1[j], x1[j + 1])),
                    max(max(x0[j], x0[j + 1]), max(x1[j], x1[j + 1])), wo)
            # The cells whose box holds a sample, listed without a branch in two lists, one
            # per diagonal (the rule of cell_diagonals, branch-free so the loop vectorises).
            # Each list is drawn by its own copy of the cell code with the diagonal a
            # constant: one loop with the diagonal a variable cost a fifth of the kernel,
            # whatever its pattern (the compiler specialises the triangles' set-up on it).
            if bm > 0:
                for j in range(wv - 1):
                    diagonal[j] = _split_along_ad_flat(d0[j], d0[j + 1], d1[j], d1[j + 1],
                                                       t0[j], t0[j + 1], t1[j], t1[j + 1])
            else:  # every vertex valid: the rule is the gaps' comparison alone
                for j in range(wv - 1):
                    gap_ad = abs(d0[j] - d1[j + 1])
                    gap_bc = abs(d0[j + 1] - d1[j])
                    diagonal[j] = (gap_ad < gap_bc) | (
                        (gap_ad == gap_bc) & (d0[j] + d1[j + 1] > d0[j + 1] + d1[j]))
            va, vc = vs[row - 1], vs[row]
            # The cells whose box holds one sample: their fragments in one branch-free loop
            # the compiler vectorises (_single_sample), then z-tested in cell order.
            for j in range(wv - 1):
                one = single_pass & (box_r1[j] == box_r0[j]) & (box_c1[j] == box_c0[j])
                fw, fu, fv, fd = _single_sample(j, x0, y0, w0, d0, x1, y1, w1, d1, us, va,
                                                vc, float(box_r0[j]), float(box_c0[j]),
                                                diagonal[j], front_b)
                single_w[j] = fw if one else -1.0
                single_u[j] = fu
                single_v[j] = fv
                single_d[j] = fd
            count_one = 0
            for j in range(wv - 1):
                cells_one[count_one] = j
                count_one += single_w[j] > 0
            for k in range(count_one):
                j = cells_one[k]
                r, c = box_r0[j], box_c0[j]
                if single_w[j] > best_w[r, c]:
                    best_w[r, c] = single_w[j]
                    out_u[r, c] = single_u[j]
                    out_v[r, c] = single_v[j]
                    out_d[r, c] = single_d[j]
            # the other cells with a sample (all of them without ``single_pass``), in two
            # lists, one per diagonal
            count_bc = 0
            count_ad = 0
            for j in range(wv - 1):
                many = (box_r1[j] >= box_r0[j]) & (box_c1[j] >= box_c0[j]) & (
                    (box_r1[j] > box_r0[j]) | (box_c1[j] > box_c0[j]) | (single_pass ^ True))
                along_ad = diagonal[j]
                cells[count_bc] = j
                cells_ad[count_ad] = j
                count_bc += many & (along_ad ^ True)
                count_ad += many & along_ad
            _draw_cells(cells, count_bc, False, x0, y0, w0, d0, x1, y1, w1, d1, us, va, vc,
                        box_r0, box_r1, box_c0, box_c1, front_b, ho, wo, out_u, out_v, out_d,
                        best_w)
            _draw_cells(cells_ad, count_ad, True, x0, y0, w0, d0, x1, y1, w1, d1, us, va, vc,
                        box_r0, box_r1, box_c0, box_c1, front_b, ho, wo, out_u, out_v, out_d,
                        best_w)
            if front_b != 0 and behind0 + behind1 > 0:
                crossing = True  # triangles clipped at the near plane: the whole view
                _raster_crossing_cells(x0, y0, hz0, d0, t0, x1, y1, hz1, d1, t1, us, va, vc,
                                       near, front_b, ho, wo, poly_x, poly_y, out_u, out_v,
                                       out_d, best_w)
        r_begin, r_end, c_begin, c_end = 0, ho, 0, wo
        if track and not crossing:
            r_end = c_end = 0  # no usable vertex: nothing drawn
            if min_x <= max_x:
                r_begin, r_last = _sample_bounds(min_y, max_y, ho)
                c_begin, c_last = _sample_bounds(min_x, max_x, wo)
                r_end, c_end = max(r_last + 1, r_begin), max(c_last + 1, c_begin)
            if r_end <= r_begin or c_end <= c_begin:
                r_begin = r_end = c_begin = c_end = 0
        if track:
            touched[b, 0], touched[b, 1] = r_begin, r_end
            touched[b, 2], touched[b, 3] = c_begin, c_end
        if not finish:
            continue
        _finish_rows(b, width, height, out_u, out_v, out_d, best_w, grid, mask, r_begin,
                     r_end, c_begin, c_end, color, out_color, r_end)




@_njit
def _merge_finish(out, others, grid, mask, r_begin, r_end, color, out_color, width, height):
    """Rows ``r_begin:r_end`` of one view drawn in parts, then finished
    (:func:`_finish_rows`).

    ``out`` ``(1, 4, ho, wo)`` holds the first part's z-buffer (u, v, displacement, 1/z),
    ``others`` ``(P - 1, 4, ho, wo)`` the later parts', each drawn from a later range of the
    rows of cells.  The single-threaded z-test keeps, at each pixel, the first fragment of
    the largest 1/z in the cells' order (a tie keeps the earlier); that fragment is the
    winner of the first part holding that largest 1/z.  So each later part replaces the
    pixel only where its 1/z is strictly larger: the single-threaded result, bit for bit,
    wherever the parts are cut.
    """
    wo = out.shape[3]
    out_u, out_v, out_d, best_w = out[0, 0], out[0, 1], out[0, 2], out[0, 3]
    # a row at a time, merged then finished while it is in cache; merged
    # FETCH_AHEAD_ROWS rows before it is finished, so that the finish can ask for the
    # texture's lines of a merged row (_finish_rows)
    for r in range(r_begin, min(r_begin + FETCH_AHEAD_ROWS, r_end)):
        _merge_row(out_u, out_v, out_d, best_w, others, r, wo)
    for r in range(r_begin, r_end):
        if r + FETCH_AHEAD_ROWS < r_end:
            _merge_row(out_u, out_v, out_d, best_w, others, r + FETCH_AHEAD_ROWS, wo)
        _finish_rows(0, width, height, out_u, out_v, out_d, best_w, grid, mask, r, r + 1,
                     0, wo, color, out_color, r_end)


@_njit
def _split_view(state, bases, slots, spins, me, last, disp, valid_tex, coeffs, front, ho, wo,
                near, out, others, grid, mask, offset, no_box, color, out_color, cuts,
                row_cuts, bottom_first, single_pass):
    """Participant ``me`` of one view split between threads
    (:func:`reliefops.engines._threads.run_team`): it claims ranges of the rows of cells
    (``cuts``) and draws each into its z-buffer (range 0 into ``out``, range ``k`` into
    ``others[k - 1]``), then, once every range is drawn, claims bands of output rows
    (``row_cuts``) and merges and finishes each (:func:`_merge_finish`).  It claims range
    ``me`` first, then the band where the first range it drew lies: a thread that draws
    range ``k`` and finishes band ``k`` finds their pixels in its cache (the first cells
    lie at the bottom of the image with ``bottom_first``, band ``k`` is then row band
    ``P - 1 - k``).  ``last``: also wait until every band is finished.  Returns
    :func:`reliefops.engines._sync.team_end`'s outcome."""
    team_begin(state, slots, me)
    parts = cuts.shape[0] - 1
    height, width = disp.shape[1], disp.shape[2]
    first = -1
    while True:
        k = claim(state, bases, me, 0, parts, me % parts if first < 0 else first)
        if k < 0:
            break
        target = out if k == 0 else others[k - 1:k]
        # each part zeroes its own z-buffer (one thread zeroing them held the others up)
        _clear(target[0, 3])
        _render_mesh(disp, valid_tex, coeffs, front, ho, wo, near, target, grid, mask,
                     offset, no_box, color[:0], out_color, cuts[k], cuts[k + 1], False,
                     single_pass)
        item_done(state, bases, me, 0)
        if first < 0:
            first = k
    if not wait_done(state, bases, 0, parts):
        return team_end(state, bases, slots, me, last, 0, 0, spins)
    prefer = first if first >= 0 else me % parts
    while True:
        k = claim(state, bases, me, 1, parts, prefer)
        if k < 0:
            break
        band = parts - 1 - k if bottom_first else k
        _merge_finish(out, others, grid, mask, row_cuts[band], row_cuts[band + 1], color,
                      out_color, width, height)
        item_done(state, bases, me, 1)
    return team_end(state, bases, slots, me, last, 2, parts, spins)


@_njit_inline
def _merge_row(out_u, out_v, out_d, best_w, others, r, wo):
    """Row ``r`` of the later parts merged into the first's (see :func:`_merge_finish`)."""
    for p in range(others.shape[0]):
        part_u, part_v, part_d, part_w = (others[p, 0, r], others[p, 1, r],
                                          others[p, 2, r], others[p, 3, r])
        row_u, row_v, row_d, row_w = out_u[r], out_v[r], out_d[r], best_w[r]
        # selects, not branches: the loop vectorises (which part wins is a coin flip
        # along the seam between them)
        for c in range(wo):
            take = part_w[c] > row_w[c]
            row_u[c] = part_u[c] if take else row_u[c]
            row_v[c] = part_v[c] if take else row_v[c]
            row_d[c] = part_d[c] if take else row_d[c]
            row_w[c] = part_w[c] if take else row_w[c]


@_njit
def _clear(plane):
    """Zero a z-buffer plane (on the thread that then draws into it)."""
    for r in range(plane.shape[0]):
        for c in range(plane.shape[1]):
            plane[r, c] = 0.0


# The cost of one cell, and of finishing an empty pixel, against one drawn pixel, for
# balancing the split (on the benchmark view each part's time alone came within 10 % of
# the other's).
_CELL_COST = 1.0
_EMPTY_PIXEL_COST = 0.25


@_njit_inline
def _cut_evenly(weight, total, cuts):
    """``cuts`` ``(P + 1,)``: the ``P`` contiguous ranges of ``weight`` of about equal sums."""
    rows, parts = weight.shape[0], cuts.shape[0] - 1
    cuts[0] = 0
    cuts[parts] = rows
    part, running = 1, 0.0
    for k in range(rows):
        running += weight[k]
        while part < parts and running >= total * part / parts:
            cuts[part] = k + 1
            part += 1
    while part < parts:
        cuts[part] = rows
        part += 1


@_njit
def _balanced_cuts(cb, height, width, ho, wo, near, cuts, row_cuts):
    """Cut one view's work for ``P`` threads: its ``H + 1`` rows of cells (``cuts``
    ``(P + 1,)``, written) and its ``ho`` output rows (``row_cuts``, written) into
    contiguous ranges of about equal cost; returns whether the first cells lie at the
    bottom of the image (then finishing item ``k`` takes band ``P - 1 - k``, near range
    ``k``'s cells).

    The quad is projected at mid height through ``cb`` ``(4, 3)`` (the view's coefficients):
    a row of cells costs :data:`_CELL_COST` per cell plus the pixels its strip covers (the
    strip's corners clamped to the image), an output row its pixels inside the quad plus
    :data:`_EMPTY_PIXEL_COST` per other pixel.  Where a corner lies behind the near plane
    both are cut evenly.  Any cut gives the same result (see :func:`_merge_finish`): only
    the threads' balance depends on it."""
    rows = height + 1
    weight = np.empty(rows)
    row_weight = np.empty(ho)
    behind = False
    x_prev, y_prev = np.empty(2), np.empty(2)
    x_now, y_now = np.empty(2), np.empty(2)
    # the quad's corners (u, v) = (0, 0), (W, 0), (W, H), (0, H), unclamped
    corner_x, corner_y = np.empty(4), np.empty(4)
    total = 0.0
    for i in range(rows + 1):
        v = 0.0 if i == 0 else (float(height) if i == rows else i - 0.5)
        for side in range(2):
            u = float(width) * side
            hx = cb[0, 0] + u * cb[1, 0] + v * cb[2, 0] + 0.5 * cb[3, 0]
            hy = cb[0, 1] + u * cb[1, 1] + v * cb[2, 1] + 0.5 * cb[3, 1]
            hz = cb[0, 2] + u * cb[1, 2] + v * cb[2, 2] + 0.5 * cb[3, 2]
            if not hz > near:
                behind = True
                hz = 1.0
            if i == 0 or i == rows:
                k = side if i == 0 else 3 - side
                corner_x[k], corner_y[k] = hx / hz, hy / hz
            x_now[side] = min(max(hx / hz, 0.0), float(wo))
            y_now[side] = min(max(hy / hz, 0.0), float(ho))
        if i > 0:
            # the shoelace area of the strip's quadrilateral
            area = 0.5 * abs((x_prev[0] * y_prev[1] - x_prev[1] * y_prev[0])
                             + (x_prev[1] * y_now[1] - x_now[1] * y_prev[1])
                             + (x_now[1] * y_now[0] - x_now[0] * y_now[1])
                             + (x_now[0] * y_prev[0] - x_prev[0] * y_now[0]))
            weight[i - 1] = 1.0 if behind else area + _CELL_COST * (width + 1)
            total += weight[i - 1]
        x_prev[0], x_prev[1] = x_now[0], x_now[1]
        y_prev[0], y_prev[1] = y_now[0], y_now[1]
    if behind:
        total = float(rows)
        for k in range(rows):
            weight[k] = 1.0
    _cut_evenly(weight, total, cuts)
    # output rows: the quad's span at each row's pixel centres (the projected quad is
    # convex, all of it in front of the camera)
    total = 0.0
    for r in range(ho):
        covered = 0.0
        if not behind:
            y = float(r)
            lo, hi = np.inf, -np.inf
            for k in range(4):
                ax, ay = corner_x[k], corner_y[k]
                bx, by = corner_x[(k + 1) % 4], corner_y[(k + 1) % 4]
                if (ay <= y) != (by <= y):
                    x = ax + (y - ay) * (bx - ax) / (by - ay)
                    lo, hi = min(lo, x), max(hi, x)
            covered = max(min(hi, float(wo)) - max(lo, 0.0), 0.0)
        row_weight[r] = covered + _EMPTY_PIXEL_COST * (wo - covered)
        total += row_weight[r]
    _cut_evenly(row_weight, total, row_cuts)
    # the first rows of cells (v = 0) below the last (v = H) on the image
    return (not behind) and (corner_y[0] + corner_y[1] > corner_y[2] + corner_y[3])


def render_mesh(disp: np.ndarray, valid_tex: np.ndarray | None, coeffs: np.ndarray,
                front: np.ndarray, size: tuple[int, int], near: float, dtype=np.float64,
                threads: int = 1, offset: np.ndarray | None = None,
                outputs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                touched: np.ndarray | None = None, color: np.ndarray | None = None):
    """Run the fused mesh kernel (given ``color``, with its own fetch).

    Returns ``(out, grid, mask)``: ``out`` is ``(B, 4, ho, wo)`` of ``dtype`` with source ``u``,
    ``v`` (NaN where empty), displacement seen (0 where empty) and camera depth (+inf where
    empty); ``grid`` is the ``(B, ho, wo, 2)`` sampling grid for
    ``grid_sample(..., padding_mode="zeros", align_corners=False)`` (see the kernel);
    ``mask`` the ``(B, 1, ho, wo)`` coverage.

    The z-buffer is zero-filled by a plain write rather than ``np.zeros``: calloc'ed pages
    are only zeroed on first touch, inside the kernel's scattered writes, which costs more
    than the rasterisation of a 256x256 grid; every other output is written by the kernel's
    last pass, empty pixels included.  With ``threads > 1`` a batch of at least as many views
    is split into contiguous chunks rendered concurrently (the kernel releases the GIL; each
    chunk writes its own slice of the outputs); fewer views (one, say) are split inside
    each view instead (from ``_threads.SPLIT_MIN_PIXELS`` pixels): every thread draws a
    contiguous range of the rows of cells into a z-buffer of its own, cut where the ranges
    cover about equal areas of the image (:func:`_balanced_cuts`), then every thread merges
    and finishes a band of output rows (:func:`_merge_finish`), with the single-threaded
    result bit for bit.  ``offset``: None or ``(B, 2, H, W)``
    lateral vertex offsets (texels; see the kernel).  ``outputs``: optional ``(out, grid,
    mask)`` arrays of those shapes and ``dtype`` to write into (see :func:`run_views`).
    ``touched``: optional ``(B, 4)`` int64 array that receives each view's box of drawn
    pixels, the outputs then written inside it only (see the kernel); with either, views
    are not split by rows.

    ``color``: optional ``(Bc, C, H, W)`` colour of the texture (``Bc`` 1 broadcasts; not with
    ``outputs`` or ``touched``): the kernel fetches it bilinearly at each drawn
    pixel's texel as it writes the pixel (what ``grid_sample`` on the grid gives, to
    rounding; 0 where empty), in the same pass, by the thread that owns the pixel's row.
    Returns ``(out, None, mask, color_out)`` then, ``color_out`` ``(B, C, ho, wo)`` of
    ``dtype``: no grid is written, and no ``grid_sample`` runs after the kernel, when the
    texture has left the cache (on the 256x256 benchmark view that call took 1.5 ms, the
    kernel's own fetch 0.6 ms).
    """
    if valid_tex is None:
        valid_tex = placeholder((0, 1, 1), np.bool_)
    if offset is None:
        offset = placeholder((0, 2, 1, 1), disp.dtype)
    offset = np.ascontiguousarray(offset)
    # float32 or float64 as given (a conversion would cost a pass over the texture)
    disp = np.ascontiguousarray(disp)
    valid_tex = np.ascontiguousarray(valid_tex, dtype=np.bool_)
    coeffs = np.ascontiguousarray(coeffs, dtype=np.float64)
    front = np.ascontiguousarray(front, dtype=np.float64)
    ho, wo = size
    boxes = placeholder((0, 4), np.int64) if touched is None else touched
    batch = coeffs.shape[0]
    fused = color is not None
    # the kernel's "no colour" is Bc = 0
    color, color_out = fused_color("mesh_cpu.render_mesh", color, batch, size, dtype,
                                   {"outputs": outputs, "touched": touched},
                                   (0, 1, 1, 1))
    no_grid = placeholder((1, 1, 1, 2), dtype)

    def draw(b0: int, b1: int, out_part, grid_part, mask_part) -> None:
        _render_mesh(chunk(disp, b0, b1), chunk(valid_tex, b0, b1), coeffs[b0:b1],
                     front[b0:b1], ho, wo, float(near), out_part,
                     no_grid if fused else grid_part, mask_part,
                     chunk(offset, b0, b1),
                     boxes[b0:b1] if boxes.shape[0] else boxes, chunk(color, b0, b1),
                     color_out[b0:b1] if fused else color_out, 0, disp.shape[1] + 1, True,
                     SINGLE_SAMPLE_PASS)

    def draw_split(out, grid, mask, parts: int) -> None:
        height, width = disp.shape[1:]
        parts = max(1, min(parts, height + 1))  # no part without a row of cells
        # the later parts' z-buffers (the first part draws into the view's outputs)
        key = ((parts - 1, 4, ho, wo), np.dtype(dtype))
        others = _PARTS.take(key)
        cuts = np.empty(parts + 1, dtype=np.int64)
        row_cuts = np.empty(parts + 1, dtype=np.int64)
        no_box = placeholder((0, 4), np.int64)
        try:
            for b in range(batch):
                bottom_first = _balanced_cuts(coeffs[b], height, width, ho, wo, float(near),
                                              cuts, row_cuts)

                # each thread claims the next range to draw, then the band near it to
                # finish, inside one compiled call (_split_view)
                run_team(_split_view, (
                    chunk(disp, b, b + 1), chunk(valid_tex, b, b + 1), coeffs[b:b + 1],
                    front[b:b + 1], ho, wo, float(near), out[b:b + 1], others,
                    no_grid if fused else grid[b:b + 1], mask[b:b + 1],
                    chunk(offset, b, b + 1), no_box, chunk(color, b, b + 1),
                    color_out[b:b + 1] if fused else color_out, cuts, row_cuts,
                    bool(bottom_first), SINGLE_SAMPLE_PASS), parts, (parts, parts))
        finally:
            _PARTS.give(key, others)

    # (the split path writes whole views into fresh outputs)
    split = draw_split if outputs is None and touched is None else None
    out, grid, mask = run_views(draw, batch, size, dtype, threads, zero_depth=True,
                                draw_split=split, outputs=outputs, with_grid=not fused)
    return (out, None, mask, color_out) if fused else (out, grid, mask)


def _part_buffers(key) -> np.ndarray:
    """The later parts' outputs of the cell-row split, ``key`` ``(shape, dtype)``.  Written
    once, all of it: the merge reads the whole buffer, and the pages a part never draws on
    would otherwise stay unwritten, which cost the merge of a 256x256 view 2 ms on every
    call (0.9 ms once written)."""
    shape, dtype = key
    array = np.empty(shape, dtype=dtype)
    array.fill(0.0)
    return array


# kept between calls (fresh pages cost first-touch page faults inside the kernel's writes)
_PARTS = ScratchPool(_part_buffers, keep=4)



@functools.lru_cache(maxsize=64)
def _placeholder(shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


def placeholder(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A kernel's "none" argument of ``shape`` and ``dtype`` (zero-size, or one the kernel
    never writes), made once and shared: right after a render each ``np.zeros`` costs ten
    microseconds."""
    return _placeholder(tuple(shape), np.dtype(dtype))


def fused_color(op: str, color: np.ndarray | None, batch: int, size: tuple[int, int], dtype,
                others: dict, none_shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A kernel's colour to fetch and the ``(B, C, ho, wo)`` array of ``dtype`` it fetches
    into, for ``color`` ``(Bc, C, H, W)`` given; where it is None, one zero-size array of
    ``none_shape`` for both, the kernel's "no colour" (of a fixed type: no extra compile).
    ``others``: the arguments that cannot come with a colour, by name (None where not
    given)."""
    if color is None:
        empty = placeholder(none_shape, dtype)
        return empty, empty
    if any(value is not None for value in others.values()):
        names = ", ".join(others)
        raise ValueError(f"{op}: `color` must be given alone, without {names}, but got one "
                         f"of them too; pass color alone")
    color = np.ascontiguousarray(color)
    return color, np.empty((batch, color.shape[1], *size), dtype=dtype)


def chunk(array: np.ndarray, b0: int, b1: int) -> np.ndarray:
    """Views ``b0:b1`` of a per-item texture or mask; a shared one (batch 1, or an empty
    mask) as it is: it is sliced with the cameras only when it has one item per camera."""
    return array if array.shape[0] <= 1 else array[b0:b1]


def run_views(draw, batch: int, size: tuple[int, int], dtype, threads: int,
              zero_depth: bool, draw_split=None,
              outputs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
              with_grid: bool = True):
    """Allocate the outputs of a per-view kernel and run ``draw(b0, b1, out, grid, mask)``
    concurrently with ``threads > 1`` (the kernels release the GIL).

    A batch of at least ``threads`` views is split into contiguous chunks, one per thread,
    each writing its own slices.  Fewer views, given ``draw_split(out, grid, mask, parts)``
    (a kernel that splits each view between ``parts`` threads, see :func:`render_mesh`),
    run through it: one view uses all the threads,
    bit-identically.  ``out`` is ``(B, 4, ho, wo)`` (u, v, displacement, depth; the depth
    slot zero-filled with ``zero_depth``, but for ``draw_split``, which zeroes it itself),
    ``grid`` ``(B, ho, wo, 2)``, ``mask``
    ``(B, 1, ho, wo)``.  ``outputs``: ``(out, grid, mask)`` of those shapes to write into
    instead (no split): a caller that
    consumes them before its next call keeps them between calls, so it pays no first-touch
    page faults (:func:`reliefops.objects.render_object`).  ``with_grid`` False: the kernel
    writes no grid (it fetches the colour itself); ``grid`` is then None throughout."""
    ho, wo = size
    threads = max(int(threads), 1)
    parts = threads
    if (draw_split is not None and outputs is None and 1 <= batch < parts
            and ho * wo >= _threads.SPLIT_MIN_PIXELS):
        # (draw_split zeroes the depth slot itself, each thread its part: see render_mesh)
        out = np.empty((batch, 4, ho, wo), dtype=dtype)
        grid = np.empty((batch, ho, wo, 2), dtype=dtype) if with_grid else None
        mask = np.empty((batch, 1, ho, wo), dtype=np.bool_)
        draw_split(out, grid, mask, parts)
        return out, grid, mask
    if outputs is not None:
        out, grid, mask = outputs
    else:
        out = np.empty((batch, 4, ho, wo), dtype=dtype)
        grid = np.empty((batch, ho, wo, 2), dtype=dtype) if with_grid else None
        mask = np.empty((batch, 1, ho, wo), dtype=np.bool_)
    if zero_depth:
        out[:, 3] = 0.0

    def run(b0: int, b1: int) -> None:
        draw(b0, b1, out[b0:b1], None if grid is None else grid[b0:b1], mask[b0:b1])

    chunks = min(max(int(threads), 1), batch)
    if chunks <= 1:
        run(0, batch)
    else:
        bounds = np.linspace(0, batch, chunks + 1).astype(int)
        run_tasks(lambda k: run(int(bounds[k]), int(bounds[k + 1])), chunks)
    return out, grid, mask
