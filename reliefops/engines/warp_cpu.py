"""Compiled CPU kernel of :func:`reliefops.warp_frame` (numba): one pass that projects an
RGB-D frame's pixel grid to the target camera, splits and tears its cells and rasterises the
triangles with a z-test, writing the source pixel seen and the target depth per pixel.

The same surface as the torch path (:func:`reliefops.ops.raster.rasterize_grid_mesh` on the
vertices, the diagonals of :func:`reliefops.ops.raster.cell_diagonals`, the tears of
:func:`reliefops.warp_frame.tear_mask`), drawn by the rasteriser's own compiled triangle
routine (:func:`reliefops.engines.mesh_cpu._raster_triangle`); the two are tested against each
other.  Frames with a vertex at or behind the target's near plane are left to the torch path
(it clips such triangles homogeneously); this kernel then reports False.
"""

from __future__ import annotations

import math

import numpy as np

from reliefops.engines import mesh_cpu
from reliefops.engines._numba import njit as _njit
from reliefops.engines._numba import njit_inline as _njit_inline
from reliefops.engines.mesh_cpu import _cell_triangle, _split_along_ad

AVAILABLE = mesh_cpu.AVAILABLE
_EDGE_EPS = mesh_cpu._EDGE_EPS


@_njit_inline
def _torn(ax, ay, az, bx, by, bz, cx, cy, cz, use_ratio, max_ratio, use_angle, sin2):
    """The tear rule of one triangle (source camera points): depth ratio, grazing angle."""
    if use_ratio:
        lo = min(az, min(bz, cz))
        hi = max(az, max(bz, cz))
        if hi > (1.0 + max_ratio) * lo:
            return True
    if use_angle:
        e1x, e1y, e1z = bx - ax, by - ay, bz - az
        e2x, e2y, e2z = cx - ax, cy - ay, cz - az
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        # three times the centroid: the test is invariant to its scale
        mx, my, mz = ax + bx + cx, ay + by + cy, az + bz + cz
        dot = nx * mx + ny * my + nz * mz
        nn = nx * nx + ny * ny + nz * nz
        mm = mx * mx + my * my + mz * mz
        # |n . m| < sin(angle) |n| |m|, squared (the torch path: the same to rounding)
        if dot * dot < sin2 * nn * mm:
            return True
    return False


@_njit_inline
def _draw(px, py, pw, ax, ay, i0, j0, i1, j1, i2, j2, front, both, ho, wo, out_x, out_y,
          best_w):
    """One triangle of the grid into a z-buffer (either orientation with ``both``): the
    conservative scanline of :func:`reliefops.engines.mesh_cpu._visibility`, writing the
    perspective-correct source pixel of the nearest fragment."""
    x0, y0, w0 = px[i0, j0], py[i0, j0], pw[i0, j0]
    x1, y1, w1 = px[i1, j1], py[i1, j1], pw[i1, j1]
    x2, y2, w2 = px[i2, j2], py[i2, j2], pw[i2, j2]
    e1x, e1y = x1 - x0, y1 - y0
    e2x, e2y = x2 - x0, y2 - y0
    det = e1x * e2y - e2x * e1y
    if both:
        if abs(det) <= 1e-12:
            return
    elif det * front <= 1e-12:
        return
    r0 = max(int(math.ceil(max(min(y0, min(y1, y2)) - _EDGE_EPS, -1.0))), 0)
    r1 = min(int(math.floor(min(max(y0, max(y1, y2)) + _EDGE_EPS, ho + 1.0))), ho - 1)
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
        c0 = max(int(math.ceil(max(lo - _EDGE_EPS, -1.0))), 0)
        c1 = min(int(math.floor(min(hi + _EDGE_EPS, wo + 1.0))), wo - 1)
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
            lw0, lw1, lw2 = l0 * w0, l1 * w1, l2 * w2
            wfrag = lw0 + lw1 + lw2
            if wfrag > best_w[r, c]:
                best_w[r, c] = wfrag
                inv = 1.0 / wfrag
                out_x[r, c] = (lw0 * ax[i0, j0] + lw1 * ax[i1, j1] + lw2 * ax[i2, j2]) * inv
                out_y[r, c] = (lw0 * ay[i0, j0] + lw1 * ay[i1, j1] + lw2 * ay[i2, j2]) * inv


@_njit
def _warp(z, pos, att, kinv, M, kt, front, both, use_ratio, max_ratio, use_angle, sin2,
          want_gap, near, ho, wo, best_w, out_x, out_y, gap_w, gap_x, gap_y, scratch_d):  # noqa: C901
    """z: (B, H, W) float64 (0 = no data); pos, att: (B, 2, H, W) each vertex's source
    pixel (x, y) (where its point is, ``z K^-1 (x, y, 1)``) and the attribute it carries (the
    source pixel reported and fetched); kinv, M = K_dst R K^-1: (B, 3, 3); kt = K_dst t:
    (B, 3); front: (B,) the sign of front faces; both: draw back faces too.  Writes best_w
    (B, ho, wo) 1/z of the winner (0 = empty) and out_x, out_y the source pixel; with
    want_gap, gap_w > 0 where a torn triangle covers.  Returns False (nothing usable written)
    when a vertex with data is at or behind the near plane."""
    batch, height, width = z.shape
    sx = np.empty((height, width))
    sy = np.empty((height, width))
    px = np.empty((height, width))
    py = np.empty((height, width))
    pw = np.empty((height, width))
    for b in range(batch):
        for i in range(height):
            for j in range(width):
                zz = z[b, i, j]
                if not zz > 0:
                    pw[i, j] = 0.0
                    continue
                x, y = pos[b, 0, i, j], pos[b, 1, i, j]
                sx[i, j] = zz * (kinv[b, 0, 0] * x + kinv[b, 0, 1] * y + kinv[b, 0, 2])
                sy[i, j] = zz * (kinv[b, 1, 0] * x + kinv[b, 1, 1] * y + kinv[b, 1, 2])
                hx = zz * (M[b, 0, 0] * x + M[b, 0, 1] * y + M[b, 0, 2]) + kt[b, 0]
                hy = zz * (M[b, 1, 0] * x + M[b, 1, 1] * y + M[b, 1, 2]) + kt[b, 1]
                hz = zz * (M[b, 2, 0] * x + M[b, 2, 1] * y + M[b, 2, 2]) + kt[b, 2]
                if not hz > near:
                    return False
                inv = 1.0 / hz
                px[i, j] = hx * inv
                py[i, j] = hy * inv
                pw[i, j] = inv
        fb = front[b]
        ax, ay = att[b, 0], att[b, 1]
        bw, ox, oy = best_w[b], out_x[b], out_y[b]
        gw, gx, gy = gap_w[b], gap_x[b], gap_y[b]
        for i in range(height - 1):
            for j in range(width - 1):
                ok_a, ok_b = pw[i, j] > 0, pw[i, j + 1] > 0
                ok_c, ok_d = pw[i + 1, j] > 0, pw[i + 1, j + 1] > 0
                count = int(ok_a) + int(ok_b) + int(ok_c) + int(ok_d)
                if count < 3:
                    continue
                za, zb = z[b, i, j], z[b, i, j + 1]
                zc, zd = z[b, i + 1, j], z[b, i + 1, j + 1]
                # the corner rule of cell_diagonals, on the source depths
                along_ad = _split_along_ad(za, zb, zc, zd, ok_a, ok_b, ok_c, ok_d)
                for k in range(2):
                    i0, j0, i1, j1, i2, j2 = _cell_triangle(i, j, along_ad, k)
                    if not (pw[i0, j0] > 0 and pw[i1, j1] > 0 and pw[i2, j2] > 0):
                        continue
                    torn = _torn(sx[i0, j0], sy[i0, j0], z[b, i0, j0],
                                 sx[i1, j1], sy[i1, j1], z[b, i1, j1],
                                 sx[i2, j2], sy[i2, j2], z[b, i2, j2],
                                 use_ratio, max_ratio, use_angle, sin2)
                    if torn and not want_gap:
                        continue
                    if torn:
                        _draw(px, py, pw, ax, ay, i0, j0, i1, j1, i2, j2, fb, both, ho, wo,
                              gx, gy, gw)
                    else:
                        _draw(px, py, pw, ax, ay, i0, j0, i1, j1, i2, j2, fb, both, ho, wo,
                              ox, oy, bw)
    return True


def warp(z: np.ndarray, pos: np.ndarray, att: np.ndarray, kinv: np.ndarray, M: np.ndarray,
         kt: np.ndarray, front: np.ndarray, both: bool, max_ratio: float | None,
         min_angle_deg: float | None, want_gap: bool, near: float, size: tuple[int, int]):
    """Run the kernel; returns ``(best_w, out_x, out_y, gap)`` NumPy arrays (``gap``: the
    torn triangles' ``1/z``, 0 where none covers; None without ``want_gap``), or None when
    the torch path must draw this frame (a vertex behind the near plane)."""
    batch = z.shape[0]
    ho, wo = size
    best_w = np.zeros((batch, ho, wo))
    out_x = np.empty((batch, ho, wo))
    out_y = np.empty((batch, ho, wo))
    gap_shape = (batch, ho, wo) if want_gap else (batch, 1, 1)
    gap_w = np.zeros(gap_shape)
    gap_x, gap_y = np.empty(gap_shape), np.empty(gap_shape)
    scratch_d = np.empty((ho, wo))
    sin2 = 0.0 if min_angle_deg is None else math.sin(math.radians(min_angle_deg)) ** 2
    ok = _warp(np.ascontiguousarray(z, dtype=np.float64),
               np.ascontiguousarray(pos, dtype=np.float64),
               np.ascontiguousarray(att, dtype=np.float64),
               np.ascontiguousarray(kinv, dtype=np.float64),
               np.ascontiguousarray(M, dtype=np.float64),
               np.ascontiguousarray(kt, dtype=np.float64),
               np.ascontiguousarray(front, dtype=np.float64), bool(both),
               max_ratio is not None, 0.0 if max_ratio is None else float(max_ratio),
               min_angle_deg is not None, sin2, bool(want_gap), float(near), ho, wo,
               best_w, out_x, out_y, gap_w, gap_x, gap_y, scratch_d)
    if not ok:
        return None
    return best_w, out_x, out_y, gap_w if want_gap else None


@_njit
def _finish(best_w, out_x, out_y, height, width, depth, coords, grid, mask):
    """The public outputs from the z-buffer, in one pass: depth ``1/w`` (+inf empty),
    coords the source pixel (NaN empty, clamped into the grid), the ``grid_sample`` grid
    (``align_corners=False``; far outside where empty, so zeros padding fetches 0) and the
    mask."""
    batch, ho, wo = best_w.shape
    sx, sy = 2.0 / width, 2.0 / height
    for b in range(batch):
        for r in range(ho):
            for c in range(wo):
                w = best_w[b, r, c]
                if w > 0:
                    x = min(max(out_x[b, r, c], 0.0), width - 1.0)
                    y = min(max(out_y[b, r, c], 0.0), height - 1.0)
                    depth[b, 0, r, c] = 1.0 / w
                    coords[b, 0, r, c] = x
                    coords[b, 1, r, c] = y
                    grid[b, r, c, 0] = (x + 0.5) * sx - 1.0
                    grid[b, r, c, 1] = (y + 0.5) * sy - 1.0
                    mask[b, 0, r, c] = True
                else:
                    depth[b, 0, r, c] = np.inf
                    coords[b, 0, r, c] = np.nan
                    coords[b, 1, r, c] = np.nan
                    grid[b, r, c, 0] = -3.0
                    grid[b, r, c, 1] = -3.0
                    mask[b, 0, r, c] = False


def finish(best_w, out_x, out_y, height: int, width: int, dtype):
    """``(depth, coords, grid, mask)`` NumPy arrays of ``dtype`` (see :func:`_finish`)."""
    batch, ho, wo = best_w.shape
    depth = np.empty((batch, 1, ho, wo), dtype=dtype)
    coords = np.empty((batch, 2, ho, wo), dtype=dtype)
    grid = np.empty((batch, ho, wo, 2), dtype=dtype)
    mask = np.empty((batch, 1, ho, wo), dtype=np.bool_)
    _finish(best_w, out_x, out_y, int(height), int(width), depth, coords, grid, mask)
    return depth, coords, grid, mask


@_njit
def _extend(z, out_z, pos, att):
    """:func:`reliefops.warp_frame._vertex_grid` with ``extend`` on the CPU: ``z`` (B, H, W)
    (0 = no data) into ``out_z`` (B, H+2, W+2) and the vertices' positions and attributes
    ``pos``, ``att`` (B, 2, H+2, W+2), source pixels (the ring at -1 and W, H)."""
    batch, height, width = z.shape
    for b in range(batch):
        for i in range(height + 2):
            for j in range(width + 2):
                x, y = float(j - 1), float(i - 1)
                pos[b, 0, i, j], pos[b, 1, i, j] = x, y
                att[b, 0, i, j], att[b, 1, i, j] = x, y
                zi, zj = i - 1, j - 1
                inside = 0 <= zi < height and 0 <= zj < width
                if inside and z[b, zi, zj] > 0:
                    out_z[b, i, j] = z[b, zi, zj]
                    continue
                out_z[b, i, j] = 0.0
                count, total, ox, oy = 0, 0.0, 0.0, 0.0
                first = True
                for k in range(4):  # left, right, up, down: as the torch path
                    dx, dy = (-1, 0) if k == 0 else (1, 0) if k == 1 else (0, -1) if k == 2 \
                        else (0, 1)
                    ni, nj = zi + dy, zj + dx
                    if 0 <= ni < height and 0 <= nj < width and z[b, ni, nj] > 0:
                        count += 1
                        total += z[b, ni, nj]
                        ox += 0.5 * dx
                        oy += 0.5 * dy
                        if first:
                            att[b, 0, i, j], att[b, 1, i, j] = x + dx, y + dy
                            first = False
                if count > 0:
                    out_z[b, i, j] = total / count
                    pos[b, 0, i, j], pos[b, 1, i, j] = x + ox, y + oy


def extend(z: np.ndarray):
    """``(z, pos, att)`` of the extended vertex grid of ``z`` (B, H, W) (see
    :func:`_extend`)."""
    batch, height, width = z.shape
    out_z = np.empty((batch, height + 2, width + 2))
    pos = np.empty((batch, 2, height + 2, width + 2))
    att = np.empty((batch, 2, height + 2, width + 2))
    _extend(np.ascontiguousarray(z, dtype=np.float64), out_z, pos, att)
    return out_z, pos, att
