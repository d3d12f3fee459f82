"""Compiled CPU reflection mapping on the mesh or splat kernel's fetch of the normals (numba).

``render(shading="reflect")`` in torch is a chain of whole-image passes: a 6-channel
``grid_sample`` of colour and normals, normalisation, incident directions from the visible
points, the reflection, the major-axis table and a ``grid_sample`` of the cube atlas, the
blend.  Each pass is cheap, but together they cost more than the rasterisation itself.  Here
the rasteriser fetches the world normals (and the albedo, when it is blended) as it writes
each pixel, as it fetches colour (``mesh_cpu.render_mesh``'s ``color``), and this kernel
does the rest per covered pixel in one pass: ``N = n / |n|``, ``I`` (the camera's viewing
axis, or the pixel's own ray ``normalize(R^T K^-1 (x, y, 1))``: the direction from the
camera centre to the visible point), ``R = I - 2 (N . I) N``, the cube map's seamless
bilinear lookup on the padded atlas of :func:`reliefops.ops.cubemap.sample_cubemap`, and
``w env(R) + (1 - w) albedo`` with ``w = reflectivity`` (times Schlick's Fresnel term).

It has no autograd: :func:`reliefops.render` uses it only on the CPU when no gradient is
asked for (and without lights, whose Lambert base stays in torch); everywhere else the torch
path runs.  The two are tested against each other.
"""

from __future__ import annotations

import math

import numpy as np

from reliefops.engines._linalg import camera_rays
from reliefops.engines._numba import AVAILABLE
from reliefops.engines._numba import njit as _njit
from reliefops.engines.mesh_cpu import prefetch_footprint

__all__ = ["AVAILABLE", "reflect_fetched"]


# How many covered pixels ahead of the one it looks up the cube-map pass asks for the
# atlas texels (the reflected directions of a row are known before any is looked up): the
# reflection frame 0.97x with it, paired (the atlas leaves the caches during the raster).
ENV_AHEAD = 8


@_njit
def _reflect_fetched(fetched, normal_at, mask, atlas, size, K, R, per_pixel, blend,
                     reflectivity, f0, tiny, defer, out_color, out_reflect, out_weight):
    """fetched: (B, K, h, w) the rasteriser's fetch: the world normal (not yet normalised)
    in channels ``normal_at:normal_at + 3``, the albedo in channels ``0:C`` when ``blend``
    is set; mask: (B, 1, h, w); atlas: (Be, C, 6 P, P) padded cube faces, P = size + 2;
    K, R: (Bk, 3, 3), (Br, 3, 3) the cameras (batch 1 broadcasts), read in float64: the
    rays' matrix R^T K^-1 of each view (K inverted by elimination with partial pivoting,
    as LAPACK's) and its unit viewing axis R[2] / |R[2]| are formed here;
    f0 < 0: no Fresnel; tiny: the smallest normal float of the dtype (the torch path's
    clamp of a squared norm).  Normalises the normal channels of ``fetched`` in place and
    writes out_color (B, C, h, w) where mask is True (it may be ``fetched``'s albedo
    channels: each pixel's albedo is read before its colour is written; elsewhere it comes
    zero-filled).  With ``defer`` set the cube map is not read: out_reflect (B, 3, h, w)
    gets the reflected direction (0 where invalid), out_weight (B, 1, h, w) the blend
    weight, and out_color is not written, for a filtered lookup afterwards.

    Per image row, in passes over its covered pixels: the normals read, then the
    arithmetic (normalisation, incident direction, reflection, the major-axis table,
    Fresnel) on flat arrays, branch-free, so that the compiler vectorises it, then the cube
    map's lookups (gathers, the atlas texels asked for ``ENV_AHEAD`` pixels ahead) and the
    writes.  The scratch arrays hold one row.
    """
    batch, ho, wo = mask.shape[0], mask.shape[2], mask.shape[3]
    be, channels, _, padded = atlas.shape
    scale = float(size)
    cols = np.empty(wo, np.int64)
    nxs, nys, nzs = np.empty(wo), np.empty(wo), np.empty(wo)
    cube_x, cube_y, blend_w = np.empty(wo), np.empty(wo), np.empty(wo)
    refl = np.empty((3, wo))
    rays = np.empty((3, 3))
    for b in range(batch):
        eb = atlas[b if be > 1 else 0]
        br = b if R.shape[0] > 1 else 0
        camera_rays(K, R, b if K.shape[0] > 1 else 0, br, rays)
        axis_x, axis_y, axis_z = (np.float64(R[br, 2, 0]), np.float64(R[br, 2, 1]),
                                  np.float64(R[br, 2, 2]))
        length = max(math.sqrt(axis_x * axis_x + axis_y * axis_y + axis_z * axis_z), 1e-300)
        axis_x, axis_y, axis_z = axis_x / length, axis_y / length, axis_z / length
        for r in range(ho):
            _reflect_row(fetched, normal_at, mask, eb, rays, b, r, wo, channels, padded,
                         scale, axis_x, axis_y, axis_z, per_pixel, blend,
                         reflectivity, f0, tiny, defer, cols, nxs, nys, nzs, cube_x, cube_y,
                         blend_w, refl, out_color, out_reflect, out_weight)


@_njit
def _reflect_row(fetched, normal_at, mask, eb, m, b, r, wo, channels, padded, scale, axis_x,
                 axis_y, axis_z, per_pixel, blend, reflectivity, f0, tiny, defer, cols, nxs,
                 nys, nzs, cube_x, cube_y, blend_w, refl, out_color, out_reflect,
                 out_weight):  # noqa: C901
    """Row ``r`` of view ``b`` (see :func:`_reflect_fetched`)."""
    # 1. The covered pixels, listed without a branch (covered and empty pixels alternate
    # unpredictably at the relief's silhouette), and their fetched normals.
    count = 0
    for c in range(wo):
        cols[count] = c
        count += mask[b, 0, r, c]
    nx_row = fetched[b, normal_at, r]
    ny_row = fetched[b, normal_at + 1, r]
    nz_row = fetched[b, normal_at + 2, r]
    for p in range(count):
        c = cols[p]
        nxs[p], nys[p], nzs[p] = nx_row[c], ny_row[c], nz_row[c]
    # 2. Arithmetic only (vectorised): N, I, R = I - 2 (N . I) N, the major-axis table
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
    # 3. The normals written back, the cube map's bilinear lookup, the blend with the
    # albedo, the writes.
    for p in range(count):
        c = cols[p]
        nx_row[c], ny_row[c], nz_row[c] = nxs[p], nys[p], nzs[p]
        weight = blend_w[p]
        if defer:
            # the filtered lookup follows in torch: hand over R and the weight (the base
            # is the fetched albedo)
            out_reflect[b, 0, r, c] = refl[0, p]
            out_reflect[b, 1, r, c] = refl[1, p]
            out_reflect[b, 2, r, c] = refl[2, p]
            out_weight[b, 0, r, c] = max(weight, 0.0) if weight >= 0 else reflectivity
            continue
        ahead = min(p + ENV_AHEAD, count - 1)
        prefetch_footprint(eb, cube_x[ahead], cube_y[ahead])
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
        for k in range(channels):
            plane = eb[k]
            env = (e00 * plane[y0, x0] + e01 * plane[y0, x1]
                   + e10 * plane[y1, x0] + e11 * plane[y1, x1])
            if blend:
                env = weight * env + (1.0 - weight) * fetched[b, k, r, c]
            out_color[b, k, r, c] = env


def reflect_fetched(fetched: np.ndarray, normal_at: int, mask: np.ndarray,
                    atlas: np.ndarray, size: int, K: np.ndarray, R: np.ndarray,
                    per_pixel: bool, reflectivity: float, fresnel: float | None,
                    blend: bool, defer: bool = False):
    """Run the kernel on the rasteriser's fetch ``fetched`` ``(B, K, h, w)`` (0 where
    empty): the world normals in channels ``normal_at:normal_at + 3``, and with ``blend``
    the albedo in channels ``0:C`` (``normal_at = C``; without it a pure mirror,
    ``reflectivity`` 1, no Fresnel).  The normal channels are normalised in place.

    Returns ``color (B, C, h, w)`` of ``fetched.dtype`` (``fetched``'s albedo channels,
    overwritten, where blended).  ``defer``: the cube map is not looked up; returns
    ``(reflected (B, 3, h, w), weight (B, 1, h, w))`` instead, so that the caller filters
    the lookup and blends ``base + weight (env(R) - base)`` (``base`` the fetched albedo,
    0 for a mirror)."""
    batch, _, ho, wo = fetched.shape
    dtype = fetched.dtype
    channels = atlas.shape[1]
    if blend:
        color = fetched[:, :channels]
    else:
        # zero-filled (the empty pixels' value) by np.full: calloc'ed pages would be zeroed
        # on first touch inside the kernel's scattered writes
        color = np.full((batch, channels, ho, wo) if not defer else (1, channels, 1, 1),
                        0.0, dtype=dtype)
    shape = (batch, 3, ho, wo) if defer else (1, 3, 1, 1)
    reflected = np.full(shape, 0.0, dtype=dtype)
    weight = np.full((shape[0], 1, *shape[2:]), 0.0, dtype=dtype)
    _reflect_fetched(fetched, int(normal_at), np.ascontiguousarray(mask),
                     np.ascontiguousarray(atlas), int(size),
                     np.ascontiguousarray(K), np.ascontiguousarray(R), bool(per_pixel),
                     bool(blend), float(reflectivity),
                     -1.0 if fresnel is None else float(fresnel),
                     float(np.finfo(dtype).tiny), bool(defer), color, reflected, weight)
    if defer:
        return reflected, weight
    return color
