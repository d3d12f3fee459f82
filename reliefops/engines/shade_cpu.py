"""Compiled CPU reflection mapping on the mesh kernel's sampling grid (numba).

``render(shading="reflect")`` in torch is a chain of whole-image passes: a 6-channel
``grid_sample`` of colour and normals, normalisation, incident directions from the visible
points, the reflection, the major-axis table and a ``grid_sample`` of the cube atlas, the
blend.  Each pass is cheap, but together they cost more than the rasterisation itself.  This
kernel does the same per covered pixel in one pass: the bilinear fetch of the world normal
(and of the albedo when it is blended), ``N = n / |n|``, ``I`` (the camera's viewing axis, or
the pixel's own ray ``normalize(R^T K^-1 (x, y, 1))``: the direction from the camera centre
to the visible point), ``R = I - 2 (N . I) N``, the cube map's seamless bilinear lookup on
the padded atlas of :func:`reliefops.ops.cubemap.sample_cubemap`, and
``w env(R) + (1 - w) albedo`` with ``w = reflectivity`` (times Schlick's Fresnel term).

It has no autograd: :func:`reliefops.render` uses it only on the CPU when no gradient is
asked for (and without lights, whose Lambert base stays in torch); everywhere else the torch
path runs.  The two are tested against each other.
"""

from __future__ import annotations

import math

import numpy as np

from reliefops.engines._numba import AVAILABLE
from reliefops.engines._numba import njit as _njit
from reliefops.engines._numba import njit_inline as _njit_inline
from reliefops.engines.mesh_cpu import FETCH_AHEAD_ROWS, FETCH_AHEAD_STEP, prefetch_footprint

__all__ = ["AVAILABLE", "reflect_on_grid"]


@_njit_inline
def _texel_weights(gx, gy, height, width):
    """grid_sample's bilinear taps (``align_corners=False``, zeros padding) of a grid point:
    the four texel indices and weights (0 for a neighbour outside the image)."""
    x = ((gx + 1.0) * width - 1.0) * 0.5
    y = ((gy + 1.0) * height - 1.0) * 0.5
    x0 = int(math.floor(x))
    y0 = int(math.floor(y))
    tx = x - x0
    ty = y - y0
    wx0 = 1.0 - tx if x0 >= 0 else 0.0
    wx1 = tx if x0 + 1 < width else 0.0
    wy0 = 1.0 - ty if y0 >= 0 else 0.0
    wy1 = ty if y0 + 1 < height else 0.0
    xa = min(max(x0, 0), width - 1)
    xb = min(max(x0 + 1, 0), width - 1)
    ya = min(max(y0, 0), height - 1)
    yb = min(max(y0 + 1, 0), height - 1)
    return xa, xb, ya, yb, wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1


@_njit
def _reflect_on_grid(grid, mask, normals, albedo, atlas, size, rays, axis, per_pixel,
                     blend, reflectivity, f0, tiny, defer, out_color, out_normal,
                     out_reflect, out_weight):  # noqa: C901
    """grid: (B, h, w, 2) the mesh kernel's sampling grid; mask: (B, 1, h, w);
    normals: (Bn, 3, H, W) world normals per texel; albedo: (Ba, C, H, W), read only when
    blend is set; atlas: (Be, C, 6 P, P) padded cube faces, P = size + 2; rays: (B, 3, 3)
    the matrix R^T K^-1 of each view; axis: (B, 3) its unit viewing axis; f0 < 0: no
    Fresnel; tiny: the smallest normal float of the dtype (the torch path's clamp of a
    squared norm).  Writes out_color (B, C, h, w) and out_normal (B, 3, h, w) where mask is
    True (they come zero-filled).  With ``defer`` set the cube map is not read: out_reflect
    (B, 3, h, w) gets the reflected direction (0 where invalid), out_weight (B, 1, h, w) the
    blend weight and out_color the albedo (when blended), for a filtered lookup afterwards.

    Per image row, in passes over its covered pixels: those that read texels or cube faces
    (gathers), and between them the arithmetic (normalisation, incident direction,
    reflection, the major-axis table, Fresnel) on flat arrays, branch-free, so that the
    compiler vectorises it: one scalar loop doing everything was latency-bound, twice as
    slow.  The scratch arrays hold one row (whole-image scratch would be fresh pages every
    call, and first-touch page faults cost more than the arithmetic).
    """
    batch, ho, wo = grid.shape[0], grid.shape[1], grid.shape[2]
    bn, _, height, width = normals.shape
    ba = albedo.shape[0]
    be, channels, _, padded = atlas.shape
    scale = float(size)
    n = wo
    cols = np.empty(n, np.int64)
    taps = np.empty((4, n), np.int64)  # texel rows ya, yb and columns xa, xb
    weights = np.empty((4, n))  # their bilinear weights
    nxs, nys, nzs = np.empty(n), np.empty(n), np.empty(n)
    cube_x, cube_y, blend_w = np.empty(n), np.empty(n), np.empty(n)
    refl = np.empty((3, n))
    for b in range(batch):
        nb = normals[b if bn > 1 else 0]
        ab = albedo[b if ba > 1 else 0]
        eb = atlas[b if be > 1 else 0]
        m = rays[b]
        axis_x, axis_y, axis_z = axis[b, 0], axis[b, 1], axis[b, 2]
        for r in range(ho):
            # the texels a few rows down, asked for now (as the mesh kernel's output pass,
            # mesh_cpu.prefetch_rows_ahead): the normals, and the albedo where blended
            ra = r + FETCH_AHEAD_ROWS
            if ra < ho:
                for c in range(0, wo, FETCH_AHEAD_STEP):
                    if mask[b, 0, ra, c]:
                        gx = ((grid[b, ra, c, 0] + 1.0) * width - 1.0) * 0.5
                        gy = ((grid[b, ra, c, 1] + 1.0) * height - 1.0) * 0.5
                        prefetch_footprint(nb, gx, gy)
                        if blend:
                            prefetch_footprint(ab, gx, gy)
            _reflect_row(grid, mask, nb, ab, eb, m, b, r, wo, height, width, channels,
                         padded, scale, axis_x, axis_y, axis_z, per_pixel, blend,
                         reflectivity, f0, tiny, defer, cols, taps, weights, nxs, nys, nzs,
                         cube_x, cube_y, blend_w, refl, out_color, out_normal, out_reflect,
                         out_weight)


@_njit
def _reflect_row(grid, mask, nb, ab, eb, m, b, r, wo, height, width, channels, padded, scale,
                 axis_x, axis_y, axis_z, per_pixel, blend, reflectivity, f0, tiny, defer,
                 cols, taps, weights, nxs, nys, nzs, cube_x, cube_y, blend_w, refl,
                 out_color, out_normal, out_reflect, out_weight):  # noqa: C901
    """Row ``r`` of view ``b`` (see :func:`_reflect_on_grid`)."""
    # 1. The covered pixels, listed without a branch (covered and empty pixels alternate
    # unpredictably at the relief's silhouette).
    count = 0
    for c in range(wo):
        cols[count] = c
        count += mask[b, 0, r, c]
    # 2. The world normal's bilinear fetch (grid_sample's taps: align_corners=False,
    # zeros padding; the grid is clamped to texel centres where covered).
    for p in range(count):
        # the normal texels of the covered pixel 8 along, asked for now (they are in L2,
        # not L1, when the fetch reaches them: about 0.97x the reflection frame, paired)
        ahead = cols[min(p + 8, count - 1)]
        prefetch_footprint(nb, ((grid[b, r, ahead, 0] + 1.0) * width - 1.0) * 0.5,
                           ((grid[b, r, ahead, 1] + 1.0) * height - 1.0) * 0.5)
        c = cols[p]
        xa, xb, ya, yb, w00, w01, w10, w11 = _texel_weights(
            grid[b, r, c, 0], grid[b, r, c, 1], height, width)
        taps[0, p], taps[1, p], taps[2, p], taps[3, p] = ya, yb, xa, xb
        weights[0, p], weights[1, p], weights[2, p], weights[3, p] = w00, w01, w10, w11
        nxs[p] = (w00 * nb[0, ya, xa] + w01 * nb[0, ya, xb]
                  + w10 * nb[0, yb, xa] + w11 * nb[0, yb, xb])
        nys[p] = (w00 * nb[1, ya, xa] + w01 * nb[1, ya, xb]
                  + w10 * nb[1, yb, xa] + w11 * nb[1, yb, xb])
        nzs[p] = (w00 * nb[2, ya, xa] + w01 * nb[2, ya, xb]
                  + w10 * nb[2, yb, xa] + w11 * nb[2, yb, xb])
    # 3. Arithmetic only (vectorised): N, I, R = I - 2 (N . I) N, the major-axis table
    # (ties to x, then y, then z: sc = -sgn rz | rx | sgn rx, tc = -ry | sgn rz | -ry,
    # as _major_axis), the padded-atlas pixel of (face, s, t) (s S + 0.5 across,
    # face P + t S + 0.5 down, clamped as grid_sample's border padding) and the blend
    # weight.  A zero or non-finite reflection reads nothing (weight -1 marks it).
    fr = float(r)
    for p in range(count):
        nx, ny, nz = nxs[p], nys[p], nzs[p]
        # render's normalisation: rsqrt of the squared norm clamped at 1e-24
        inv = 1.0 / math.sqrt(max(nx * nx + ny * ny + nz * nz, 1e-24))
        nx *= inv
        ny *= inv
        nz *= inv
        nxs[p], nys[p], nzs[p] = nx, ny, nz
        fc = float(cols[p])
        ix = m[0, 0] * fc + m[0, 1] * fr + m[0, 2]
        iy = m[1, 0] * fc + m[1, 1] * fr + m[1, 2]
        iz = m[2, 0] * fc + m[2, 1] * fr + m[2, 2]
        squared = ix * ix + iy * iy + iz * iz
        inv = (1.0 / math.sqrt(max(squared, tiny))) if squared > 0 else 0.0
        ix = ix * inv if per_pixel else axis_x
        iy = iy * inv if per_pixel else axis_y
        iz = iz * inv if per_pixel else axis_z
        n_dot_i = nx * ix + ny * iy + nz * iz
        rx = ix - 2.0 * n_dot_i * nx
        ry = iy - 2.0 * n_dot_i * ny
        rz = iz - 2.0 * n_dot_i * nz
        ax, ay, az = abs(rx), abs(ry), abs(rz)
        pick_x = (ax >= ay) & (ax >= az)
        pick_y = (ay > ax) & (ay >= az) & (not pick_x)
        major = rx if pick_x else (ry if pick_y else rz)
        sgn = 1.0 if major > 0 else (-1.0 if major < 0 else 0.0)
        sc = -sgn * rz if pick_x else (rx if pick_y else sgn * rx)
        tc = sgn * rz if pick_y else -ry
        face = (0.0 if pick_x else (2.0 if pick_y else 4.0)) + (1.0 if major < 0 else 0.0)
        ma = abs(major)
        valid = (ma > 0) & (ax + ay + az < np.inf)
        inv_ma = 1.0 / ma if valid else 0.0
        cube_x[p] = min(max((sc * inv_ma + 1.0) * 0.5 * scale + 0.5, 0.0), padded - 1.0)
        cube_y[p] = min(max(face * padded + (tc * inv_ma + 1.0) * 0.5 * scale + 0.5, 0.0),
                        6.0 * padded - 1.0)
        fade = 1.0 - min(max(-n_dot_i, 0.0), 1.0)
        fresnel = f0 + (1.0 - f0) * (fade * fade) * (fade * fade) * fade
        weight = reflectivity * fresnel if f0 >= 0 else reflectivity
        blend_w[p] = weight if valid else -1.0
        refl[0, p] = rx if valid else 0.0
        refl[1, p] = ry if valid else 0.0
        refl[2, p] = rz if valid else 0.0
    # 4. The cube map's bilinear lookup, the blend with the albedo, the writes.
    for p in range(count):
        c = cols[p]
        out_normal[b, 0, r, c] = nxs[p]
        out_normal[b, 1, r, c] = nys[p]
        out_normal[b, 2, r, c] = nzs[p]
        weight = blend_w[p]
        if defer:
            # the filtered lookup follows in torch: hand over R, the weight and the base
            out_reflect[b, 0, r, c] = refl[0, p]
            out_reflect[b, 1, r, c] = refl[1, p]
            out_reflect[b, 2, r, c] = refl[2, p]
            out_weight[b, 0, r, c] = max(weight, 0.0) if weight >= 0 else reflectivity
            if blend:
                ya, yb, xa, xb = taps[0, p], taps[1, p], taps[2, p], taps[3, p]
                w00, w01, w10, w11 = weights[0, p], weights[1, p], weights[2, p], weights[3, p]
                for k in range(channels):
                    out_color[b, k, r, c] = (w00 * ab[k, ya, xa] + w01 * ab[k, ya, xb]
                                             + w10 * ab[k, yb, xa] + w11 * ab[k, yb, xb])
            continue
        px, py = cube_x[p], cube_y[p]
        x0 = int(px)
        y0 = int(py)
        tx = px - x0
        ty = py - y0
        x1 = min(x0 + 1, padded - 1)
        y1 = min(y0 + 1, 6 * padded - 1)
        seen = 1.0 if weight >= 0 else 0.0
        e00 = (1.0 - tx) * (1.0 - ty) * seen
        e01 = tx * (1.0 - ty) * seen
        e10 = (1.0 - tx) * ty * seen
        e11 = tx * ty * seen
        weight = max(weight, 0.0) if seen > 0 else reflectivity
        ya, yb, xa, xb = taps[0, p], taps[1, p], taps[2, p], taps[3, p]
        w00, w01, w10, w11 = weights[0, p], weights[1, p], weights[2, p], weights[3, p]
        for k in range(channels):
            plane = eb[k]
            env = (e00 * plane[y0, x0] + e01 * plane[y0, x1]
                   + e10 * plane[y1, x0] + e11 * plane[y1, x1])
            if blend:
                base = (w00 * ab[k, ya, xa] + w01 * ab[k, ya, xb]
                        + w10 * ab[k, yb, xa] + w11 * ab[k, yb, xb])
                env = weight * env + (1.0 - weight) * base
            out_color[b, k, r, c] = env


def reflect_on_grid(grid: np.ndarray, mask: np.ndarray, normals: np.ndarray,
                    albedo: np.ndarray | None, atlas: np.ndarray, size: int,
                    rays: np.ndarray, axis: np.ndarray, per_pixel: bool,
                    reflectivity: float, fresnel: float | None, defer: bool = False):
    """Run the kernel; returns ``(color (B, C, h, w), normal (B, 3, h, w))`` NumPy arrays
    of ``normals.dtype``.  ``albedo`` None: a pure mirror (``reflectivity`` 1, no
    Fresnel).

    ``defer``: the cube map is not looked up; returns ``(base, normal, reflected (B, 3, h,
    w), weight (B, 1, h, w))`` instead, ``base`` the fetched albedo (zeros for a mirror), so
    that the caller filters the lookup and blends ``base + weight (env(R) - base)``."""
    batch, ho, wo = grid.shape[:3]
    dtype = normals.dtype
    channels = atlas.shape[1] if albedo is None else albedo.shape[1]
    # zero-filled (the empty pixels' value) by np.full: calloc'ed pages would be zeroed on
    # first touch inside the kernel's scattered writes
    color = np.full((batch, channels, ho, wo), 0.0, dtype=dtype)
    normal = np.full((batch, 3, ho, wo), 0.0, dtype=dtype)
    shape = (batch, 3, ho, wo) if defer else (1, 3, 1, 1)
    reflected = np.full(shape, 0.0, dtype=dtype)
    weight = np.full((shape[0], 1, *shape[2:]), 0.0, dtype=dtype)
    blend = albedo is not None
    if albedo is None:
        albedo = np.zeros((1, channels, 1, 1), dtype=dtype)  # not read
    _reflect_on_grid(np.ascontiguousarray(grid), np.ascontiguousarray(mask),
                     np.ascontiguousarray(normals), np.ascontiguousarray(albedo),
                     np.ascontiguousarray(atlas), int(size),
                     np.ascontiguousarray(rays, dtype=np.float64),
                     np.ascontiguousarray(axis, dtype=np.float64), bool(per_pixel), blend,
                     float(reflectivity), -1.0 if fresnel is None else float(fresnel),
                     float(np.finfo(dtype).tiny), bool(defer), color, normal, reflected,
                     weight)
    if defer:
        return color, normal, reflected, weight
    return color, normal
