"""Compiled CPU filtered cube-map lookup (numba): :func:`reliefops.ops.cubemap.
sample_cubemap_filtered` in one pass per pixel.

The torch reference builds every intermediate as a whole image: the one-sided differences of
``R`` both ways along both axes, their face-coordinate changes, the footprint, the level of
detail, then up to ``max_anisotropy`` trilinear lookups (two ``grid_sample`` calls each) on
gathered subsets of the pixels.  Each pass is cheap; together they cost about fifteen times a
point lookup.  This kernel does the same per pixel from its four neighbours' directions, on
the same mip atlas (``reliefops._cubemip._MipAtlas``), with the same rules: the smaller of
the forward and backward differences between valid neighbours, OpenGL's face-coordinate
footprint, ``N = min(2^ceil(log2(major / minor)), max_anisotropy)`` trilinear lookups at
``log2(major / N)`` along the major axis, ``grid_sample``'s bilinear taps
(``align_corners=False``, border clamp) inside the padded faces.

It has no autograd: :func:`reliefops.engines.select` (stage ``"env_lookup"``) picks it on
the CPU when neither the faces nor the directions ask for a gradient.  The two are tested
against each other (tests/ops/test_cubemip.py).
"""

from __future__ import annotations

import math

import numpy as np

from reliefops.engines._numba import AVAILABLE
from reliefops.engines._numba import njit as _njit
from reliefops.engines._numba import njit_inline as _njit_inline

__all__ = ["AVAILABLE", "filtered_lookup"]


@_njit_inline
def _face_of(rx, ry, rz):
    """(face, sc, tc, ma, pick_x, pick_y, sgn) of the major-axis table, ties to x, then y,
    then z (as reliefops._cubemap._major_axis)."""
    ax, ay, az = abs(rx), abs(ry), abs(rz)
    pick_x = (ax >= ay) and (ax >= az)
    pick_y = (not pick_x) and (ay > ax) and (ay >= az)
    major = rx if pick_x else (ry if pick_y else rz)
    sgn = 1.0 if major > 0 else (-1.0 if major < 0 else 0.0)
    sc = -sgn * rz if pick_x else (rx if pick_y else sgn * rx)
    tc = sgn * rz if pick_y else -ry
    face = (0.0 if pick_x else (2.0 if pick_y else 4.0)) + (1.0 if major < 0 else 0.0)
    return face, sc, tc, abs(major), pick_x, pick_y, sgn


@_njit_inline
def _selectors(rx, ry, rz):
    """R's face selectors ``(sc, tc, ma, px, py, pz, side)`` (``side`` the face's sign, as
    torch's ``1 - 2 (face mod 2)``) for :func:`_face_change`."""
    face, sc, tc, ma, pick_x, pick_y, _ = _face_of(rx, ry, rz)
    px = 1.0 if pick_x else 0.0
    py = 1.0 if pick_y else 0.0
    side = 1.0 - 2.0 * (face - 2.0 * math.floor(face / 2.0))
    return sc, tc, ma, px, py, 1.0 - px - py, side


@_njit_inline
def _face_change(sel, dx, dy, dz):
    """|d(u, v)| of a change (dx, dy, dz) of R on R's own face (0 for a zero R)."""
    sc, tc, ma, px, py, pz, side = sel
    if ma <= 0:
        return 0.0
    d_sc = side * (pz * dx - px * dz) + py * dx
    d_tc = py * side * dz - (1.0 - py) * dy
    d_ma = side * (px * dx + py * dy + pz * dz)
    inverse = 1.0 / max(ma * ma, 1e-300)
    du = (d_sc * ma - sc * d_ma) * inverse
    dv = (d_tc * ma - tc * d_ma) * inverse
    return math.sqrt(du * du + dv * dv)


@_njit_inline
def _bilinear_add(atlas, item, level, face, s, t, offsets, sizes, weight, acc):
    """acc += weight * the bilinear lookup at (face, s, t) of mip ``level`` of the atlas
    (grid_sample's taps, align_corners=False, border clamp)."""
    channels, height, width = atlas.shape[1], atlas.shape[2], atlas.shape[3]
    size = sizes[level]
    x = 1.0 + s * size - 0.5
    y = offsets[level] + face * (size + 2.0) + 1.0 + t * size - 0.5
    x = min(max(x, 0.0), width - 1.0)
    y = min(max(y, 0.0), height - 1.0)
    x0 = int(math.floor(x))
    y0 = int(math.floor(y))
    tx = x - x0
    ty = y - y0
    x1 = min(x0 + 1, width - 1)
    y1 = min(y0 + 1, height - 1)
    w00 = (1.0 - tx) * (1.0 - ty) * weight
    w01 = tx * (1.0 - ty) * weight
    w10 = (1.0 - tx) * ty * weight
    w11 = tx * ty * weight
    for k in range(channels):
        acc[k] += (w00 * atlas[item, k, y0, x0] + w01 * atlas[item, k, y0, x1]
                   + w10 * atlas[item, k, y1, x0] + w11 * atlas[item, k, y1, x1])


@_njit_inline
def _trilinear_add(atlas, item, rx, ry, rz, lod, levels, offsets, sizes, weight, acc):
    """acc += weight * the trilinear lookup along R at ``lod`` (0 for a zero or non-finite
    R, as the torch lookup)."""
    if not (abs(rx) + abs(ry) + abs(rz) < np.inf):
        return
    face, sc, tc, ma, _, _, _ = _face_of(rx, ry, rz)
    if ma <= 0:
        return
    s = 0.5 * (sc / ma + 1.0)
    t = 0.5 * (tc / ma + 1.0)
    lod = 0.0 if lod != lod else min(max(lod, 0.0), levels - 1.0)
    low = int(math.floor(lod))
    frac = lod - low
    _bilinear_add(atlas, item, low, face, s, t, offsets, sizes, weight * (1.0 - frac), acc)
    if frac > 0:
        high = min(low + 1, levels - 1)
        _bilinear_add(atlas, item, high, face, s, t, offsets, sizes, weight * frac, acc)


@_njit_inline
def _derivative(clean, usable, b, i, j, di, dj, sel):
    """The one-sided difference along (di, dj) that moves R's face coordinates less,
    between usable neighbours; (0, 0, 0) where neither is (see direction_derivatives).
    The caller checked that pixel (i, j) itself is usable."""
    h, w = clean.shape[2], clean.shape[3]
    fi, fj, bi, bj = i + di, j + dj, i - di, j - dj
    fwd_ok = fi < h and fj < w and usable[b, fi, fj]
    bwd_ok = bi >= 0 and bj >= 0 and usable[b, bi, bj]
    cx, cy, cz = clean[b, 0, i, j], clean[b, 1, i, j], clean[b, 2, i, j]
    fx = fy = fz = 0.0
    change_f = np.inf
    if fwd_ok:
        fx = clean[b, 0, fi, fj] - cx
        fy = clean[b, 1, fi, fj] - cy
        fz = clean[b, 2, fi, fj] - cz
        change_f = _face_change(sel, fx, fy, fz)
    if bwd_ok:
        bx = cx - clean[b, 0, bi, bj]
        by = cy - clean[b, 1, bi, bj]
        bz = cz - clean[b, 2, bi, bj]
        if not (fwd_ok and change_f <= _face_change(sel, bx, by, bz)):
            return bx, by, bz
    if fwd_ok:
        return fx, fy, fz
    return 0.0, 0.0, 0.0


@_njit
def _filtered_lookup(R, clean, usable, atlas, offsets, sizes, size, scale, max_anisotropy,
                     floor, out):
    """R: (B, 3, h, w) directions; clean: R with non-finite components 0; usable: (B, h, w)
    bool, the pixels that lend and take differences (inside the mask, clean R non-zero);
    atlas: (Be, C, H, W) the mip atlas; offsets, sizes: (L,) each level's first row and face
    size; size: level 0's face size; scale: 2^bias; writes out (B, C, h, w)."""
    batch, _, h, w = R.shape
    be, channels = atlas.shape[0], atlas.shape[1]
    levels = offsets.shape[0]
    acc = np.empty(channels)
    half = size / 2.0
    for b in range(batch):
        item = b if be > 1 else 0
        for i in range(h):
            for j in range(w):
                rx, ry, rz = R[b, 0, i, j], R[b, 1, i, j], R[b, 2, i, j]
                count = 1
                lod = 0.0
                ax = ay = az = 0.0
                if usable[b, i, j]:
                    sel = _selectors(clean[b, 0, i, j], clean[b, 1, i, j], clean[b, 2, i, j])
                    xx, xy, xz = _derivative(clean, usable, b, i, j, 0, 1, sel)
                    yx, yy, yz = _derivative(clean, usable, b, i, j, 1, 0, sel)
                    xx, xy, xz = xx * scale, xy * scale, xz * scale
                    yx, yy, yz = yx * scale, yy * scale, yz * scale
                    rho_x = max(_face_change(sel, xx, xy, xz) * half, floor)
                    rho_y = max(_face_change(sel, yx, yy, yz) * half, floor)
                    x_major = rho_x >= rho_y
                    major = rho_x if x_major else rho_y
                    minor = rho_y if x_major else rho_x
                    if x_major:
                        ax, ay, az = xx, xy, xz
                    else:
                        ax, ay, az = yx, yy, yz
                    if major > 0 and ax * ax + ay * ay + az * az > 0:
                        ratio = min(max(major / max(minor, 1e-30), 1.0),
                                    float(max_anisotropy))
                        count = int(2.0 ** math.ceil(math.log2(ratio)))
                    lod = math.log2(max(major / count, 1e-30))
                elif floor > 0:
                    lod = math.log2(floor)
                for k in range(channels):
                    acc[k] = 0.0
                for n in range(count):
                    offset = (n + 0.5) / count - 0.5
                    _trilinear_add(atlas, item, rx + offset * ax, ry + offset * ay,
                                   rz + offset * az, lod, levels, offsets, sizes, 1.0 / count,
                                   acc)
                for k in range(channels):
                    out[b, k, i, j] = acc[k]


def filtered_lookup(directions: np.ndarray, valid: np.ndarray, atlas: np.ndarray,
                    offsets: np.ndarray, sizes: np.ndarray, size: int, bias: float,
                    max_anisotropy: int, min_footprint: float = 0.0) -> np.ndarray:
    """Run the kernel; returns the ``(B, C, h, w)`` colours in the atlas's dtype.

    ``directions`` ``(B, 3, h, w)`` (batch ``B``; an atlas of batch 1 serves every item),
    ``valid`` ``(B, 1, h, w)`` bool."""
    batch, _, h, w = directions.shape
    out = np.zeros((batch, atlas.shape[1], h, w), dtype=atlas.dtype)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    clean = np.nan_to_num(directions, nan=0.0, posinf=0.0, neginf=0.0)
    usable = np.ascontiguousarray(valid[:, 0], dtype=np.bool_) & (
        (clean * clean).sum(1) > 0)
    _filtered_lookup(directions, clean, usable, np.ascontiguousarray(atlas),
                     np.ascontiguousarray(offsets, dtype=np.float64),
                     np.ascontiguousarray(sizes, dtype=np.float64), float(size),
                     float(2.0 ** bias), int(max_anisotropy), float(min_footprint), out)
    return out
