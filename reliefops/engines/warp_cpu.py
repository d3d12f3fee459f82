"""Compiled CPU kernel of :func:`reliefops.warp_frame` (numba): one pass that builds an RGB-D
frame's vertex grid, projects it to the target camera, splits and tears its cells,
rasterises the triangles with a z-test and writes the public outputs (target depth, source
pixel seen, mask and, unless the colour needs a gradient, the colour fetched bilinearly).

The same surface as the torch path: the vertex grid of
:func:`reliefops.warp_frame._vertex_grid` (``extend``: the ring and the pixels without data
next to data), :func:`reliefops.ops.raster.rasterize_grid_mesh` on it with the diagonals of
:func:`reliefops.ops.raster.cell_diagonals` and the tears of
:func:`reliefops.warp_frame.tear_mask`; the two are tested against each other.  Frames with
a vertex at or behind the target's near plane are left to the torch path (it clips such
triangles homogeneously); this kernel then reports so.

The loop is that of the relief mesh kernel (:func:`reliefops.engines.mesh_cpu._render_mesh`),
taken further:

- the vertex grid is built and projected one row at a time into two row buffers that swap
  (:func:`_vertex_sites`, :func:`_project_row`: loops without branches, which the
  compiler vectorises);
- each new row then gets, for every cell above it, in loops without branches: the
  diagonal, both triangles' orientation, validity and tear test (:func:`_cell_flags`), and
  the sample box (:func:`_cell_boxes`), and where the box is one sample (nearly always, at
  about one-to-one sampling) that sample's fragment (:func:`_single_samples`); the cells
  with a triangle to draw and a sample in their box are then listed (:func:`_list_cells`)
  and the single-sample ones z-tested, their colour fetched as they win
  (:func:`_draw_single`);
- the other cells are listed by diagonal, and each list drawn by its own copy of the cell
  code (the diagonal a constant, :func:`_draw_cells`): a box of at most 16 samples is
  tested sample by sample against the two triangles, without a branch on the outcome
  (:func:`_sample`: the z-buffer is loaded and stored whatever the test says, since half
  the tests fail in no predictable pattern); larger boxes, and the torn triangles of
  ``fill``'s gap buffer, are rasterised by conservative scanlines (:func:`_draw`);
- the z-buffer holds, per sample, ``1/z``, the source pixel times ``1/z`` (its
  perspective-correct interpolation before the division) and the ``1/z`` whose colour is
  fetched, interleaved: the division is done once per pixel by the last pass, which also
  writes the outputs and fetches the colour where a fragment that won was not fetched.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from reliefops.engines import mesh_cpu
from reliefops.engines._numba import index as _index
from reliefops.engines._numba import njit as _njit
from reliefops.engines._numba import njit_inline as _njit_inline
from reliefops.engines._numba import prefetch_write as _prefetch_write
from reliefops.engines.mesh_cpu import _split_along_ad_flat

AVAILABLE = mesh_cpu.AVAILABLE
_EDGE_EPS = mesh_cpu._EDGE_EPS
_BARY_EPS = mesh_cpu._BARY_EPS
# A cell whose sample box holds more samples than this is drawn by scanlines (as the relief
# mesh kernel's :func:`reliefops.engines.mesh_cpu._raster_cell`).
_SMALL_BOX = 16
# How far ahead in a row's list of cells _draw_single asks for the z-buffer's line.
_PREFETCH_CELLS = 8

# What the kernel reports (its return value).
DRAWN = 0
BEHIND_NEAR_PLANE = 1  # a vertex with data at or behind the target's near plane
NEGATIVE_DEPTH = 2  # a finite negative depth (the caller raises its error)

# The fields of a vertex row (_vertex_sites, _project_row): target pixel x, y and w = 1/z
# (0: no data), source depth (0: no data), source camera x, y, the attribute (the source
# pixel reported).
_FIELDS = 8


@_njit_inline
def _torn(ax, ay, az, bx, by, bz, cx, cy, cz, use_ratio, max_ratio, use_angle, sin2):
    """The tear rule of one triangle (source camera points), without branches: the depth
    ratio, or the grazing angle ``|n . m| < sin(angle) |n| |m|`` (squared) of its normal
    ``n`` and three times its centroid ``m`` (the ray to it; the test does not depend on its
    scale): the torch path's :func:`reliefops.warp_frame._tears` to rounding."""
    lo = min(az, min(bz, cz))
    hi = max(az, max(bz, cz))
    by_ratio = hi > (1.0 + max_ratio) * lo
    e1x, e1y, e1z = bx - ax, by - ay, bz - az
    e2x, e2y, e2z = cx - ax, cy - ay, cz - az
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    mx, my, mz = ax + bx + cx, ay + by + cy, az + bz + cz
    dot = nx * mx + ny * my + nz * mz
    nn = nx * nx + ny * ny + nz * nz
    mm = mx * mx + my * my + mz * mz
    by_angle = dot * dot < sin2 * nn * mm
    return (use_ratio & by_ratio) | (use_angle & by_angle)


@_njit_inline
def _bounds(lo, hi, size):
    """The integer samples ``ceil(lo - eps) .. floor(hi + eps)`` clipped to ``[0, size)``;
    both ends clamped before the integer conversion (a vertex near the camera plane projects
    arbitrarily far, an empty range has infinite ends, and a float beyond int64 has no
    integer)."""
    first = int(math.ceil(min(max(lo - _EDGE_EPS, -1.0), size + 1.0)))
    last = int(math.floor(min(max(hi + _EDGE_EPS, -2.0), size + 1.0)))
    return max(first, 0), min(last, size - 1)


@_njit_inline
def _write(zbuf, r, c, lw0, lw1, lw2, u0, v0, u1, v1, u2, v2):
    """The z-test of a fragment with barycentrics times vertex ``w = 1/z`` (``lw``): its
    ``1/z`` is their sum; if nearer than the sample's, store it and the source pixel times
    it."""
    wfrag = lw0 + lw1 + lw2
    if wfrag > zbuf[r, c, 0]:
        zbuf[r, c, 0] = wfrag
        zbuf[r, c, 1] = lw0 * u0 + lw1 * u1 + lw2 * u2
        zbuf[r, c, 2] = lw0 * v0 + lw1 * v1 + lw2 * v2


@_njit_inline
def _draw(x0, y0, w0, u0, v0, x1, y1, w1, u1, v1, x2, y2, w2, u2, v2, ho, wo, zbuf):
    """One triangle (target pixels ``x, y``, weights ``w = 1/z``, attributes ``u, v``: the
    source pixel it reports; drawable: its caller checked validity and orientation) into a
    z-buffer by conservative scanline spans (:func:`reliefops.engines.mesh_cpu._row_span`)
    with clamped barycentrics, as :func:`reliefops.engines.mesh_cpu._raster_triangle`."""
    e1x, e1y = x1 - x0, y1 - y0
    e2x, e2y = x2 - x0, y2 - y0
    det = e1x * e2y - e2x * e1y
    r0, r1 = _bounds(min(y0, min(y1, y2)), max(y0, max(y1, y2)), ho)
    if r1 < r0:
        return
    if max(x0, max(x1, x2)) + _EDGE_EPS < 0 or min(x0, min(x1, x2)) - _EDGE_EPS > wo - 1:
        return
    inv_det = 1.0 / det
    for r in range(r0, r1 + 1):
        yr = float(r)
        lo, hi = mesh_cpu._row_span(x0, y0, x1, y1, x2, y2, yr)
        if hi < lo:
            continue
        c0, c1 = _bounds(lo, hi, wo)
        dy = yr - y0
        for c in range(c0, c1 + 1):
            # clamped barycentrics (as mesh_cpu._clamped_barycentric), one reciprocal of
            # det per triangle and a renormalisation only where a sample was clamped
            dx = c - x0
            l1 = min(max((dx * e2y - e2x * dy) * inv_det, 0.0), 1.0)
            l2 = min(max((e1x * dy - dx * e1y) * inv_det, 0.0), 1.0)
            l0 = 1.0 - l1 - l2
            if l0 < 0.0:
                norm = 1.0 / (l1 + l2)
                l0, l1, l2 = 0.0, l1 * norm, l2 * norm
            _write(zbuf, r, c, l0 * w0, l1 * w1, l2 * w2, u0, v0, u1, v1, u2, v2)


@_njit_inline
def _barycentric(r, c, x0, y0, e1x, e1y, e2x, e2y, inv_det, w0, u0, v0, w1, u1, v1, w2, u2,
                 v2):
    """Sample ``(c, r)`` against the triangle of vertex 0 and edges ``e1``, ``e2``
    (``inv_det = 1 / (e1 x e2)``): ``(1/z, source x times it, source y times it, inside)``,
    inside where every barycentric is at least ``-_BARY_EPS``."""
    dy = r - y0
    dx = c - x0
    l1 = (dx * e2y - e2x * dy) * inv_det
    l2 = (e1x * dy - dx * e1y) * inv_det
    l0 = 1.0 - l1 - l2
    inside = min(l0, min(l1, l2)) >= -_BARY_EPS
    lw0, lw1, lw2 = max(l0, 0.0) * w0, max(l1, 0.0) * w1, max(l2, 0.0) * w2
    return (lw0 + lw1 + lw2, lw0 * u0 + lw1 * u1 + lw2 * u2, lw0 * v0 + lw1 * v1 + lw2 * v2,
            inside)


@_njit_inline
def _sample(zbuf, r, c, x0, y0, w0, u0, v0, e1x, e1y, e2x, e2y, inv_det, w1, u1, v1, w2, u2,
            v2):
    """z-test sample ``(c, r)`` against the triangle of vertex 0 and edges ``e1``, ``e2``
    (``inv_det = 1 / (e1 x e2)``): inside where every barycentric is at least
    ``-_BARY_EPS`` (a tolerance that includes the samples on shared edges from both sides:
    no cracks), as :func:`reliefops.engines.mesh_cpu._sample_triangle`.  The sample's three
    z-buffer values are loaded and stored whatever the outcome (selects, not branches)."""
    wfrag, new_x, new_y, inside = _barycentric(r, c, x0, y0, e1x, e1y, e2x, e2y, inv_det,
                                               w0, u0, v0, w1, u1, v1, w2, u2, v2)
    old_w, old_x, old_y = zbuf[r, c, 0], zbuf[r, c, 1], zbuf[r, c, 2]
    wins = inside & (wfrag > old_w)
    zbuf[r, c, 0] = wfrag if wins else old_w
    zbuf[r, c, 1] = new_x if wins else old_x
    zbuf[r, c, 2] = new_y if wins else old_y


@_njit_inline
def _clean_row(depth, b, p, out):
    """Source pixel row ``p``'s depths as float64 into ``out`` (``W + 4``: two zeros of
    padding each side), 0 for no data (non-finite or not positive, or a row outside the
    image).  Returns the row's largest depth with data (0 without) and whether it has a
    finite negative depth (the kernel's checks, taken as it reads the depths)."""
    _, height, width = depth.shape
    out[0], out[1], out[width + 2], out[width + 3] = 0.0, 0.0, 0.0, 0.0
    top = 0.0
    negative = False
    if 0 <= p < height:
        for j in range(width):
            z = float(depth[b, p, j])
            ok = (z > 0.0) & (z < np.inf)  # NaN fails both
            out[j + 2] = z if ok else 0.0
            top = max(top, z if ok else 0.0)
            negative |= (z < 0.0) & (z > -np.inf)
    else:
        for j in range(width):
            out[j + 2] = 0.0
    return top, negative


@_njit_inline
def _vertex_sites(z_up, z_mid, z_down, pi, extend, out):
    """The vertices of source pixel row ``pi`` into ``out`` (``(_FIELDS, Wv)``; fields 0, 1:
    the source pixel where the vertex is, 3: its depth, 6, 7: the source pixel it reports),
    from the clean depth rows ``pi - 1``, ``pi``, ``pi + 1`` (:func:`_clean_row`), in a loop
    without branches.  The grid of :func:`reliefops.warp_frame._vertex_grid`: the pixel
    centres; with ``extend`` also a ring beyond the borders, and every pixel without data
    next to data (4-neighbours) a vertex half a pixel from them (half the sum of the
    directions to them) at their mean depth, reporting the first of them (left, right, up,
    down)."""
    y = float(pi)
    if not extend:
        for j in range(out.shape[1]):
            x = float(j)
            out[0, j] = x
            out[1, j] = y
            out[3, j] = z_mid[j + 2]
            out[6, j] = x
            out[7, j] = y
        return
    for j in range(out.shape[1]):
        k = j + 1  # the vertex's pixel (j - 1) in the padded clean rows
        x = float(j - 1)
        z = z_mid[k]
        zl, zr, zu, zd = z_mid[k - 1], z_mid[k + 1], z_up[k], z_down[k]
        ok_l, ok_r, ok_u, ok_d = zl > 0.0, zr > 0.0, zu > 0.0, zd > 0.0
        count = float(int(ok_l) + int(ok_r) + int(ok_u) + int(ok_d))
        # the sum in the torch path's order; no data is 0, which adds nothing
        mean = (((zl + zr) + zu) + zd) / max(count, 1.0)
        grow = (z == 0.0) & (count > 0.0)
        first_x = x - 1.0 if ok_l else (x + 1.0 if ok_r else x)
        first_y = y if ok_l | ok_r else (y - 1.0 if ok_u else (y + 1.0 if ok_d else y))
        out[0, j] = x + 0.5 * (int(ok_r) - int(ok_l)) if grow else x
        out[1, j] = y + 0.5 * (int(ok_d) - int(ok_u)) if grow else y
        out[3, j] = mean if grow else z
        out[6, j] = first_x if grow else x
        out[7, j] = first_y if grow else y


@_njit_inline
def _project_row(kinv, M, kt, out, lows):
    """Project the vertex row ``out`` (sites from :func:`_vertex_sites`) in place, in a loop
    without branches: fields 0, 1 the target pixel, 2 ``w = 1/z`` (0 without data), 4, 5
    the source camera x, y.  Returns the smallest target camera z of a vertex with data
    (+inf without: the caller compares it with the near plane), from ``lows`` (scratch of
    the row's length) in a loop of its own: a running minimum in the projection's loop kept
    it from vectorising (the compiler may not reorder a float reduction), and its divisions
    ran one at a time.  The matrices' entries are read once, before the loop (the compiler
    cannot tell that the row's stores leave them alone)."""
    m00, m01, m02 = M[0, 0], M[0, 1], M[0, 2]
    m10, m11, m12 = M[1, 0], M[1, 1], M[1, 2]
    m20, m21, m22 = M[2, 0], M[2, 1], M[2, 2]
    k00, k01, k02 = kinv[0, 0], kinv[0, 1], kinv[0, 2]
    k10, k11, k12 = kinv[1, 0], kinv[1, 1], kinv[1, 2]
    t0, t1, t2 = kt[0], kt[1], kt[2]
    count = out.shape[1]
    for j in range(count):
        px, py, z = out[0, j], out[1, j], out[3, j]
        hx = z * (m00 * px + m01 * py + m02) + t0
        hy = z * (m10 * px + m11 * py + m12) + t1
        hz = z * (m20 * px + m21 * py + m22) + t2
        valid = z > 0.0
        lows[j] = hz if valid else np.inf
        inv = 1.0 / hz
        out[0, j] = hx * inv
        out[1, j] = hy * inv
        out[2, j] = inv if valid else 0.0
        out[4, j] = z * (k00 * px + k01 * py + k02)
        out[5, j] = z * (k10 * px + k11 * py + k12)
    # four running minima (the minimum is exact in any order: only the chain of
    # dependent comparisons is shortened)
    low0 = low1 = low2 = low3 = np.inf
    quads = count - count % 4
    for j in range(0, quads, 4):
        low0 = min(low0, lows[j])
        low1 = min(low1, lows[j + 1])
        low2 = min(low2, lows[j + 2])
        low3 = min(low3, lows[j + 3])
    for j in range(quads, count):
        low0 = min(low0, lows[j])
    return min(min(low0, low1), min(low2, low3))


@_njit_inline
def _cell_flags(prev, cur, front, both, use_ratio, max_ratio, use_angle, sin2, want_gap,
                flags):
    """Every cell between vertex rows ``prev`` and ``cur`` (A = (prev, j),
    B = (prev, j + 1), C = (cur, j), D = (cur, j + 1)), in a loop without branches
    (selects): its diagonal (the rule of :func:`reliefops.ops.raster.cell_diagonals` on the
    source depths) and its two triangles (ABD, ADC or ABC, DCB: the vertex order of
    :func:`reliefops.ops.raster.rasterize_grid_mesh`), each drawn where its vertices have
    data, it faces the target (either way with ``both``) and the tear rule keeps it.
    ``flags``: bit 0, 1: triangle 0, 1 drawn; bit 2, 3: triangle 0, 1 torn (for the gap
    buffer, with ``want_gap``); bit 4: split along A-D."""
    for j in range(prev.shape[1] - 1):
        xa, ya, wa, za, sxa, sya = (prev[0, j], prev[1, j], prev[2, j], prev[3, j],
                                    prev[4, j], prev[5, j])
        xb, yb, wb, zb, sxb, syb = (prev[0, j + 1], prev[1, j + 1], prev[2, j + 1],
                                    prev[3, j + 1], prev[4, j + 1], prev[5, j + 1])
        xc, yc, wc, zc, sxc, syc = (cur[0, j], cur[1, j], cur[2, j], cur[3, j], cur[4, j],
                                    cur[5, j])
        xd, yd, wd, zd, sxd, syd = (cur[0, j + 1], cur[1, j + 1], cur[2, j + 1],
                                    cur[3, j + 1], cur[4, j + 1], cur[5, j + 1])
        ok_a, ok_b, ok_c, ok_d = wa > 0.0, wb > 0.0, wc > 0.0, wd > 0.0
        ad = _split_along_ad_flat(za, zb, zc, zd, ok_a, ok_b, ok_c, ok_d)
        # triangle 0: A, B, then D (along A-D) or C; triangle 1: A, D, C or D, C, B
        x2 = xd if ad else xc
        y2 = yd if ad else yc
        z2 = zd if ad else zc
        sx2 = sxd if ad else sxc
        sy2 = syd if ad else syc
        ok2 = ok_d if ad else ok_c
        qx0 = xa if ad else xd
        qy0 = ya if ad else yd
        qz0 = za if ad else zd
        qsx0 = sxa if ad else sxd
        qsy0 = sya if ad else syd
        ok_q0 = ok_a if ad else ok_d
        qx1 = xd if ad else xc
        qy1 = yd if ad else yc
        qz1 = zd if ad else zc
        qsx1 = sxd if ad else sxc
        qsy1 = syd if ad else syc
        ok_q1 = ok_d if ad else ok_c
        qx2 = xc if ad else xb
        qy2 = yc if ad else yb
        qz2 = zc if ad else zb
        qsx2 = sxc if ad else sxb
        qsy2 = syc if ad else syb
        ok_q2 = ok_c if ad else ok_b
        det0 = (xb - xa) * (y2 - ya) - (x2 - xa) * (yb - ya)
        det1 = (qx1 - qx0) * (qy2 - qy0) - (qx2 - qx0) * (qy1 - qy0)
        if both:  # a loop invariant: the compiler takes it out of the loop
            facing0 = abs(det0) > 1e-12
            facing1 = abs(det1) > 1e-12
        else:
            facing0 = det0 * front > 1e-12
            facing1 = det1 * front > 1e-12
        live0 = ok_a & ok_b & ok2 & facing0
        live1 = ok_q0 & ok_q1 & ok_q2 & facing1
        torn0 = _torn(sxa, sya, za, sxb, syb, zb, sx2, sy2, z2, use_ratio, max_ratio,
                      use_angle, sin2)
        torn1 = _torn(qsx0, qsy0, qz0, qsx1, qsy1, qz1, qsx2, qsy2, qz2, use_ratio,
                      max_ratio, use_angle, sin2)
        draw0 = live0 & (torn0 ^ True)
        draw1 = live1 & (torn1 ^ True)
        gap0 = live0 & torn0 & want_gap
        gap1 = live1 & torn1 & want_gap
        flags[j] = (int(draw0) | (int(draw1) << 1) | (int(gap0) << 2) | (int(gap1) << 3)
                    | (int(ad) << 4))


@_njit_inline
def _cell_boxes(prev, cur, ho, wo, box):
    """The sample box of every cell between vertex rows ``prev`` and ``cur`` (of its
    vertices with data), in a loop without branches: ``box[:, j]`` = rows ``r0..r1``,
    columns ``c0..c1`` (empty where ``r1 < r0`` or ``c1 < c0``).  Kept apart from
    :func:`_cell_flags`: one loop doing both is more than the compiler vectorises."""
    inf = np.inf
    for j in range(prev.shape[1] - 1):
        xa, xb, xc, xd = prev[0, j], prev[0, j + 1], cur[0, j], cur[0, j + 1]
        ya, yb, yc, yd = prev[1, j], prev[1, j + 1], cur[1, j], cur[1, j + 1]
        ok_a, ok_b = prev[2, j] > 0.0, prev[2, j + 1] > 0.0
        ok_c, ok_d = cur[2, j] > 0.0, cur[2, j + 1] > 0.0
        x_lo = min(min(xa if ok_a else inf, xb if ok_b else inf),
                   min(xc if ok_c else inf, xd if ok_d else inf))
        x_hi = max(max(xa if ok_a else -inf, xb if ok_b else -inf),
                   max(xc if ok_c else -inf, xd if ok_d else -inf))
        y_lo = min(min(ya if ok_a else inf, yb if ok_b else inf),
                   min(yc if ok_c else inf, yd if ok_d else inf))
        y_hi = max(max(ya if ok_a else -inf, yb if ok_b else -inf),
                   max(yc if ok_c else -inf, yd if ok_d else -inf))
        r0, r1 = _bounds(y_lo, y_hi, ho)
        c0, c1 = _bounds(x_lo, x_hi, wo)
        box[0, j] = r0
        box[1, j] = r1
        box[2, j] = c0
        box[3, j] = c1


@_njit_inline
def _single_samples(prev, cur, box, flags, fragment):
    """The fragment of every cell whose box is one sample (nearly all of them where the
    target samples the source about one to one), in a loop without branches: the sample
    tested against the cell's drawn triangles as :func:`_sample` does, the nearer one kept
    where both hold it (the first on a tie: what drawing them in turn gives), into
    ``fragment[:, j]`` = ``1/z``, source x and y times it (``1/z`` = 0: neither holds
    it).  Computed for every cell, used for the ones :func:`_list_cells` lists as
    single."""
    for j in range(prev.shape[1] - 1):
        r, c = float(box[0, j]), float(box[2, j])
        cell = flags[j]
        ad = (cell & 16) != 0
        xa, ya, wa, ua, va = prev[0, j], prev[1, j], prev[2, j], prev[6, j], prev[7, j]
        xb, yb, wb, ub, vb = (prev[0, j + 1], prev[1, j + 1], prev[2, j + 1], prev[6, j + 1],
                              prev[7, j + 1])
        xc, yc, wc, uc, vc = cur[0, j], cur[1, j], cur[2, j], cur[6, j], cur[7, j]
        xd, yd, wd, ud, vd = (cur[0, j + 1], cur[1, j + 1], cur[2, j + 1], cur[6, j + 1],
                              cur[7, j + 1])
        # triangle 0: A, B, then D (along A-D) or C; triangle 1: A, D, C or D, C, B
        x2, y2, w2, u2, v2 = (xd, yd, wd, ud, vd) if ad else (xc, yc, wc, uc, vc)
        qx0, qy0, qw0, qu0, qv0 = (xa, ya, wa, ua, va) if ad else (xd, yd, wd, ud, vd)
        qx1, qy1, qw1, qu1, qv1 = (xd, yd, wd, ud, vd) if ad else (xc, yc, wc, uc, vc)
        qx2, qy2, qw2, qu2, qv2 = (xc, yc, wc, uc, vc) if ad else (xb, yb, wb, ub, vb)
        w0, x0, y0, in0 = _fragment(r, c, xa, ya, wa, ua, va, xb, yb, wb, ub, vb, x2, y2, w2,
                                    u2, v2)
        w1, x1, y1, in1 = _fragment(r, c, qx0, qy0, qw0, qu0, qv0, qx1, qy1, qw1, qu1, qv1,
                                    qx2, qy2, qw2, qu2, qv2)
        in0 = in0 & ((cell & 1) != 0)
        in1 = in1 & ((cell & 2) != 0)
        second = in1 & ((in0 ^ True) | (w1 > w0))
        fragment[0, j] = w1 if second else (w0 if in0 else 0.0)
        fragment[1, j] = x1 if second else x0
        fragment[2, j] = y1 if second else y0


@_njit_inline
def _fragment(r, c, x0, y0, w0, u0, v0, x1, y1, w1, u1, v1, x2, y2, w2, u2, v2):
    """Sample ``(c, r)`` in a triangle: ``(1/z, source x times it, source y times it,
    inside)`` as :func:`_sample` computes them."""
    e1x, e1y = x1 - x0, y1 - y0
    e2x, e2y = x2 - x0, y2 - y0
    inv_det = 1.0 / (e1x * e2y - e2x * e1y)
    return _barycentric(r, c, x0, y0, e1x, e1y, e2x, e2y, inv_det, w0, u0, v0, w1, u1, v1,
                        w2, u2, v2)


@_njit_inline
def _list_cells(box, flags, cells):
    """The cells with a triangle to draw (or, for the gap buffer, a torn one) and a sample
    in their box, listed without a branch (one counter: a list per kind of cell costs a
    loop-carried dependency each).  Returns their count."""
    count = 0
    for j in range(flags.shape[0] - 1):
        listed = (((flags[j] & 15) != 0) & (box[1, j] >= box[0, j])
                  & (box[3, j] >= box[2, j]))
        cells[count] = j
        count += listed
    return count


@_njit_inline
def _draw_single(cells, count, box, flags, fragment, zbuf, fetch, image, height, width,
                 out_color, cells_bc, cells_ad):
    """The z-test of the fragments of the listed cells whose box is one sample and that have
    no torn triangle for the gap buffer (:func:`_single_samples` has their fragment); with
    ``fetch``, a fragment that wins also fetches its colour into ``out_color`` (as the
    output pass would: the same arithmetic on the same values) and marks it fetched
    (``zbuf[..., 3]`` = its ``1/z``).  Fetched here, the source rows read are the ones
    being drawn, in cache; fetched by the output pass, in the target's order, the reads
    sweep the source image.  ``image``, ``out_color``: one frame's, flat (see
    :func:`_bilinear`).  The other cells (a few in a hundred at one-to-one sampling) are
    listed into ``cells_bc``, ``cells_ad`` by their diagonal, for :func:`_draw_cells`;
    returns their counts."""
    wo = zbuf.shape[1]
    plane = zbuf.shape[0] * wo
    count_bc = 0
    count_ad = 0
    for k in range(count):
        # The z-buffer's lines have left the caches since the last frame's output pass
        # (2 MB at 256x256): the test waited on each load.  Asked for a few cells ahead,
        # they arrive in time (about 3 % of the call, paired; 4 to 8 cells measured alike).
        ahead = cells[min(k + _PREFETCH_CELLS, count - 1)]
        _prefetch_write(zbuf, (box[0, ahead] * wo + box[2, ahead]) * 4)
        j = cells[k]
        r, c = box[0, j], box[2, j]
        cell = flags[j]
        if (box[1, j] != r) | (box[3, j] != c) | ((cell & 12) != 0):
            if cell & 16:
                cells_ad[count_ad] = j
                count_ad += 1
            else:
                cells_bc[count_bc] = j
                count_bc += 1
            continue
        w = fragment[0, j]
        if w > zbuf[r, c, 0]:
            zbuf[r, c, 0] = w
            zbuf[r, c, 1] = fragment[1, j]
            zbuf[r, c, 2] = fragment[2, j]
            if fetch:
                inv = 1.0 / w
                x = min(max(fragment[1, j] * inv, 0.0), width - 1.0)
                y = min(max(fragment[2, j] * inv, 0.0), height - 1.0)
                _bilinear(image, height, width, x, y, out_color, r * wo + c, plane)
                zbuf[r, c, 3] = w
    return count_bc, count_ad


@_njit_inline
def _draw_cells(cells, count, along_ad, prev, cur, box, flags, ho, wo, zbuf, gap):
    """Draw the cells ``cells[:count]`` between vertex rows ``prev`` and ``cur``, all split
    along A-D (``along_ad``, a constant at each call: the vertex selections fold away) or
    all along B-C, with their ``flags`` (see :func:`_cell_flags`): the small boxes sample by
    sample, the large ones by scanlines, the torn triangles into ``gap``."""
    if along_ad:  # vertex row and column offset of the triangles' vertices 0, 1, 2
        pa0, pa1, pa2, da0, da1, da2 = prev, prev, cur, 0, 1, 1
        pb0, pb1, pb2, db0, db1, db2 = prev, cur, cur, 0, 1, 0
    else:
        pa0, pa1, pa2, da0, da1, da2 = prev, prev, cur, 0, 1, 0
        pb0, pb1, pb2, db0, db1, db2 = cur, cur, prev, 1, 0, 1
    for k in range(count):
        j = cells[k]
        ja0, ja1, ja2, jb0, jb1, jb2 = j + da0, j + da1, j + da2, j + db0, j + db1, j + db2
        xa0, ya0, wa0, ua0, va0 = pa0[0, ja0], pa0[1, ja0], pa0[2, ja0], pa0[6, ja0], pa0[7, ja0]
        xa1, ya1, wa1, ua1, va1 = pa1[0, ja1], pa1[1, ja1], pa1[2, ja1], pa1[6, ja1], pa1[7, ja1]
        xa2, ya2, wa2, ua2, va2 = pa2[0, ja2], pa2[1, ja2], pa2[2, ja2], pa2[6, ja2], pa2[7, ja2]
        xb0, yb0, wb0, ub0, vb0 = pb0[0, jb0], pb0[1, jb0], pb0[2, jb0], pb0[6, jb0], pb0[7, jb0]
        xb1, yb1, wb1, ub1, vb1 = pb1[0, jb1], pb1[1, jb1], pb1[2, jb1], pb1[6, jb1], pb1[7, jb1]
        xb2, yb2, wb2, ub2, vb2 = pb2[0, jb2], pb2[1, jb2], pb2[2, jb2], pb2[6, jb2], pb2[7, jb2]
        cell = flags[j]
        draw0, draw1 = (cell & 1) != 0, (cell & 2) != 0
        if cell & 12:  # a torn triangle, and fill asks where it would have drawn
            if cell & 4:
                _draw(xa0, ya0, wa0, ua0, va0, xa1, ya1, wa1, ua1, va1, xa2, ya2, wa2, ua2,
                      va2, ho, wo, gap)
            if cell & 8:
                _draw(xb0, yb0, wb0, ub0, vb0, xb1, yb1, wb1, ub1, vb1, xb2, yb2, wb2, ub2,
                      vb2, ho, wo, gap)
        r0, r1, c0, c1 = box[0, j], box[1, j], box[2, j], box[3, j]
        if (r1 - r0 + 1) * (c1 - c0 + 1) > _SMALL_BOX:
            if draw0:
                _draw(xa0, ya0, wa0, ua0, va0, xa1, ya1, wa1, ua1, va1, xa2, ya2, wa2, ua2,
                      va2, ho, wo, zbuf)
            if draw1:
                _draw(xb0, yb0, wb0, ub0, vb0, xb1, yb1, wb1, ub1, vb1, xb2, yb2, wb2, ub2,
                      vb2, ho, wo, zbuf)
            continue
        e1x, e1y, e2x, e2y = xa1 - xa0, ya1 - ya0, xa2 - xa0, ya2 - ya0
        f1x, f1y, f2x, f2y = xb1 - xb0, yb1 - yb0, xb2 - xb0, yb2 - yb0
        inv_a = 1.0 / (e1x * e2y - e2x * e1y)
        inv_b = 1.0 / (f1x * f2y - f2x * f1y)
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if draw0:
                    _sample(zbuf, r, c, xa0, ya0, wa0, ua0, va0, e1x, e1y, e2x, e2y, inv_a,
                            wa1, ua1, va1, wa2, ua2, va2)
                if draw1:
                    _sample(zbuf, r, c, xb0, yb0, wb0, ub0, vb0, f1x, f1y, f2x, f2y, inv_b,
                            wb1, ub1, vb1, wb2, ub2, vb2)


@_njit_inline
def _bilinear(image, height, width, x, y, out, pixel, plane):
    """``grid_sample(align_corners=False, padding_mode="zeros")`` of ``image`` (one frame's
    ``(C, H, W)``, flat) at source pixel ``(x, y)`` (pixel centres at integers; within the
    image: ``0 <= x <= W - 1``, ``0 <= y <= H - 1``) into ``out[ch * plane + pixel]`` (one
    frame's ``(C, ho, wo)``, flat): the right and lower neighbours outside the image (where
    ``x = W - 1`` or ``y = H - 1``, their weight 0) contribute nothing, as grid_sample's
    zero padding.  Flat offsets: a 4-D index costs more integer arithmetic than the fetch's
    arithmetic itself."""
    ix0, iy0, w_nw, w_ne, w_sw, w_se, right, below = mesh_cpu.bilinear_taps(x, y, width,
                                                                            height)
    size = height * width
    nw = iy0 * width + ix0
    # unsigned indices (see reliefops.engines._numba.index)
    for ch in range(image.shape[0] // size):
        at = ch * size + nw
        value = image[_index(at)] * w_nw
        if right:
            value += image[_index(at + 1)] * w_ne
        if below:
            value += image[_index(at + width)] * w_sw
            if right:
                value += image[_index(at + width + 1)] * w_se
        out[_index(ch * plane + pixel)] = value


@_njit_inline
def _camera_terms(K, K_dst, T, kinv, M, kt):
    """The camera terms of one frame from its source and target intrinsics ``K``,
    ``K_dst`` (3, 3) and rigid ``T`` (4, 4), into ``kinv`` = ``K^-1`` (the adjugate over the
    determinant), ``M = K_dst R K^-1`` and ``kt = K_dst t``; returns the sign of front faces,
    ``sign(det K[:2, :2]) sign(det K_dst[:2, :2])`` (see :func:`reliefops.warp_frame`)."""
    a, b, c = K[0, 0], K[0, 1], K[0, 2]
    d, e, f = K[1, 0], K[1, 1], K[1, 2]
    g, h, i = K[2, 0], K[2, 1], K[2, 2]
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    inv_det = 1.0 / (a * co0 + b * co1 + c * co2)
    kinv[0, 0], kinv[0, 1], kinv[0, 2] = co0 * inv_det, (c * h - b * i) * inv_det, \
        (b * f - c * e) * inv_det
    kinv[1, 0], kinv[1, 1], kinv[1, 2] = co1 * inv_det, (a * i - c * g) * inv_det, \
        (c * d - a * f) * inv_det
    kinv[2, 0], kinv[2, 1], kinv[2, 2] = co2 * inv_det, (b * g - a * h) * inv_det, \
        (a * e - b * d) * inv_det
    for r in range(3):
        for col in range(3):
            total = 0.0
            for k in range(3):
                kr = K_dst[r, 0] * T[0, k] + K_dst[r, 1] * T[1, k] + K_dst[r, 2] * T[2, k]
                total += kr * kinv[k, col]
            M[r, col] = total
        kt[r] = K_dst[r, 0] * T[0, 3] + K_dst[r, 1] * T[1, 3] + K_dst[r, 2] * T[2, 3]
    det_src = K[0, 0] * K[1, 1] - K[0, 1] * K[1, 0]
    det_dst = K_dst[0, 0] * K_dst[1, 1] - K_dst[0, 1] * K_dst[1, 0]
    return float(np.sign(det_src) * np.sign(det_dst))


@_njit
def _warp(batch, depth, color, K, K_dst, T, extend, both, use_ratio, max_ratio,  # noqa: C901
          use_angle, sin2, want_gap, zbuf, gap, finish, fetch, out_depth, out_coords,
          out_mask, out_color, out_grid):
    """The kernel.

    depth: (Bd, H, W) source camera z, float32 or float64 (0 or non-finite: no data; Bd 1
    broadcasts); color: (Bc, C, H, W) (Bc 1 broadcasts; read only with ``fetch``);
    batch: B, the frames; K, K_dst: (Bk, 3, 3) the source and target intrinsics, T: (Bt, 4,
    4) the rigid transform from source to target camera, float64 (a batch of 1
    broadcasts); extend, both: as the torch path;
    the tear rule (``use_ratio``, ``max_ratio``, ``use_angle``, ``sin2`` = sin^2 of the
    angle); want_gap: draw the torn triangles into ``gap``.

    zbuf: z-buffers (Bz, ho, wo, 4) float64: ``1/z`` (0 = empty), the source pixel times it
    while drawing, and the ``1/z`` of the fragment whose colour ``out_color`` holds (see
    :func:`_draw_single`).  Without ``finish`` (Bz = B) they are the result, divided through on
    return (the source pixel itself), with ``gap`` (B, ho, wo, 4) the torn triangles' where
    ``want_gap`` (else (1, 1, 1, 4)).  With ``finish`` zbuf is (1, ho, wo, 4) scratch for one
    frame at a time, given with its ``1/z`` zeroed and left so (unless the kernel stops at
    the near plane), and each frame ends by writing the public outputs of the output dtype:
    out_depth (B, 1, ho, wo) camera z (+inf empty), out_coords (B, 2, ho, wo) the source
    pixel (NaN empty, clamped into the image), out_mask (B, 1, ho, wo), and with ``fetch``
    out_color (B, C, ho, wo) (0 empty), else out_grid (B, ho, wo, 2) the ``grid_sample``
    grid (``align_corners=False``; far outside where empty, so zeros padding fetches 0).

    Returns DRAWN, NEGATIVE_DEPTH or BEHIND_NEAR_PLANE (nothing usable written; the latter
    may come first where a frame has both).
    """
    bd, height, width = depth.shape
    bc = color.shape[0]
    ho, wo = zbuf.shape[1], zbuf.shape[2]
    # The sign check and the near plane (1e-6 of the largest depth, as the torch path) are
    # taken as the rows are read, not by a pass of their own: a vertex at or behind the
    # plane of the largest depth read so far stops the kernel at once (that plane is at or
    # before the final one), the final plane and the sign are checked at the end.
    scale = 0.0
    negative = False
    lowest = np.inf  # the smallest target camera z of a vertex with data
    hv = height + 2 if extend else height
    wv = width + 2 if extend else width
    clean = np.empty((3, width + 4))  # clean depth rows (_clean_row), by row index mod 3
    prev, cur = np.empty((_FIELDS, wv)), np.empty((_FIELDS, wv))  # vertex rows, swapped
    box = np.empty((4, wv), np.int64)
    flags = np.empty(wv, np.int64)
    cells_bc, cells_ad = np.empty(wv, np.int64), np.empty(wv, np.int64)
    cells = np.empty(wv, np.int64)
    fragment = np.empty((3, wv))
    sx, sy = 2.0 / width, 2.0 / height
    off = 1 if extend else 0
    kinv, M, kt = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    lows = np.empty(wv)  # _project_row's scratch
    for b in range(batch):
        front = _camera_terms(K[b if K.shape[0] > 1 else 0],
                              K_dst[b if K_dst.shape[0] > 1 else 0],
                              T[b if T.shape[0] > 1 else 0], kinv, M, kt)
        zb = zbuf[0 if finish else b]
        gb = gap[b if want_gap else 0]
        # flat views of this frame's colour and its output (see _bilinear)
        image = color[b if bc > 1 else 0].reshape(color[0].size)
        out_b = out_color[b if fetch else 0].reshape(out_color[0].size)
        if not finish:  # (with finish, the scratch z-buffer comes zeroed: see warp_outputs)
            zb[:] = 0.0
        db = b if bd > 1 else 0
        for p in range(-off - 1, -off + 1):
            top, neg = _clean_row(depth, db, p, clean[(p + 3) % 3])
            scale = max(scale, top)
            negative |= neg
        for row in range(hv):
            pi = row - off
            top, neg = _clean_row(depth, db, pi + 1, clean[(pi + 4) % 3])
            scale = max(scale, top)
            negative |= neg
            prev, cur = cur, prev
            _vertex_sites(clean[(pi + 2) % 3], clean[(pi + 3) % 3], clean[(pi + 4) % 3], pi,
                          extend, cur)
            lowest = min(lowest, _project_row(kinv, M, kt, cur, lows))
            if lowest <= 1e-6 * (scale if scale > 0 else 1.0):
                return BEHIND_NEAR_PLANE
            if row == 0:
                continue
            _cell_flags(prev, cur, front, both, use_ratio, max_ratio, use_angle, sin2,
                        want_gap, flags)
            _cell_boxes(prev, cur, ho, wo, box)
            _single_samples(prev, cur, box, flags, fragment)
            count = _list_cells(box, flags, cells)
            count_bc, count_ad = _draw_single(cells, count, box, flags, fragment, zb, fetch,
                                              image, height, width, out_b, cells_bc, cells_ad)
            _draw_cells(cells_bc, count_bc, False, prev, cur, box, flags, ho, wo, zb, gb)
            _draw_cells(cells_ad, count_ad, True, prev, cur, box, flags, ho, wo, zb, gb)
        if not finish:  # the source pixel itself (the fill path reads the z-buffers)
            for r in range(ho):
                for c in range(wo):
                    w = zb[r, c, 0]
                    if w > 0:
                        inv = 1.0 / w
                        zb[r, c, 1] *= inv
                        zb[r, c, 2] *= inv
            continue
        for r in range(ho):
            for c in range(wo):
                w = zb[r, c, 0]
                fetched = zb[r, c, 3] == w  # its colour fetched when it was drawn
                # zeroed for the next frame (and call) as they are read
                zb[r, c, 0] = 0.0
                zb[r, c, 3] = 0.0
                if w > 0:
                    inv = 1.0 / w
                    x = min(max(zb[r, c, 1] * inv, 0.0), width - 1.0)
                    y = min(max(zb[r, c, 2] * inv, 0.0), height - 1.0)
                    out_depth[b, 0, r, c] = inv
                    out_coords[b, 0, r, c] = x
                    out_coords[b, 1, r, c] = y
                    out_mask[b, 0, r, c] = True
                    if fetch:
                        if not fetched:
                            _bilinear(image, height, width, x, y, out_b, r * wo + c, ho * wo)
                    else:
                        out_grid[b, r, c, 0] = (x + 0.5) * sx - 1.0
                        out_grid[b, r, c, 1] = (y + 0.5) * sy - 1.0
                else:
                    out_depth[b, 0, r, c] = np.inf
                    out_coords[b, 0, r, c] = np.nan
                    out_coords[b, 1, r, c] = np.nan
                    out_mask[b, 0, r, c] = False
                    if fetch:
                        for ch in range(out_color.shape[1]):
                            out_color[b, ch, r, c] = 0.0
                    else:
                        out_grid[b, r, c, 0] = -3.0
                        out_grid[b, r, c, 1] = -3.0
    if negative:
        return NEGATIVE_DEPTH
    if lowest <= 1e-6 * (scale if scale > 0 else 1.0):
        return BEHIND_NEAR_PLANE
    return DRAWN


def _tear_args(max_ratio: float | None, min_angle_deg: float | None):
    sin2 = 0.0 if min_angle_deg is None else math.sin(math.radians(min_angle_deg)) ** 2
    return (max_ratio is not None, 0.0 if max_ratio is None else float(max_ratio),
            min_angle_deg is not None, sin2)


def _geometry(K, K_dst, T):
    return (np.ascontiguousarray(K, dtype=np.float64),
            np.ascontiguousarray(K_dst, dtype=np.float64),
            np.ascontiguousarray(T, dtype=np.float64))


_NO_GAP = np.zeros((1, 1, 1, 4))
# Per thread, the last output size's scratch z-buffer, kept between calls with its 1/z
# zeroed (the output pass zeroes it as it reads it): a fresh 1.5 MB buffer per 256x256 call
# costs a memset or first-touch page faults, a tenth of the kernel's time.
_SCRATCH = threading.local()


def _scratch_zbuf(size: tuple[int, int]) -> np.ndarray:
    zbuf = getattr(_SCRATCH, "zbuf", None)
    if zbuf is None or zbuf.shape[1:3] != tuple(size):
        zbuf = np.zeros((1, *size, 4))
        _SCRATCH.zbuf = zbuf
    return zbuf


def warp_outputs(depth: np.ndarray, color: np.ndarray | None, K, K_dst, T, batch: int,
                 extend: bool, both: bool, max_ratio: float | None,
                 min_angle_deg: float | None, size: tuple[int, int]):
    """The public outputs of a frame in one call: ``(status, depth, coords, mask, color,
    grid)`` NumPy arrays of ``depth``'s dtype (see :func:`_warp`; ``color`` None: not
    fetched, the ``grid_sample`` grid returned instead; else ``grid`` None).  ``status``
    is :data:`DRAWN`, or :data:`BEHIND_NEAR_PLANE` / :data:`NEGATIVE_DEPTH` (the arrays are
    then unusable).  ``color`` has ``depth``'s dtype; ``K``, ``K_dst`` ``(Bk, 3, 3)``, ``T``
    ``(Bt, 4, 4)`` (a batch of 1 broadcasts to ``batch``)."""
    ho, wo = size
    dtype = depth.dtype
    zbuf = _scratch_zbuf(size)
    # taken for the call: a call from this thread re-entered meanwhile (none can be) or a
    # kernel that stopped half-way leaves no dirty buffer behind
    _SCRATCH.zbuf = None
    out_depth = np.empty((batch, 1, ho, wo), dtype)
    out_coords = np.empty((batch, 2, ho, wo), dtype)
    out_mask = np.empty((batch, 1, ho, wo), np.bool_)
    fetch = color is not None
    if fetch:
        out_color = np.empty((batch, color.shape[1], ho, wo), dtype)
        out_grid = np.empty((1, 1, 1, 2), dtype)
    else:
        color = np.zeros((1, 1, 1, 1), dtype)
        out_color = np.empty((1, 1, 1, 1), dtype)
        out_grid = np.empty((batch, ho, wo, 2), dtype)
    status = _warp(int(batch), depth, color, *_geometry(K, K_dst, T), bool(extend), bool(both),
                   *_tear_args(max_ratio, min_angle_deg), False, zbuf, _NO_GAP, True, fetch,
                   out_depth, out_coords, out_mask, out_color, out_grid)
    if status != BEHIND_NEAR_PLANE:  # (that one stops half-way: the buffer is dirty)
        _SCRATCH.zbuf = zbuf
    return (status, out_depth, out_coords, out_mask, out_color if fetch else None,
            None if fetch else out_grid)


def warp_buffers(depth: np.ndarray, K, K_dst, T, batch: int, extend: bool, both: bool,
                 max_ratio: float | None, min_angle_deg: float | None, want_gap: bool,
                 size: tuple[int, int]):
    """The z-buffers of a frame: ``(status, (best_w, out_x, out_y, gap))`` float64
    ``(B, ho, wo)`` arrays (``best_w`` 1/z of the winner, 0 empty; ``out_x``, ``out_y`` the
    source pixel, where ``best_w > 0``; ``gap`` the torn triangles' 1/z, 0 where none
    covers, None without ``want_gap``), for the callers that post-process them
    (``fill``)."""
    ho, wo = size
    zbuf = np.empty((batch, ho, wo, 4))
    gap = np.empty((batch, ho, wo, 4)) if want_gap else _NO_GAP
    if want_gap:
        gap[..., 0] = 0.0
    dtype = depth.dtype
    status = _warp(int(batch), depth, np.zeros((1, 1, 1, 1), dtype), *_geometry(K, K_dst, T),
                   bool(extend), bool(both), *_tear_args(max_ratio, min_angle_deg),
                   bool(want_gap), zbuf, gap, False, False, np.empty((1, 1, 1, 1), dtype),
                   np.empty((1, 1, 1, 1), dtype), np.empty((1, 1, 1, 1), np.bool_),
                   np.empty((1, 1, 1, 1), dtype), np.empty((1, 1, 1, 2), dtype))
    return status, (zbuf[..., 0], zbuf[..., 1], zbuf[..., 2],
                    gap[..., 0] if want_gap else None)
