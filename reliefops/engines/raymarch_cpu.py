"""The compiled CPU ray-march: :func:`reliefops.ops.raymarch.raymarch_surface`'s search, one
ray at a time.

The torch reference evaluates every linear-search sample of every ray (``2 max(H, W)`` of
them along each segment, tens per texel crossed), then bisects the first crossing.  This
kernel finds the same crossing with a fraction of the work, on the same samples (the same
set-up, :func:`reliefops.ops.raymarch.march_setup`, and the same box clip,
:func:`clip_to_box`) and the same rules:

- the height is the bilinear, border-clamped displacement as ``grid_sample``
  (``align_corners=False``, ``padding_mode="border"``) reads it;
- a crossing is a sample pair with ``gap > 0`` then ``gap <= 0``, ``gap = sign (d_ray -
  height)``; with a mask, one of the pair must lie over a texel that holds surface; a
  crossing placed over an empty texel is no hit and the ray goes on to its next one.

How it does less:

- before each sample it proves the longest stretch of the ray on which ``gap`` keeps its
  sign (a min/max pyramid of the height field walked as maximum mipmaps, then the exact
  quadratic of the cell where the bounds stop), and jumps over the samples in it: they hold
  no crossing, so the first crossing found is the reference's, sample for sample;
- for the rays of a view it starts the first walk where the ray may first enter a 4x4-cell
  block's height range, found for all the view's rays at once by rasterising the blocks'
  boxes (:func:`_block_entries`): the walk down from the top of the relief volume, the
  same for neighbouring rays, is not repeated ray by ray;
- it places the crossing at the exact root of the gap (a quadratic in each cell the
  sample step crosses) where the step holds exactly one root: the limit of the reference's
  bisection, which stops up to ``(t_k - t_(k-1)) 2^-refinements`` past it; a step holding
  several roots (a feature thinner than the step), or a near-tangent one, is bisected as
  the reference does.
- the steps most rays take after their entry (the first cells' proofs, the sample after
  them, the crossing's root) are done for a chunk of rays at once, in loops without a
  branch that the compiler vectorises (:func:`_entry_cells`, :func:`_first_samples`,
  :func:`_crossing_roots`), with the scalar code's arithmetic: the same bits.

Convention:
    Inputs and outputs as the reference's (``coords`` in texels ``(u, v)``, 0 where empty;
    depth the ray parameter, ``+inf`` where empty).  Arithmetic is float64 whatever the
    texture's dtype: float64 results agree with the torch reference to its last bisection
    interval (6e-9 texel, 2e-11 relative depth on the benchmark scene); float32 ones to
    the reference's float32 rounding of ``t`` (5e-5 texel, 2e-7 relative depth there).
    ``march(..., skipping=False)`` is the plain march of every sample with the reference's
    bisection; tests/engines/test_raymarch_cpu.py holds the fast path to it on random rays.

Rays are independent, so splitting them across threads (``threads > 1``: small ranges of
rays, each thread claiming the next, on the kernels' shared pool,
:func:`reliefops.engines._threads.run_phases`; the kernel releases the GIL) gives the
single-threaded result bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from reliefops.engines._linalg import batch_item, camera_rays, solve3
from reliefops.engines._numba import index, njit, njit_inline
from reliefops.engines._scratch import ScratchPool
from reliefops.engines._sync import claim, item_done, team_begin, team_end, wait_done
from reliefops.engines._threads import run_phases, run_team
from reliefops.engines.mesh_cpu import (
    FETCH_AHEAD_ROWS,
    FETCH_AHEAD_STEP,
    _fetch_texel,
    prefetch_footprint,
)

__all__ = ["clip_to_box", "march", "pixel_deltas", "sampling_grid"]


@njit_inline
def _height(disp, b, u, v):
    """grid_sample's bilinear, border-clamped read of ``disp[b]`` at texel ``(u, v)``."""
    height, width = disp.shape[1], disp.shape[2]
    # grid_sample's pixel coordinate (align_corners=False) of the reference's grid
    # u (2 / W) - 1 is u - 1/2; the reference's round trip through the grid differs from it
    # by an ulp at most.
    x = min(max(u - 0.5, 0.0), width - 1.0)
    y = min(max(v - 0.5, 0.0), height - 1.0)
    x0 = int(math.floor(x))
    y0 = int(math.floor(y))
    x1 = min(x0 + 1, width - 1)
    y1 = min(y0 + 1, height - 1)
    wx = x - x0
    wy = y - y0
    top = disp[b, y0, x0] * (1.0 - wx) + disp[b, y0, x1] * wx
    bottom = disp[b, y1, x0] * (1.0 - wx) + disp[b, y1, x1] * wx
    return top * (1.0 - wy) + bottom * wy


@njit_inline
def _holds_surface(valid, b, u, v):
    """Inside the quad and, with a mask, over a texel that is not empty."""
    height, width = valid.shape[1], valid.shape[2]
    if not (u >= 0.0 and u <= width and v >= 0.0 and v <= height):
        return False
    if valid.shape[0] == 0:
        return True
    tu = min(max(int(math.floor(u)), 0), width - 1)
    tv = min(max(int(math.floor(v)), 0), height - 1)
    return valid[b, tv, tu]


# --- proving stretches of a ray free of crossings ------------------------------------------
#
# The reference's samples are dense (``steps`` of them along every segment, ~10-50 per
# texel), but a crossing can only lie where the ray comes close to the surface.  Before each
# sample the kernel proves, with bounds of the height field, the longest stretch of the ray
# on which ``gap`` keeps the sign it has now (by more than ``_MARGIN``), and jumps over the
# samples in it: with every sample of the stretch on the same side no pair of them is a
# crossing, so the first crossing found is the reference's, sample for sample.  The proofs:
#
# - a min/max pyramid of the height field (level 0: each cell's four corner texels, level
#   ``L``: blocks of ``2^L x 2^L`` cells), walked as in maximum-mipmap ray tracing (Tevs et
#   al. 2008): a block whose height range the ray's ``d`` range clears is skipped whole, and
#   the walk climbs a level; one it does not clear is split (a level down);
# - in a single cell the bilinear height along the ray is a quadratic in ``t``, so the first
#   ``t`` where the gap comes within ``_MARGIN`` of zero is a root, solved exactly.
#
# Bilinear interpolation is a convex combination of the four corners, so each bound holds
# for the clamped border strips too (they repeat the edge texels).  ``_MARGIN`` (in units of
# the relief's height) absorbs every rounding of the bounds and roots: a sample within it of
# the surface is always evaluated, never skipped.

_MARGIN = 1e-7
# 2^-level for every level a pyramid can have (a lookup, not a division, per step)
_INV_SIZE = np.array([2.0 ** -level for level in range(64)])


def pyramid_levels(height: int, width: int):
    """The min/max pyramid's layout for a ``height x width`` field (both ``>= 2``):
    ``(nx, ny, offset)`` int64 arrays, level ``L``'s block ``(j, i)`` at ``offset[L] + j
    nx[L] + i``, level 0 the ``(H - 1) x (W - 1)`` cells between texel centres, each level
    half the one below (rounded up) down to a single block; and the blocks' total."""
    sizes = [(width - 1, height - 1)]
    while sizes[-1] != (1, 1):
        nx, ny = sizes[-1]
        sizes.append(((nx + 1) // 2, (ny + 1) // 2))
    level_nx = np.array([nx for nx, _ in sizes], dtype=np.int64)
    level_ny = np.array([ny for _, ny in sizes], dtype=np.int64)
    counts = level_nx * level_ny
    offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return level_nx, level_ny, offset, int(counts.sum())


@njit
def _fill_pyramid(disp, level_nx, level_ny, offset, low, high):
    """Min/max pyramid of ``disp`` ``(B, H, W)`` (``H, W >= 2``) into ``low``/``high``
    ``(B, total)`` in :func:`pyramid_levels`' layout."""
    batch, height, width = disp.shape
    levels = level_nx.shape[0]
    for b in range(batch):
        nx = width - 1
        for j in range(height - 1):
            for i in range(width - 1):
                a, c = disp[b, j, i], disp[b, j, i + 1]
                e, f = disp[b, j + 1, i], disp[b, j + 1, i + 1]
                low[b, j * nx + i] = min(min(a, c), min(e, f))
                high[b, j * nx + i] = max(max(a, c), max(e, f))
        for level in range(1, levels):
            nx, ny, at = level_nx[level], level_ny[level], offset[level]
            fine_nx, fine_ny, fine_at = level_nx[level - 1], level_ny[level - 1], offset[level - 1]
            for j in range(ny):
                # the block's 2x2 finer blocks, the last row or column taken twice where the
                # finer level has an odd count (a min and a max over the same values)
                row0 = fine_at + 2 * j * fine_nx
                row1 = fine_at + min(2 * j + 1, fine_ny - 1) * fine_nx
                for i in range(nx):
                    i0, i1 = 2 * i, min(2 * i + 1, fine_nx - 1)
                    low[b, at + j * nx + i] = min(min(low[b, row0 + i0], low[b, row0 + i1]),
                                                  min(low[b, row1 + i0], low[b, row1 + i1]))
                    high[b, at + j * nx + i] = max(max(high[b, row0 + i0],
                                                       high[b, row0 + i1]),
                                                   max(high[b, row1 + i0],
                                                       high[b, row1 + i1]))


def _pyramid(disp: np.ndarray):
    """The min/max pyramid of ``disp`` ``(B, H, W)`` float64 in new arrays: ``(low, high,
    nx, ny, offset)`` (:func:`pyramid_levels`, :func:`_fill_pyramid`)."""
    level_nx, level_ny, offset, total = pyramid_levels(disp.shape[1], disp.shape[2])
    low = np.empty((disp.shape[0], total))
    high = np.empty((disp.shape[0], total))
    _fill_pyramid(disp, level_nx, level_ny, offset, low, high)
    return low, high, level_nx, level_ny, offset


def height_field(disp: np.ndarray) -> tuple[np.ndarray, ...]:
    """What :func:`march` derives from a displacement ``(B, H, W)`` before it marches: the
    field in float64 (C-contiguous) and its min/max pyramid, ``(disp, low, high, nx, ny,
    offset)`` (:func:`_pyramid`; a stand-in of one block, not read, for a field less than two
    texels wide).  Made once for a texture seen by many views and handed to
    :func:`march` (``field``), it is not rebuilt on every call."""
    disp = np.ascontiguousarray(disp, dtype=np.float64)
    if disp.shape[1] >= 2 and disp.shape[2] >= 2:
        return (disp, *_pyramid(disp))
    return (disp, np.zeros((disp.shape[0], 1)), np.zeros((disp.shape[0], 1)),
            np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
            np.zeros(1, dtype=np.int64))


@njit_inline
def _block_along(p, dp, inv_dp, t, size, inv_size, count):
    """The block (of ``size`` cells, ``count`` of them, the first and last reaching out to
    infinity) that the ray ``p + t dp`` is in just after ``t``, and the ``t`` it leaves it
    (``inv_dp = 1 / dp``, ``inv_size = 1 / size``: multiplies, not divisions, in the walk's
    inner loop, whose every step waits on the one before)."""
    i = min(max(int(math.floor((p + t * dp) * inv_size)), 0), count - 1)
    if dp > 0.0:
        if i == count - 1:
            return i, np.inf
        leave = ((i + 1) * size - p) * inv_dp
        if leave <= t:  # rounded onto the boundary it is crossing: the next block
            i += 1
            if i == count - 1:
                return i, np.inf
            leave = ((i + 1) * size - p) * inv_dp
        return i, leave
    if dp < 0.0:
        if i == 0:
            return i, np.inf
        leave = (i * size - p) * inv_dp
        if leave <= t:
            i -= 1
            if i == 0:
                return i, np.inf
            leave = (i * size - p) * inv_dp
        return i, leave
    return i, np.inf


@njit_inline
def _region_along(p, dp, inv_dp, t, n):
    """The interpolation region along one axis of ``n`` texels that the ray is in just after
    ``t`` (a float): ``-1`` (the clamped strip before the first centre), ``0 .. n - 2``
    (between centres ``r`` and ``r + 1``), ``n - 1`` (the strip after the last), and when it
    leaves.  Without a branch, so that the chunked loops that call it vectorise."""
    r = min(max(math.floor(p + t * dp), -1.0), n - 1.0)
    forward, backward = dp > 0.0, dp < 0.0
    # rounded onto the boundary it is crossing: the next region
    leave = ((r + 1.0 if forward else r) - p) * inv_dp
    at_end = (r == n - 1.0) if forward else (r == -1.0)
    moved = (forward | backward) & (not at_end) & (leave <= t)
    r = r + (1.0 if forward else -1.0) if moved else r
    leave = ((r + 1.0 if forward else r) - p) * inv_dp if moved else leave
    at_end = (r == n - 1.0) if forward else (r == -1.0)
    return r, np.inf if (at_end or not (forward | backward)) else leave


@njit_inline
def _corners_along(r, p, dp, t, n):
    """Texels ``(first, second)`` (floats) and the weight ``a + b (t' - t)`` of the second
    in region ``r``: in the strips the weight is 0 (the edge texel repeats).  Without a
    branch."""
    inside = (r >= 0.0) & (r < n - 1.0)
    first = min(max(r, 0.0), n - 1.0)
    return (first, min(r + 1.0, n - 1.0) if inside else first,
            (p + t * dp - r) if inside else 0.0, dp if inside else 0.0)


@njit_inline
def _height_along(disp, b, px, py, dx, dy, rx, ry, t):
    """The bilinear height along the ray in interpolation region ``(rx, ry)`` (see
    :func:`_region_along`) as a quadratic in ``s = t' - t``: ``(h0, h1, h2)``,
    ``h = h0 + h1 s + h2 s^2``."""
    height, width = disp.shape[1], disp.shape[2]
    xa, xb, ax, bx = _corners_along(rx, px, dx, t, width)
    ya, yb, ay, by = _corners_along(ry, py, dy, t, height)
    # unsigned indices (see reliefops.engines._numba.index), as the walk's below
    ua, ub, va, vb = index(xa), index(xb), index(ya), index(yb)
    c00, c10 = disp[b, va, ua], disp[b, va, ub]
    c01, c11 = disp[b, vb, ua], disp[b, vb, ub]
    # h = c00 + p wx + q wy + r wx wy with wx = ax + bx s, wy = ay + by s
    p_, q_, r_ = c10 - c00, c01 - c00, c00 - c10 - c01 + c11
    return (c00 + p_ * ax + q_ * ay + r_ * ax * ay,
            p_ * bx + q_ * by + r_ * (ax * by + ay * bx),
            r_ * bx * by)


@njit_inline
def _cell_first_near(disp, b, px, py, ez, dx, dy, dz, inv_dx, inv_dy, sigma, t, t_limit):
    """In the cell the ray is in after ``t``: ``(True, t*)`` with ``t*`` the first ``t' >= t``
    where ``sigma (d - h)`` comes down to ``_MARGIN``, or ``(False, t_leave)`` where it stays
    above it until the ray leaves the cell (or reaches ``t_limit``)."""
    height, width = disp.shape[1], disp.shape[2]
    rx, leave_x = _region_along(px, dx, inv_dx, t, width)
    ry, leave_y = _region_along(py, dy, inv_dy, t, height)
    leave = min(leave_x, leave_y, t_limit)
    if not leave > t:
        return True, t
    h0, h1, h2 = _height_along(disp, b, px, py, dx, dy, rx, ry, t)
    # sigma (d - h) - margin = qa s^2 + qb s + qc
    qc = sigma * (ez + t * dz - h0) - _MARGIN
    if qc <= 0.0:
        return True, t
    qb = sigma * (dz - h1)
    qa = -sigma * h2
    root = np.inf
    if qa == 0.0:
        if qb < 0.0:
            root = -qc / qb
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc >= 0.0:
            # the two roots without cancellation; qc > 0, so their product is qc / qa
            half = -0.5 * (qb + math.copysign(math.sqrt(disc), qb))
            if half != 0.0:
                first, second = half / qa, qc / half
                if first > 0.0:
                    root = first
                if second > 0.0 and second < root:
                    root = second
    # a hair short of the root: the proven stretch may only shrink
    if root * (1.0 + 1e-10) <= leave - t:
        return True, t + root * (1.0 - 1e-10)
    return False, leave


@njit_inline
def _leave_block(i, p, dp, inv_dp, size, count):
    """The ``t`` at which the ray leaves block ``i`` (of ``count`` of ``size`` cells; the
    first and last reach out to infinity) along one axis."""
    if dp > 0.0:
        return np.inf if i == count - 1 else ((i + 1) * size - p) * inv_dp
    if dp < 0.0:
        return np.inf if i == 0 else (i * size - p) * inv_dp
    return np.inf


@njit_inline
def _proven_until(disp, low, high, level_nx, level_ny, offset, b, px, py, ez, dx, dy, dz,
                  inv_dx, inv_dy, sigma, t, t_limit, level):
    """The largest ``t' <= t_limit`` such that ``sigma (d - h) > _MARGIN`` on ``[t, t']``
    (``t`` itself if none is proven), and the pyramid level the walk ended on (the next
    walk of the ray starts there).

    Along a level the walk steps from block to block (a DDA: the next block is the
    neighbour across the boundary the ray left by, its exit a multiply-add away), so a step
    does not wait on locating the ray again; it locates it (``_block_along``) only where it
    changes level downwards or leaves a cell."""
    top = level_nx.shape[0] - 1
    size, inv_size = float(1 << level), _INV_SIZE[index(level)]
    nx, ny = level_nx[index(level)], level_ny[index(level)]
    i, leave_x = _block_along(px, dx, inv_dx, t, size, inv_size, nx)
    j, leave_y = _block_along(py, dy, inv_dy, t, size, inv_size, ny)
    while t < t_limit:
        leave = min(leave_x, leave_y, t_limit)
        if not leave > t:
            return t, level
        at = offset[index(level)] + j * nx + i
        d_start, d_end = ez + t * dz, ez + leave * dz
        if sigma > 0.0:
            clear = min(d_start, d_end) - high[b, index(at)] > _MARGIN
        else:
            clear = low[b, index(at)] - max(d_start, d_end) > _MARGIN
        if clear:
            t = leave
            if not t < t_limit:
                break
            # Climb only where the ray crossed a boundary of the parent block: inside the
            # same parent the walk would test the block it just split again.
            climb = False
            step_x, step_y = leave_x <= leave_y, leave_y <= leave_x
            if step_x:
                climb |= (i + 1 if dx > 0.0 else i) & 1 == 0
                i += 1 if dx > 0.0 else -1
            if step_y:
                climb |= (j + 1 if dy > 0.0 else j) & 1 == 0
                j += 1 if dy > 0.0 else -1
            if climb and level < top:
                level += 1
                size, inv_size = size * 2.0, inv_size * 0.5
                nx, ny = level_nx[index(level)], level_ny[index(level)]
                i, j = i >> 1, j >> 1
                leave_x = _leave_block(i, px, dx, inv_dx, size, nx)
                leave_y = _leave_block(j, py, dy, inv_dy, size, ny)
            else:
                if step_x:
                    leave_x = _leave_block(i, px, dx, inv_dx, size, nx)
                if step_y:
                    leave_y = _leave_block(j, py, dy, inv_dy, size, ny)
            continue
        if level > 0:
            level -= 1
        else:
            near, t_next = _cell_first_near(disp, b, px, py, ez, dx, dy, dz, inv_dx, inv_dy,
                                            sigma, t, t_limit)
            if near:
                return max(t, t_next), 0
            t = t_next
            level = min(1, top)
        size, inv_size = float(1 << level), _INV_SIZE[index(level)]
        nx, ny = level_nx[index(level)], level_ny[index(level)]
        i, leave_x = _block_along(px, dx, inv_dx, t, size, inv_size, nx)
        j, leave_y = _block_along(py, dy, inv_dy, t, size, inv_size, ny)
    return t_limit, level


@njit_inline
def _last_sample_by(t0, span, fractions, k, t_until):
    """The last sample index ``>= k`` whose ``t`` (computed as the march computes it) is
    ``<= t_until``."""
    steps = fractions.shape[0] - 1
    if not span > 0.0:
        return k
    guess = min(max(int((t_until - t0) / span * steps), k), steps)
    while guess < steps and t0 + span * fractions[guess + 1] <= t_until:
        guess += 1
    while guess > k and t0 + span * fractions[guess] > t_until:
        guess -= 1
    return guess


@njit_inline
def _bisect(disp, b, ex, ey, ez, dx, dy, dz, sign, low_t, high_t, refinements):
    """The reference's refinement: ``refinements`` bisections of ``[low_t, high_t]`` (gap
    above zero at ``low_t``, not at ``high_t``); the upper end."""
    for _ in range(refinements):
        mid = 0.5 * (low_t + high_t)
        if sign * (ez + mid * dz - _height(disp, b, ex + mid * dx, ey + mid * dy)) <= 0.0:
            high_t = mid
        else:
            low_t = mid
    return high_t


@njit_inline
def _roots_in_piece(disp, b, px, py, ez, dx, dy, dz, rx, ry, sign, start, end):
    """The roots of the gap in ``[start, end]``, a stretch of the ray inside one cell
    (interpolation region ``(rx, ry)``, the one it is in just after ``start``): ``(count,
    t_root, |slope|)``, the last two of the last root counted.  ``count`` is 2 for a double
    root (a tangent: no sign change, but not a crossing the caller can place alone)."""
    h0, h1, h2 = _height_along(disp, b, px, py, dx, dy, rx, ry, start)
    # gap = ga s^2 + gb s + gc, s = t - start
    gc = sign * (ez + start * dz - h0)
    gb = sign * (dz - h1)
    ga = -sign * h2
    span = end - start
    # a root a hair outside the stretch may be the rounding of one at its end: counted, so
    # that one at a cell boundary counts in both cells and the caller bisects instead
    slack = 1e-9 * span
    count, t_root, slope = 0, start, 0.0
    if ga == 0.0:
        if gb != 0.0:
            root = -gc / gb
            if root >= -slack and root <= span + slack:
                count, t_root, slope = 1, start + root, abs(gb)
        elif gc == 0.0:
            count = 2  # the gap is 0 all along: no single crossing
    else:
        disc = gb * gb - 4.0 * ga * gc
        if disc == 0.0:
            root = -gb / (2.0 * ga)
            if root >= -slack and root <= span + slack:
                count = 2
        elif disc > 0.0:
            # the two roots without cancellation
            half = -0.5 * (gb + math.copysign(math.sqrt(disc), gb))
            for root in (half / ga, gc / half):
                if root >= -slack and root <= span + slack:
                    count += 1
                    t_root, slope = start + root, abs(gb + 2.0 * ga * root)
    return count, t_root, slope


@njit_inline
def _crossing_root(disp, b, ex, ey, ez, dx, dy, dz, inv_dx, inv_dy, sign, low_t, high_t,
                   refinements):
    """Where the gap crosses zero between ``low_t`` (above zero) and ``high_t`` (not).

    The interval is cut where the ray crosses cell boundaries (the gap is a quadratic in
    each piece); where the pieces hold exactly one root between them, that root is the
    limit the reference's bisection converges to, and it is returned, solved exactly (the
    bisection's ``refinements``-th step lies up to ``(high_t - low_t) 2^-refinements``
    past it, on the far side).  Where they hold several (a feature thinner than the
    sample step), or a near-tangent one, the bisection picks among them by its midpoints:
    the interval is bisected as the reference does."""
    px, py = ex - 0.5, ey - 0.5
    height, width = disp.shape[1], disp.shape[2]
    total, t_root, slope = 0, low_t, 0.0
    start = low_t
    for _ in range(4):  # a sample step crosses a cell boundary or two; more: bisect
        rx, leave_x = _region_along(px, dx, inv_dx, start, width)
        ry, leave_y = _region_along(py, dy, inv_dy, start, height)
        end = min(leave_x, leave_y, high_t)
        if not end > start:
            break
        count, t_piece, slope_piece = _roots_in_piece(disp, b, px, py, ez, dx, dy, dz, rx,
                                                      ry, sign, start, end)
        if count:
            total += count
            t_root, slope = t_piece, slope_piece
        start = end
        if not start < high_t:
            break
    if start < high_t or total != 1 or not slope > 1e-9:
        return _bisect(disp, b, ex, ey, ez, dx, dy, dz, sign, low_t, high_t, refinements)
    return min(max(t_root, low_t), high_t)


# The level whose blocks' boxes block_entries tests each ray against: 4 x 4 cells
# (coarser boxes are entered earlier, finer ones cost more pairs of box and pixel).
_ENTRY_LEVEL = 2
# How far (in pixels) outside a box's projected bounding box a pixel's ray may still meet
# the box: the march's rays are the pixels' exact rays rounded to the texture's dtype (a
# float32 direction is off by 2^-24 of itself: a few 1e-5 pixel at 256 pixels, 1e-3 at
# 16384, more through a strongly skewed frame), while the boxes are projected in float64.
# A quarter pixel costs no more than a twentieth (measured); a whole one on each side
# tested twice the pairs of box and pixel.
_PIXEL_SLACK = 0.25


@njit_inline
def _block_extent(i, count, size, extent):
    """Block ``i`` of ``count`` along an axis: its cells ``i size .. (i + 1) size`` between
    texel centres (``+ 0.5``), the first from 0 and the last to the border ``extent``."""
    lo = 0.0 if i == 0 else i * size + 0.5
    hi = float(extent) if i == count - 1 else (i + 1) * size + 0.5
    return lo, hi


@njit_inline
def _extent_products(m, column, count, size, extent, eye, out):
    """``out[comp, 2 i + side] = m[comp, column] (bound - eye)`` for the low (``side`` 0)
    and high bound of each of the ``count`` blocks along one axis (:func:`_block_extent`):
    the corners' terms of that axis in :func:`_block_entries`' projections."""
    for i in range(count):
        lo, hi = _block_extent(i, count, size, extent)
        for side in range(2):
            q = (hi if side else lo) - eye
            for comp in range(3):
                out[comp, 2 * i + side] = m[comp, column] * q


@njit
def _block_entries(low, high, level_nx, level_ny, offset, level, eye, delta, t_exit, live,
                   inverse, width, height, view_w, row_begin, row_end, inv, first, t_start):
    """For every ray ``n`` of every view on the pixel rows ``row_begin:row_end``,
    ``t_start[b, n]``: a ``t`` before which the ray
    is clear of the height range of every block of ``level`` it passes over (by more than
    ``_MARGIN``), or ``-inf`` where that is not proven (the view's boxes not all in front of
    the camera).

    The blocks' boxes (their cells' ``u, v`` extent, the first and last reaching out to the
    quad's border, times their ``[low, high]`` widened by ``2 _MARGIN``) are rasterised:
    each box's eight corners are projected (``inverse`` ``(B, 3, 3)`` takes a frame vector
    to ``t (x, y, 1)``), and every ray whose pixel lies in the projection's bounding box
    (widened by ``_PIXEL_SLACK``: the rays are rounded) is clipped to the box; the earliest
    entry over the boxes is ``t_start``, a hair early.  A ray outside every box cannot change
    sides of the surface (it would cross a box to do so: the surface is continuous across
    blocks, and a block's box holds all its heights), so a ray on the viewer's side at its
    first sample stays there until ``t_start``: the walk starts there.

    ``inv`` ``(3, N)`` and ``first`` ``(N,)`` are scratch (their rows of the band only are
    written, so bands of rows can run on threads of their own).
    """
    batch = delta.shape[0]
    ray_begin, ray_end = row_begin * view_w, row_end * view_w
    nx, ny, at = level_nx[level], level_ny[level], offset[level]
    size = 1 << level
    slack = 2.0 * _MARGIN
    bt_shared = low.shape[0] == 1
    pu = np.empty((3, 2 * nx))
    pv = np.empty((3, 2 * ny))
    # a row of blocks' boxes: their pixel bounds, whether all corners are in front, d range
    boxes, fronts, box_d = np.empty((4, nx)), np.empty(nx, dtype=np.bool_), np.empty((2, nx))
    # per ray: 1 / delta (a huge finite stand-in where 0, so that no NaN arises: a ray
    # parallel to a slab is then inside it everywhere or nowhere, or, with its eye on the
    # slab's face, inside from t = 0, which only makes its start earlier), and an infinite
    # stand-in for rays that are not live
    # One-dimensional rows and unsigned indices (engines._numba.index): with a signed index
    # into two-dimensional arrays the compiler vectorised the per-ray loops with gathers and
    # scatters (an index that may be negative wraps) and left the pixel loop scalar; the
    # function took 1.6x its time so.
    inv_u, inv_v, inv_d = inv[0], inv[1], inv[2]
    for b in range(batch):
        bt = 0 if bt_shared else b
        for axis in range(3):
            d_row, inv_row = delta[b, axis], inv[axis]
            for n in range(ray_begin, ray_end):
                k = index(n)
                da = np.float64(d_row[k])
                inv_row[k] = 1.0 / da if da != 0.0 else 1e300
        exit_row, live_row = t_exit[b], live[b]
        for n in range(ray_begin, ray_end):
            k = index(n)
            first[k] = exit_row[k] if live_row[k] else np.inf
        ex, ey, ez = np.float64(eye[b, 0]), np.float64(eye[b, 1]), np.float64(eye[b, 2])
        m = inverse[b]
        in_front = True
        _extent_products(m, 0, nx, size, width, ex, pu)
        _extent_products(m, 1, ny, size, height, ey, pv)
        for j in range(ny):
            # the block rows' v extent: cells j size .. (j + 1) size between texel centres
            # (v = cell + 0.5), the first and last to the border
            v_lo, v_hi = _block_extent(j, ny, size, height)
            # the row's boxes projected first, block after block in a loop without a branch
            # (the compiler vectorises it across the blocks; with the pixels' loops in the
            # same loop it ran one corner at a time)
            for i in range(nx):
                d_lo = low[bt, at + j * nx + i] - slack
                d_hi = high[bt, at + j * nx + i] + slack
                x_min, x_max, y_min, y_max = np.inf, -np.inf, np.inf, -np.inf
                row_front = True
                # the corners' products: u's and v's per column and row of blocks, d's
                # here (each coordinate of a corner the same sum in the same order)
                qd_lo, qd_hi = d_lo - ez, d_hi - ez
                for corner in range(8):
                    cu = 2 * i + (corner & 1)
                    cv = 2 * j + ((corner >> 1) & 1)
                    qd = qd_hi if corner & 4 else qd_lo
                    hx = pu[0, cu] + pv[0, cv] + m[0, 2] * qd
                    hy = pu[1, cu] + pv[1, cv] + m[1, 2] * qd
                    hz = pu[2, cu] + pv[2, cv] + m[2, 2] * qd
                    front_ok = hz > 1e-9
                    row_front = row_front & front_ok
                    px, py = hx / hz, hy / hz
                    x_min = min(x_min, px) if front_ok else x_min
                    x_max = max(x_max, px) if front_ok else x_max
                    y_min = min(y_min, py) if front_ok else y_min
                    y_max = max(y_max, py) if front_ok else y_max
                boxes[0, i], boxes[1, i], boxes[2, i], boxes[3, i] = x_min, x_max, y_min, y_max
                fronts[i] = row_front
                box_d[0, i], box_d[1, i] = d_lo, d_hi
            for i in range(nx):
                in_front = in_front & fronts[i]
            if not in_front:
                break
            for i in range(nx):
                u_lo, u_hi = _block_extent(i, nx, size, width)
                x_min, x_max, y_min, y_max = boxes[0, i], boxes[1, i], boxes[2, i], boxes[3, i]
                d_lo, d_hi = box_d[0, i], box_d[1, i]
                # the pixels (centres at integers) inside the bounding box, widened by
                # _PIXEL_SLACK for the rays' rounding
                c0 = max(int(math.ceil(x_min - _PIXEL_SLACK)), 0)
                c1 = min(int(math.floor(x_max + _PIXEL_SLACK)), view_w - 1)
                r0 = max(int(math.ceil(y_min - _PIXEL_SLACK)), row_begin)
                r1 = min(int(math.floor(y_max + _PIXEL_SLACK)), row_end - 1)
                a_u, b_u = u_lo - ex, u_hi - ex
                a_v, b_v = v_lo - ey, v_hi - ey
                a_d, b_d = d_lo - ez, d_hi - ez
                for r in range(r0, r1 + 1):
                    # the slab clip of each ray, without a branch (the loop vectorises)
                    for n in range(r * view_w + c0, r * view_w + c1 + 1):
                        k = index(n)
                        iu, iv, id_ = inv_u[k], inv_v[k], inv_d[k]
                        tu0, tu1 = a_u * iu, b_u * iu
                        tv0, tv1 = a_v * iv, b_v * iv
                        td0, td1 = a_d * id_, b_d * id_
                        enter = max(max(min(tu0, tu1), min(tv0, tv1)), min(td0, td1))
                        leave = min(min(max(tu0, tu1), max(tv0, tv1)), max(td0, td1))
                        first[k] = min(first[k], enter if enter <= leave else np.inf)
        if not in_front:
            for n in range(ray_begin, ray_end):
                t_start[b, n] = -np.inf
            continue
        start_row = t_start[b]
        for n in range(ray_begin, ray_end):
            start_row[n] = first[n] - (1e-9 * abs(first[n]) + 1e-12)


# --- the first cells after the block entries, many rays at once ----------------------------
#
# Counted on the benchmark view, 42 % of the rays that enter a block's box come near the
# surface in the cell they enter it in, 87 % within two cells, 95 % within three; the walk
# found that cell ray by ray, each step a chain of dependent, mispredicted branches.  For a
# chunk of rays at once, the cells after the entry are instead tested in loops without a
# branch, which the compiler vectorises (the loads of the cells' corner texels go in a loop
# of their own: with them in the same loop it was not vectorised): the same proof as the
# walk's at its finest level (:func:`_cell_first_near`, the exact quadratic of the cell),
# written with selects.  A ray that comes near in one of those cells needs no walk before
# its first sample; one that does not starts its walk where they end.

_ENTRY_CHUNK = 256  # rays whose first cells are tested together (128 took 1.05x, 512 the same)
_ENTRY_CELLS = 3  # cells tested after each entry (2 took 1.04-1.05x the render, 4 the same)


@njit_inline
def _cells_at(plane, px, py, dxs, dys, ts, limits, count, leaves, corners, weights, texels):
    """For rays ``k < count`` (packed: ``dxs``, ``dys``, ``ts``), the cell each is in just
    after ``ts[k]`` (:func:`_region_along`, without a branch), where it leaves it (capped at
    ``limits[k]``, into ``leaves``), its corner texels (``corners``: the indices; the loads,
    in a loop of their own, into ``texels``: ``c00, c10, c01, c11``) and the bilinear
    weights along the ray (``weights``: :func:`_corners_along`'s ``ax, bx, ay, by``)."""
    height, width = float(plane.shape[0]), float(plane.shape[1])
    for k in range(count):
        dx, dy, t = dxs[k], dys[k], ts[k]
        rx, leave_x = _region_along(px, dx, 1.0 / dx, t, width)
        ry, leave_y = _region_along(py, dy, 1.0 / dy, t, height)
        leaves[k] = min(leave_x, leave_y, limits[k])
        xa, xb, ax, bx = _corners_along(rx, px, dx, t, width)
        ya, yb, ay, by = _corners_along(ry, py, dy, t, height)
        corners[0, k], corners[1, k] = index(xa), index(xb)
        corners[2, k], corners[3, k] = index(ya), index(yb)
        weights[0, k], weights[1, k], weights[2, k], weights[3, k] = ax, bx, ay, by
    for k in range(count):
        ua, ub, va, vb = corners[0, k], corners[1, k], corners[2, k], corners[3, k]
        texels[0, k], texels[1, k] = plane[va, ua], plane[va, ub]
        texels[2, k], texels[3, k] = plane[vb, ua], plane[vb, ub]


@njit_inline
def _along_at(weights, texels, k):
    """:func:`_height_along`'s quadratic ``(h0, h1, h2)`` of packed ray ``k`` from
    :func:`_cells_at`'s weights and texels."""
    ax, bx, ay, by = weights[0, k], weights[1, k], weights[2, k], weights[3, k]
    c00, c10, c01, c11 = texels[0, k], texels[1, k], texels[2, k], texels[3, k]
    p_, q_, r_ = c10 - c00, c01 - c00, c00 - c10 - c01 + c11
    return (c00 + p_ * ax + q_ * ay + r_ * ax * ay,
            p_ * bx + q_ * by + r_ * (ax * by + ay * bx),
            r_ * bx * by)


@njit_inline
def _entry_cells(disp, bt, px, py, ez, sign, delta, t_enter, t_exit, live, t_start, b,
                 f_first, f_last, begin, end, cells, rays, state, corners, weights, texels,
                 nears, proven_t, proven_near):
    """For rays ``begin .. end - 1`` of view ``b`` (at most ``_ENTRY_CHUNK``), the first
    ``cells`` cells after each live ray's block entry ``t = max(t_first, t_start)``:
    ``proven_t[n - begin]``, ``proven_near[n - begin]`` as :func:`_cell_first_near` gives
    them cell after cell (``sigma = sign``: the proof holds for a ray whose first sample is
    on the viewer's side): ``True`` and the first ``t`` where the gap comes within
    ``_MARGIN`` of zero in one of them, or ``False`` and where the last one ends (the gap
    above ``_MARGIN`` up to it).  A ray without an entry gets ``(t, False)``.

    Scratch: ``rays`` ``(_ENTRY_CHUNK,)`` int64, ``state`` ``(7, _ENTRY_CHUNK)``,
    ``corners`` ``(4, _ENTRY_CHUNK)`` uint64, ``weights`` and ``texels`` ``(4,
    _ENTRY_CHUNK)``, ``nears`` ``(_ENTRY_CHUNK,)`` bool."""
    plane = disp[bt]
    dxs, dys, dzs, ts, t_lasts, leaves, found_t = (state[0], state[1], state[2], state[3],
                                                   state[4], state[5], state[6])
    # the rays with an entry, packed
    count = 0
    for n in range(begin, end):
        t0, t1 = np.float64(t_enter[b, n]), np.float64(t_exit[b, n])
        span = t1 - t0
        t_first = t0 + span * f_first
        t = max(t_first, t_start[b, n])
        proven_t[n - begin] = t
        proven_near[n - begin] = False
        if not (live[b, n] and t > t_first and t < np.inf):
            continue  # (rays without an entry come in runs: a branch predicted well)
        rays[count] = n
        dxs[count] = np.float64(delta[b, 0, n])
        dys[count] = np.float64(delta[b, 1, n])
        dzs[count] = np.float64(delta[b, 2, n])
        ts[count] = t
        t_lasts[count] = t0 + span * f_last
        count += 1
    for _ in range(cells):
        if count == 0:
            break
        _cells_at(plane, px, py, dxs, dys, ts, t_lasts, count, leaves, corners, weights,
                  texels)
        # _height_along's quadratic and _cell_first_near's root, with selects
        for k in range(count):
            t, leave = ts[k], leaves[k]
            h0, h1, h2 = _along_at(weights, texels, k)
            dz = dzs[k]
            qc = sign * (ez + t * dz - h0) - _MARGIN
            qb = sign * (dz - h1)
            qa = -sign * h2
            linear = -qc / qb
            disc = qb * qb - 4.0 * qa * qc
            half = -0.5 * (qb + math.copysign(math.sqrt(max(disc, 0.0)), qb))
            first, second = half / qa, qc / half
            quadratic = min(first if first > 0.0 else np.inf,
                            second if second > 0.0 else np.inf)
            quadratic = quadratic if (disc >= 0.0 and half != 0.0) else np.inf
            root = (linear if qb < 0.0 else np.inf) if qa == 0.0 else quadratic
            at_once = (not leave > t) | (qc <= 0.0)
            near = at_once | (root * (1.0 + 1e-10) <= leave - t)
            nears[k] = near
            found_t[k] = t if at_once else max(t, t + root * (1.0 - 1e-10))
            ts[k] = leave
        # the rays that came near are done; the others go on from the cell's end
        kept = 0
        for k in range(count):
            n = rays[k]
            near = nears[k]
            proven_t[n - begin] = found_t[k] if near else ts[k]
            proven_near[n - begin] = near
            rays[kept] = n
            dxs[kept], dys[kept], dzs[kept] = dxs[k], dys[k], dzs[k]
            ts[kept], t_lasts[kept] = ts[k], t_lasts[k]
            kept += 0 if near else 1
        count = kept


# --- the crossings' roots, many rays at once ------------------------------------------------
#
# Where the march finds its crossing (a sample pair), :func:`_crossing_root` solves the gap's
# quadratic in each cell the pair's step crosses: for one ray at a time, a chain of
# dependent divisions, square roots and branches.  Without a mask (where a crossing is
# always the ray's hit) the march instead notes the pair and goes on to the next ray; the
# chunk's pairs are then solved together, piece by piece, in loops without a branch as the
# first cells are (:func:`_crossing_roots`), and a pair the pieces do not settle (several
# roots, a near-tangent one, more pieces than four) is bisected as before.


@njit_inline
def _crossing_roots(disp, bt, ex, ey, ez, sign, refinements, count, pairs, work, corners,
                    weights, texels, totals, active, going_on):
    """:func:`_crossing_root` of ``count`` sample pairs at once: pair ``k`` is the ray
    ``p + t delta`` with ``pairs[0:3, k]`` its ``delta`` and ``pairs[3, k], pairs[4, k]``
    the pair's ``t`` (``low_t``, ``high_t``); the crossing's ``t`` is written to
    ``pairs[5, k]``.  The same operations as there, in the same order, so the same bits.

    The pairs still being cut into pieces are packed at the front of ``work`` (rows: the
    ray's ``delta``, ``high_t``, the next piece's ``start``, the root and slope so far, the
    piece's end) and ``totals`` (the roots counted so far), so that the loops read them in
    order and vectorise; ``active`` holds each packed pair's own index.  Each pair's state
    is written back to ``pairs`` (rows 6-9: ``start``, root, slope, the roots counted) as
    it leaves.  Scratch: ``pairs`` ``(10,
    _ENTRY_CHUNK)``, ``work`` ``(8, _ENTRY_CHUNK)``, ``totals`` and ``active`` int64 and
    ``going_on`` bool ``(_ENTRY_CHUNK,)``, the rest as :func:`_entry_cells`'."""
    plane = disp[bt]
    px, py = ex - 0.5, ey - 0.5
    dxs, dys, dzs, highs, starts, roots, slopes, ends = (work[0], work[1], work[2], work[3],
                                                         work[4], work[5], work[6], work[7])
    for k in range(count):
        dxs[k], dys[k], dzs[k], highs[k] = pairs[0, k], pairs[1, k], pairs[2, k], pairs[4, k]
        starts[k], roots[k], slopes[k], totals[k] = pairs[3, k], pairs[3, k], 0.0, 0
        active[k] = k
    remaining = count
    for _ in range(4):  # a sample step crosses a cell boundary or two; more: bisect
        if remaining == 0:
            break
        _cells_at(plane, px, py, dxs, dys, starts, highs, remaining, ends, corners, weights,
                  texels)
        # _height_along's quadratic and _roots_in_piece, with selects
        for j in range(remaining):
            start, end, high_t, dz = starts[j], ends[j], highs[j], dzs[j]
            h0, h1, h2 = _along_at(weights, texels, j)
            gc = sign * (ez + start * dz - h0)
            gb = sign * (dz - h1)
            ga = -sign * h2
            span = end - start
            slack = 1e-9 * span
            # ga == 0: the linear root (or, with gb and gc 0 too, the gap 0 all along)
            linear = -gc / gb
            linear_in = (gb != 0.0) & (linear >= -slack) & (linear <= span + slack)
            linear_count = 1 if linear_in else (2 if (gb == 0.0 and gc == 0.0) else 0)
            # otherwise a double root, or two
            disc = gb * gb - 4.0 * ga * gc
            double = -gb / (2.0 * ga)
            half = -0.5 * (gb + math.copysign(math.sqrt(max(disc, 0.0)), gb))
            first, second = half / ga, gc / half
            first_in = (disc > 0.0) & (first >= -slack) & (first <= span + slack)
            second_in = (disc > 0.0) & (second >= -slack) & (second <= span + slack)
            double_in = (disc == 0.0) & (double >= -slack) & (double <= span + slack)
            quad_count = 2 if double_in else (1 if first_in else 0) + (1 if second_in else 0)
            last = second if second_in else first  # the last root counted
            linear_case = ga == 0.0
            piece_count = linear_count if linear_case else quad_count
            # a piece that counts roots hands its last one on, at start (slope 0) where that
            # is a double root or the gap is 0 all along (counted 2: bisected)
            placed = linear_in if linear_case else (first_in | second_in)
            t_piece = start + (linear if linear_case else last)
            slope_piece = abs(gb) if linear_case else abs(gb + 2.0 * ga * last)
            going = end > start
            counted = going & (piece_count > 0)
            totals[j] += piece_count if going else 0
            roots[j] = (t_piece if placed else start) if counted else roots[j]
            slopes[j] = (slope_piece if placed else 0.0) if counted else slopes[j]
            starts[j] = end if going else start
            # on to the next piece, unless this one did not start (bisected) or was the last
            going_on[j] = going and end < high_t
        # the pairs that are done leave their state; the others are packed
        kept = 0
        for j in range(remaining):
            k = active[j]
            pairs[6, k], pairs[7, k], pairs[8, k] = starts[j], roots[j], slopes[j]
            pairs[9, k] = float(totals[j])
            active[kept] = k
            dxs[kept], dys[kept], dzs[kept], highs[kept] = dxs[j], dys[j], dzs[j], highs[j]
            starts[kept], roots[kept], slopes[kept] = starts[j], roots[j], slopes[j]
            totals[kept] = totals[j]
            kept += 1 if going_on[j] else 0
        remaining = kept
    for k in range(count):
        low_t, high_t = pairs[3, k], pairs[4, k]
        start, root, slope, total = pairs[6, k], pairs[7, k], pairs[8, k], pairs[9, k]
        if start < high_t or total != 1.0 or not slope > 1e-9:
            pairs[5, k] = _bisect(disp, bt, ex, ey, ez, pairs[0, k], pairs[1, k], pairs[2, k],
                                  sign, low_t, high_t, refinements)
        else:
            pairs[5, k] = min(max(root, low_t), high_t)


@njit_inline
def _first_samples(disp, bt, ex, ey, ez, sign, delta, t_enter, t_exit, b, fractions, top,
                   begin, end, proven_t, proven_near, rays, samples, corners, texels,
                   handled, pairs, waiting, pending):
    """After :func:`_entry_cells`, without a mask: the march's next steps for the chunk's
    rays that came near in their first cells, many at once.  For each such ray whose first
    sample is on the viewer's side (clear of the whole height range, ``top``: the range's
    bound on the viewer's side; or, below it, with the gap there above 0 as the march
    computes it: a ray that enters the box through a side, 3844 of the 39377 live rays of
    the benchmark view, which the march had taken one at a time) and before the proven
    ``t``, as the march takes them:
    the last sample at or before that ``t`` (:func:`_last_sample_by`), the sample after it
    and the gap there (:func:`_height`'s arithmetic, the texel loads in a loop of their
    own).  A crossing between the two is noted for :func:`_crossing_roots` (``pairs``,
    ``waiting``; returns the pending pairs' new count), and a ray whose proven stretch
    passes its last sample hits nothing: both are ``handled`` (the march skips them).  Any
    other ray is left to the march, from its start.

    Scratch: ``rays`` ``(_ENTRY_CHUNK,)`` int64, ``samples`` ``(8, _ENTRY_CHUNK)``, the
    rest as :func:`_entry_cells`'."""
    height, width = disp.shape[1], disp.shape[2]
    plane = disp[bt]
    steps = fractions.shape[0] - 1
    dxs, dys, dzs, t_prevs, t_ks, xs, ys, gaps = (samples[0], samples[1], samples[2],
                                                  samples[3], samples[4], samples[5],
                                                  samples[6], samples[7])
    count = 0
    for n in range(begin, end):
        handled[n - begin] = False
        if not proven_near[n - begin]:
            continue
        t0, t1 = np.float64(t_enter[b, n]), np.float64(t_exit[b, n])
        span = t1 - t0
        t_first = t0 + span * fractions[0]
        dz = np.float64(delta[b, 2, n])
        t_safe = proven_t[n - begin]
        if not t_safe > t_first:
            continue
        dx, dy = np.float64(delta[b, 0, n]), np.float64(delta[b, 1, n])
        d_first = ez + t_first * dz
        if not sign * (d_first - top) > _MARGIN:
            # below the top of the height range (a ray that enters the box through a side):
            # the gap at its first sample as the march computes it; only its sign is read,
            # and the march goes on from the entry only where it is above 0 (on the viewer's
            # side)
            gap_first = sign * (d_first - _height(disp, bt, ex + t_first * dx,
                                                  ey + t_first * dy))
            if not gap_first > 0.0:
                continue
        skip_to = _last_sample_by(t0, span, fractions, 0, t_safe)
        if skip_to >= steps:
            handled[n - begin] = True  # proven clear to its last sample: no hit
            continue
        t_k = t0 + span * fractions[skip_to + 1]
        rays[count] = n
        dxs[count], dys[count], dzs[count] = dx, dy, dz
        t_prevs[count], t_ks[count] = t0 + span * fractions[skip_to], t_k
        xs[count], ys[count] = ex + t_k * dx, ey + t_k * dy
        count += 1
    # _height at the samples: the texels and weights, the loads, the bilinear value
    for k in range(count):
        x = min(max(xs[k] - 0.5, 0.0), width - 1.0)
        y = min(max(ys[k] - 0.5, 0.0), height - 1.0)
        x0, y0 = math.floor(x), math.floor(y)
        corners[0, k], corners[1, k] = index(x0), index(min(x0 + 1.0, width - 1.0))
        corners[2, k], corners[3, k] = index(y0), index(min(y0 + 1.0, height - 1.0))
        xs[k], ys[k] = x - x0, y - y0
    for k in range(count):
        x0, x1, y0, y1 = corners[0, k], corners[1, k], corners[2, k], corners[3, k]
        texels[0, k], texels[1, k] = plane[y0, x0], plane[y0, x1]
        texels[2, k], texels[3, k] = plane[y1, x0], plane[y1, x1]
    for k in range(count):
        wx, wy = xs[k], ys[k]
        upper = texels[0, k] * (1.0 - wx) + texels[1, k] * wx
        lower = texels[2, k] * (1.0 - wx) + texels[3, k] * wx
        gaps[k] = sign * (ez + t_ks[k] * dzs[k] - (upper * (1.0 - wy) + lower * wy))
    for k in range(count):
        if gaps[k] <= 0.0:  # a crossing: the gap above 0 at the sample before
            n = rays[k]
            pairs[0, pending], pairs[1, pending], pairs[2, pending] = dxs[k], dys[k], dzs[k]
            pairs[3, pending], pairs[4, pending] = t_prevs[k], t_ks[k]
            waiting[pending] = n
            pending += 1
            handled[n - begin] = True
    return pending


@njit_inline
def _write_hit(disp, bt, ex, ey, dx, dy, high_t, b, n, coords, depth, disp_seen, mask):
    """Ray ``n`` of view ``b`` hits at ``t = high_t``: its outputs (the colour is fetched
    after the march, :func:`_fetch_hits`)."""
    hu, hv = ex + high_t * dx, ey + high_t * dy
    coords[b, 0, n] = hu
    coords[b, 1, n] = hv
    depth[b, n] = high_t
    disp_seen[b, n] = min(max(_height(disp, bt, hu, hv), 0.0), 1.0)
    mask[b, n] = True


@njit
def _march_rays(disp, valid, has_mask, eye, delta, t_enter, t_exit, live, fractions, sign,
                refinements, low, high, level_nx, level_ny, offset, skipping, t_start,
                first_ray, last_ray, coords, depth, disp_seen, mask):
    """Rays ``first_ray .. last_ray - 1`` of every view (``(B, ..., N)`` arrays): the
    reference's samples in its order, so the first crossing found is the reference's; with
    ``skipping``, the samples of stretches proven free of crossings are jumped over (the
    colour is fetched afterwards, :func:`_fetch_hits`).

    The rays go in chunks of ``_ENTRY_CHUNK``: with block entries (``t_start``), each
    chunk's first cells after them are tested first (:func:`_entry_cells`); without a mask,
    each chunk's crossings are solved together after its rays are marched
    (:func:`_crossing_roots`)."""
    batch = delta.shape[0]
    steps = fractions.shape[0] - 1
    top = level_nx.shape[0] - 1
    # the block entries' first cells, a chunk of rays at a time (_entry_cells), and scratch
    entries = skipping and t_start.shape[0] > 0
    rays = np.empty(_ENTRY_CHUNK, dtype=np.int64)
    state = np.empty((7, _ENTRY_CHUNK))
    corners = np.empty((4, _ENTRY_CHUNK), dtype=np.uint64)
    weights, texels = np.empty((4, _ENTRY_CHUNK)), np.empty((4, _ENTRY_CHUNK))
    nears = np.empty(_ENTRY_CHUNK, dtype=np.bool_)
    proven_t, proven_near = np.empty(_ENTRY_CHUNK), np.empty(_ENTRY_CHUNK, dtype=np.bool_)
    # without a mask a crossing is the ray's hit: its root is solved with the chunk's others
    # (_crossing_roots), the rays waiting in `waiting`
    deferred = skipping and not has_mask
    chunked = entries or deferred
    pairs, work = np.empty((10, _ENTRY_CHUNK)), np.empty((8, _ENTRY_CHUNK))
    waiting = np.empty(_ENTRY_CHUNK, dtype=np.int64)
    totals = np.empty(_ENTRY_CHUNK, dtype=np.int64)
    active = np.empty(_ENTRY_CHUNK, dtype=np.int64)
    going_on = np.empty(_ENTRY_CHUNK, dtype=np.bool_)
    # with both, the first samples after the first cells too (_first_samples)
    first_done = entries and deferred
    samples = np.empty((8, _ENTRY_CHUNK))
    handled = np.zeros(_ENTRY_CHUNK, dtype=np.bool_)
    for b in range(batch):
        # the view's texture: its displacement, mask and pyramid (one for every view where
        # the batch shares one texture)
        bt = b if disp.shape[0] > 1 else 0
        # the whole height range: the pyramid's top block
        top_low = low[bt, offset[top]] if skipping else 0.0
        top_high = high[bt, offset[top]] if skipping else 0.0
        ex, ey, ez = np.float64(eye[b, 0]), np.float64(eye[b, 1]), np.float64(eye[b, 2])
        px, py = ex - 0.5, ey - 0.5  # grid_sample's pixel coordinates of texel (0, 0)
        begin, pending = first_ray, 0
        for n in range(first_ray, last_ray + 1):
            if chunked and ((n - first_ray) % _ENTRY_CHUNK == 0 or n == last_ray):
                # the chunk's crossings, then the next chunk's first cells after the entries
                if pending:
                    _crossing_roots(disp, bt, ex, ey, ez, sign, refinements, pending, pairs,
                                    work, corners, weights, texels, totals, active, going_on)
                    for k in range(pending):
                        _write_hit(disp, bt, ex, ey, pairs[0, k], pairs[1, k], pairs[5, k],
                                   b, waiting[k], coords, depth, disp_seen, mask)
                    pending = 0
                begin = n
                if entries and n < last_ray:
                    _entry_cells(disp, bt, px, py, ez, sign, delta, t_enter, t_exit, live,
                                 t_start, b, fractions[0], fractions[steps], begin,
                                 min(begin + _ENTRY_CHUNK, last_ray), _ENTRY_CELLS, rays,
                                 state, corners, weights, texels, nears, proven_t,
                                 proven_near)
                    if deferred:
                        pending = _first_samples(
                            disp, bt, ex, ey, ez, sign, delta, t_enter, t_exit, b, fractions,
                            top_high if sign > 0.0 else top_low, begin,
                            min(begin + _ENTRY_CHUNK, last_ray), proven_t, proven_near, rays,
                            samples, corners, texels, handled, pairs, waiting, pending)
            if n == last_ray or not live[b, n] or (first_done and handled[n - begin]):
                continue
            dx = np.float64(delta[b, 0, n])
            dy = np.float64(delta[b, 1, n])
            dz = np.float64(delta[b, 2, n])
            t0, t1 = np.float64(t_enter[b, n]), np.float64(t_exit[b, n])
            span = t1 - t0
            t_last = t0 + span * fractions[steps]
            t_prev = t0 + span * fractions[0]
            u, v = ex + t_prev * dx, ey + t_prev * dy
            d_first = ez + t_prev * dz
            if skipping and (sign * (d_first - (top_high if sign > 0.0 else top_low))
                             > _MARGIN):
                gap_prev = 1.0  # clear of the whole height range: only its sign is read
            else:
                gap_prev = sign * (d_first - _height(disp, bt, u, v))
            exists_prev = (not has_mask) or _holds_surface(valid, bt, u, v)
            level = -1  # the walk's level, chosen at its first step (most rays never walk)
            k = 0
            # where the ray may first come near the surface (block_entries: before it, it
            # is clear of every block's height range), used while it is on the viewer's side
            t_clear = t_start[b, n] if t_start.shape[0] > 0 else -np.inf
            while k < steps:
                if skipping:
                    sigma = sign if gap_prev > 0.0 else -sign
                    t_from = max(t_prev, t_clear) if gap_prev > 0.0 else t_prev
                    t_clear = -np.inf  # (the first walk only)
                    walk = True
                    if t_from > t_prev:
                        # inside a block's box, its first cells tested (_entry_cells):
                        # near the surface in one of them, or the walk goes on after
                        # them, at the cells' level
                        level = 0
                        if proven_near[n - begin]:
                            t_safe, walk = proven_t[n - begin], False
                        else:
                            t_from = proven_t[n - begin]
                    if walk:
                        if level < 0:
                            # blocks a quarter to a half of the ray's run across the quad
                            # (coarser ones rarely clear, finer ones take more steps;
                            # measured)
                            run = abs(span) * max(abs(dx), abs(dy))
                            level = 0
                            while level < top and run >= 4.0 * (1 << level):
                                level += 1
                        # (1 / delta: inf where 0, unused there)
                        t_safe, level = _proven_until(
                            disp, low, high, level_nx, level_ny, offset, bt, px, py, ez,
                            dx, dy, dz, 1.0 / dx, 1.0 / dy, sigma, t_from, t_last, level)
                    if t_safe > t_prev:
                        skip_to = _last_sample_by(t0, span, fractions, k, t_safe)
                        if skip_to > k:
                            # every sample up to skip_to has gap_prev's sign: no crossing
                            k = skip_to
                            t_prev = t0 + span * fractions[k]
                            if has_mask:
                                exists_prev = _holds_surface(valid, bt, ex + t_prev * dx,
                                                             ey + t_prev * dy)
                            if k >= steps:
                                break
                k += 1
                t_k = t0 + span * fractions[k]
                u, v = ex + t_k * dx, ey + t_k * dy
                gap_k = sign * (ez + t_k * dz - _height(disp, bt, u, v))
                exists_k = (not has_mask) or _holds_surface(valid, bt, u, v)
                if gap_prev > 0.0 and gap_k <= 0.0 and (exists_prev or exists_k):
                    if deferred:
                        pairs[0, pending], pairs[1, pending], pairs[2, pending] = dx, dy, dz
                        pairs[3, pending], pairs[4, pending] = t_prev, t_k
                        waiting[pending] = n
                        pending += 1
                        break
                    if skipping:
                        high_t = _crossing_root(disp, bt, ex, ey, ez, dx, dy, dz, 1.0 / dx,
                                                1.0 / dy, sign, t_prev, t_k, refinements)
                    else:
                        high_t = _bisect(disp, bt, ex, ey, ez, dx, dy, dz, sign, t_prev, t_k,
                                         refinements)
                    if (not has_mask) or _holds_surface(valid, bt, ex + high_t * dx,
                                                        ey + high_t * dy):
                        _write_hit(disp, bt, ex, ey, dx, dy, high_t, b, n, coords, depth,
                                   disp_seen, mask)
                        break
                t_prev, gap_prev, exists_prev = t_k, gap_k, exists_k


@njit
def _fetch_hits(color, coords, mask, out_color, first_ray, last_ray, view_width):
    """The colour at the hits of rays ``first_ray .. last_ray - 1`` of every view, after
    their march, in pixel order: ``color`` ``(Bc, C, H, W)`` bilinearly at each hit's
    texel (the sampling grid's point: the texel centres, clamped;
    :func:`reliefops.engines.mesh_cpu._fetch_texel`) into ``out_color`` ``(B, C, 1, N)``
    (left as it is at a miss).  The texture's lines of the hits ``FETCH_AHEAD_ROWS`` rows
    of pixels ahead (``view_width`` rays a row; 0: unknown, no hint) are asked for at every
    ``FETCH_AHEAD_STEP``-th ray, as the mesh kernel's output pass does
    (``mesh_cpu.prefetch_rows_ahead``)."""
    height, width = color.shape[2], color.shape[3]
    ahead = FETCH_AHEAD_ROWS * view_width
    for b in range(coords.shape[0]):
        texture = color[b if color.shape[0] > 1 else 0]
        fetched = out_color[b]
        hit_u, hit_v, hit = coords[b, 0], coords[b, 1], mask[b]
        for n in range(first_ray, last_ray):
            # unsigned indices (engines._numba.index): no wrap-around test at each access
            k = index(n)
            if ahead > 0 and (n - first_ray) % FETCH_AHEAD_STEP == 0 and n + ahead < last_ray:
                m = index(n + ahead)
                if hit[m]:
                    prefetch_footprint(texture, min(max(hit_u[m] - 0.5, 0.0), width - 1.0),
                                       min(max(hit_v[m] - 0.5, 0.0), height - 1.0))
            if hit[k]:
                _fetch_texel(texture, min(max(hit_u[k] - 0.5, 0.0), width - 1.0),
                             min(max(hit_v[k] - 0.5, 0.0), height - 1.0), fetched, 0, k)


@njit
def _clip(eye, delta, bounds, tiny, huge, in_front, t_enter, t_exit, live):
    """:func:`reliefops.ops.raymarch.clip_to_box`, operation for operation in the arrays'
    dtype (``bounds`` ``(3, 2)``, ``tiny``, ``huge`` of it too), so float32 rounds as the
    torch reference does."""
    for b in range(delta.shape[0]):
        _clip_rays(eye, delta, bounds, tiny, huge, in_front, t_enter, t_exit, live, b, 0,
                   delta.shape[2])


@njit_inline
def _clip_rays(eye, delta, bounds, tiny, huge, in_front, t_enter, t_exit, live, b, begin,
               end):
    """:func:`_clip` of rays ``begin .. end - 1`` of view ``b`` (each ray's arithmetic is its
    own: a range gives the whole call's values).  Unsigned indices (``index``): from a
    range whose start is an argument the compiler cannot prove them non-negative, and the
    wrap of a negative index kept the loops scalar (12x their time)."""
    zero = tiny - tiny  # 0 in the dtype
    enter, leave = t_enter[b], t_exit[b]
    for n in range(begin, end):
        k = index(n)
        enter[k] = zero
        leave[k] = huge
    # One slab at a time over all the rays, without a branch (selects), so that the
    # compiler vectorises the divisions: a loop per ray over the slabs ran scalar.
    for axis in range(3):
        low, high = bounds[axis, 0], bounds[axis, 1]
        e = eye[b, axis]
        # parallel to the slab: all of it or none of it
        outside = huge if not (e >= low and e <= high) else -huge
        d_row = delta[b, axis]
        for n in range(begin, end):
            k = index(n)
            da = d_row[k]
            parallel = abs(da) <= tiny
            t0, t1 = (low - e) / da, (high - e) / da
            lo = outside if parallel else min(t0, t1)
            hi = huge if parallel else max(t0, t1)
            enter[k] = max(enter[k], lo)
            leave[k] = min(leave[k], hi)
    front = in_front[b]
    live_row = live[b]
    for n in range(begin, end):
        k = index(n)
        live_row[k] = (leave[k] > enter[k]) & front


def clip_to_box(eye: np.ndarray, delta: np.ndarray, size: tuple[int, int], slab_eps: float,
                in_front: np.ndarray):
    """:func:`reliefops.ops.raymarch.clip_to_box` compiled: ``(t_enter, t_exit, live)``,
    bit for bit the torch reference's in float32 and float64 (``eye`` ``(B, 3)``, ``delta``
    ``(B, 3, N)`` of one dtype, ``in_front`` ``(B,)``)."""
    dtype = delta.dtype
    height, width = size
    # torch turns each Python scalar of the reference into the tensors' dtype
    bounds = np.array([[0.0, width], [0.0, height], [-slab_eps, 1 + slab_eps]], dtype=dtype)
    batch, _, n_rays = delta.shape
    t_enter = np.empty((batch, n_rays), dtype=dtype)
    t_exit = np.empty((batch, n_rays), dtype=dtype)
    live = np.empty((batch, n_rays), dtype=np.bool_)
    _clip(np.ascontiguousarray(eye), np.ascontiguousarray(delta), bounds, dtype.type(1e-12),
          dtype.type(1e30), np.ascontiguousarray(in_front, dtype=np.bool_), t_enter, t_exit,
          live)
    return t_enter, t_exit, live


@njit
def _view_setup(origin, u_axis, v_axis, height_axis, R, t, K, width, height, texels, eye,
                matrix):
    """:func:`view_setup` into ``eye`` ``(B, 3)`` and ``matrix`` ``(B, 3, 3)`` (float64);
    ``texels`` ``(2,)`` ``(W, H)`` in the frame's dtype."""
    basis, inverse, rays = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    identity = np.eye(3)
    center, rhs, solution = np.empty(3), np.empty((3, 1)), np.empty((3, 1))
    for b in range(eye.shape[0]):
        # each input broadcasts on its own (batch 1 or B)
        bo, bu, bv = batch_item(origin, b), batch_item(u_axis, b), batch_item(v_axis, b)
        bh, bc = batch_item(height_axis, b), batch_item(R, b)
        bt, bk = batch_item(t, b), batch_item(K, b)
        # the camera centre -R^T t in the camera's dtype (as Camera.center), then float64
        for i in range(3):
            center[i] = -(R[bc, 0, i] * t[bt, 0] + R[bc, 1, i] * t[bt, 1]
                          + R[bc, 2, i] * t[bt, 2])
        # the eye: the frame in float64, C = origin + u_e a + v_e b + h f solved
        for i in range(3):
            basis[i, 0] = np.float64(u_axis[bu, i]) / width
            basis[i, 1] = np.float64(v_axis[bv, i]) / height
            basis[i, 2] = np.float64(height_axis[bh, i])
        for i in range(3):
            rhs[i, 0] = center[i] - np.float64(origin[bo, i])
        solve3(basis, rhs, solution)
        for i in range(3):
            eye[b, i] = solution[i, 0]
        # the inverse basis from the frame's dtype's columns (a / W, b / H rounded there)
        for i in range(3):
            basis[i, 0] = np.float64(u_axis[bu, i] / texels[0])
            basis[i, 1] = np.float64(v_axis[bv, i] / texels[1])
        solve3(basis, identity, inverse)
        # basis^-1 (R^T K^-1), as the torch set-up's two products
        camera_rays(K, R, bk, bc, rays)
        for i in range(3):
            for j in range(3):
                matrix[b, i, j] = (inverse[i, 0] * rays[0, j]
                                   + inverse[i, 1] * rays[1, j]) + inverse[i, 2] * rays[2, j]


def view_setup(origin: np.ndarray, u_axis: np.ndarray, v_axis: np.ndarray,
               height_axis: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
               size: tuple[int, int], batch: int) -> tuple[np.ndarray, np.ndarray]:
    """The compiled engine's rays, from the frame ``(Bf, 3)`` vectors and the camera's
    ``R``, ``t``, ``K`` (batch 1 broadcasts), all in the texture's dtype: ``eye (B, 3)``,
    the camera centre in the frame's coordinates (:func:`reliefops.ops.prewarp.
    frame_coordinates`), and ``matrix (B, 3, 3)`` with ``delta = matrix (x, y, 1)`` at
    pixel ``(x, y)`` (the frame's inverse basis times ``R^T K^-1``), both float64.  The
    torch set-up's arithmetic (:func:`reliefops.ops.raymarch.march_setup`), in one
    compiled call: to a few ulps, the solve and the inverses by elimination with partial
    pivoting as LAPACK's.  One call rather than a dozen small NumPy and torch ops, each of
    which took 20-200 us right after a render (their code out of the caches)."""
    height, width = size
    eye = np.empty((batch, 3))
    matrix = np.empty((batch, 3, 3))
    texels = np.array([width, height], dtype=u_axis.dtype)
    _view_setup(*(np.ascontiguousarray(x) for x in (origin, u_axis, v_axis, height_axis, R, t,
                                                     K)), float(width), float(height), texels,
                eye, matrix)
    return eye, matrix


@njit
def _deltas(matrix, height, width, delta):
    """``delta[b, axis, y w + x] = (m[axis, 0] x + m[axis, 1] y) + m[axis, 2]`` in float64,
    rounded to ``delta``'s dtype as it is stored (:func:`_deltas_rows` of every row)."""
    for b in range(matrix.shape[0]):
        _deltas_rows(matrix, b, width, 0, height, delta)


@njit_inline
def _deltas_rows(matrix, b, width, row_begin, row_end, delta):
    """:func:`_deltas` of view ``b``'s pixel rows ``row_begin .. row_end - 1``: axis by axis
    and row by row, so that the loop over a row's pixels vectorises (with the axis
    innermost it did not)."""
    for axis in range(3):
        m0, m1, m2 = matrix[b, axis, 0], matrix[b, axis, 1], matrix[b, axis, 2]
        out = delta[b, axis]
        for y in range(row_begin, row_end):
            row_term = m1 * float(y)
            start = y * width
            for x in range(width):
                # (unsigned: see _clip_rays)
                out[index(start + x)] = (m0 * float(x) + row_term) + m2


def pixel_deltas(ray_matrix: np.ndarray, size: tuple[int, int], dtype) -> np.ndarray:
    """Every pixel's ray direction in the frame's coordinates, ``(B, 3, h w)`` of ``dtype``:
    ``ray_matrix (x, y, 1)`` at pixel ``(x, y)`` (row-major pixels), in float64 then
    rounded, as :func:`reliefops.ops.raymarch.march_setup` forms them (to a few ulps: it
    applies the two matrices in turn)."""
    height, width = size
    # written in the rays' dtype directly (no float64 copy of the whole view)
    delta = np.empty((ray_matrix.shape[0], 3, height * width),
                     dtype=np.float64 if dtype == np.float64 else np.float32)
    _deltas(np.ascontiguousarray(ray_matrix, dtype=np.float64), height, width, delta)
    return delta


@njit
def _grid(coords, mask, width, height, grid):
    batch, _, n_rays = coords.shape
    for b in range(batch):
        for n in range(n_rays):
            if mask[b, n]:
                x = min(max(coords[b, 0, n] - 0.5, 0.0), width - 1.0)
                y = min(max(coords[b, 1, n] - 0.5, 0.0), height - 1.0)
                grid[b, n, 0] = (x + 0.5) * (2.0 / width) - 1.0
                grid[b, n, 1] = (y + 0.5) * (2.0 / height) - 1.0
            else:
                grid[b, n, 0] = -3.0
                grid[b, n, 1] = -3.0


def sampling_grid(coords: np.ndarray, mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The ``grid_sample`` grid (``align_corners=False``, ``(B, N, 2)``, ``coords``' dtype)
    of :func:`march`'s hits, as the rasterising kernels write theirs: clamped to the texel
    centres (``grid_sample``'s border padding, done here) and far outside the image where
    empty, so one zeros-padded ``grid_sample`` gives the masked fetch."""
    height, width = size
    grid = np.empty((coords.shape[0], coords.shape[2], 2), dtype=coords.dtype)
    _grid(coords, mask, float(width), float(height), grid)
    return grid


@njit
def _view_band(ray_matrix, eye, in_front, bounds, tiny, huge, view_w, row_begin, row_end,
               delta, t_enter, t_exit, live, coords, depth, disp_seen, mask, out_color,
               empty_coords, entries, low, high, level_nx, level_ny, offset, level, width,
               height, inv, first, t_start):
    """Pixel rows ``row_begin .. row_end - 1`` of every view made ready for the march, in one
    compiled call (:func:`march_view`'s first phase, a band of rows per item): the rays
    (:func:`_deltas_rows`), their segments in the box (:func:`_clip_rays`), the outputs
    written empty (``coords`` ``empty_coords``, ``depth`` inf, ``disp_seen`` 0, ``mask``
    False, ``out_color`` 0) and, with ``entries``, the block entries
    (:func:`_block_entries`, the ray matrix inverted here by :func:`solve3`)."""
    view_h = row_end - row_begin
    begin, end = row_begin * view_w, row_end * view_w
    for b in range(delta.shape[0]):
        _deltas_rows(ray_matrix, b, view_w, row_begin, row_end, delta)
        _clip_rays(eye, delta, bounds, tiny, huge, in_front, t_enter, t_exit, live, b, begin,
                   end)
        coords_u, coords_v, depth_row = coords[b, 0], coords[b, 1], depth[b]
        seen_row, mask_row = disp_seen[b], mask[b]
        for n in range(begin, end):
            k = index(n)  # (unsigned: see _clip_rays)
            coords_u[k] = empty_coords
            coords_v[k] = empty_coords
            depth_row[k] = np.inf
            seen_row[k] = 0.0
            mask_row[k] = False
        if out_color.shape[0]:
            for c in range(out_color.shape[1]):
                color_row = out_color[b, c, 0]
                for n in range(begin, end):
                    color_row[index(n)] = 0.0
    if entries and view_h > 0:
        inverse = np.empty((delta.shape[0], 3, 3))
        for b in range(delta.shape[0]):
            solve3(np.ascontiguousarray(ray_matrix[b]), np.eye(3), inverse[b])
        _block_entries(low, high, level_nx, level_ny, offset, level, eye, delta, t_exit, live,
                       inverse, width, height, view_w, row_begin, row_end, inv, first, t_start)


@njit
def _march_team(state, bases, slots, spins, me, last, ray_matrix, eye_rays, in_front, bounds,
                tiny, huge, view_w, rows, delta, t_enter, t_exit, live, coords, depth,
                disp_seen, mask, out_color, empty_coords, entries, low, high, level_nx,
                level_ny, offset, level, width, height, inv, first, t_band, disp, valid,
                has_mask, eye, fractions, sign, refinements, skipping, t_start, pieces, color,
                rows_of):
    """Participant ``me`` of one view's march split between threads
    (:func:`reliefops.engines._threads.run_team`): it claims bands of pixel rows
    (``rows``) and makes them ready (:func:`_view_band`), then, once every band is, claims
    ranges of rays (``pieces``) and marches them (:func:`_march_rays`), fetching their
    colour (:func:`_fetch_hits`; ``color`` of batch 0: none).  ``t_band``: where the bands
    write their block entries, ``t_start`` what the march reads (``(0, 0)``: none).  Returns
    :func:`reliefops.engines._sync.team_end`'s outcome."""
    team_begin(state, slots, me)
    bands = rows.shape[0] - 1
    ranges = pieces.shape[0] - 1
    claimed = -1
    while True:
        k = claim(state, bases, me, 0, bands, me % bands if claimed < 0 else claimed)
        if k < 0:
            break
        _view_band(ray_matrix, eye_rays, in_front, bounds, tiny, huge, view_w, rows[k],
                   rows[k + 1], delta, t_enter, t_exit, live, coords, depth, disp_seen, mask,
                   out_color, empty_coords, entries, low, high, level_nx, level_ny, offset,
                   level, width, height, inv, first, t_band)
        item_done(state, bases, me, 0)
        claimed = k
    if not wait_done(state, bases, 0, bands):
        return team_end(state, bases, slots, me, last, 0, 0, spins)
    while True:
        # (the ranges in order: the rays of a range cost alike, a thread takes the next)
        k = claim(state, bases, me, 1, ranges, 0)
        if k < 0:
            break
        _march_rays(disp, valid, has_mask, eye, delta, t_enter, t_exit, live, fractions, sign,
                    refinements, low, high, level_nx, level_ny, offset, skipping, t_start,
                    pieces[k], pieces[k + 1], coords, depth, disp_seen, mask)
        if color.shape[0]:
            _fetch_hits(color, coords, mask, out_color, pieces[k], pieces[k + 1], rows_of)
        item_done(state, bases, me, 1)
    return team_end(state, bases, slots, me, last, 2, ranges, spins)


def march_view(disp: np.ndarray, valid: np.ndarray | None, eye: np.ndarray,
               ray_matrix: np.ndarray, in_front: np.ndarray, size: tuple[int, int],
               slab_eps: float, fractions: np.ndarray, sign: float, refinements: int,
               out_dtype, threads: int = 1, color: np.ndarray | None = None,
               empty_coords: float = 0.0, field: tuple[np.ndarray, ...] | None = None):
    """:func:`march` of a view's pixel rays, formed and clipped by the march's own threads:
    :func:`pixel_deltas`'s rays of ``ray_matrix``, :func:`clip_to_box`'s segments, then the
    march, with the same values bit for bit (tests/engines/test_raymarch_cpu.py).

    The rays, their segments, the empty outputs and the block entries are made in one
    compiled call per band of pixel rows (:func:`_view_band`), the bands shared out between
    the threads as the march's ranges of rays are: as NumPy calls ahead of the march
    (``pixel_deltas``, ``clip_to_box``, the outputs' fills, an inverse) they took 0.4 ms of a
    5 ms render on the calling thread alone.

    Args:
        disp, valid, fractions, sign, refinements, out_dtype, threads, color, empty_coords,
            field: as :func:`march`.
        eye: ``(B, 3)`` in the rays' dtype (float32 or float64; the rays, their segments
            and their arithmetic in it, as :func:`clip_to_box`).
        ray_matrix: ``(B, 3, 3)`` float64, ``delta = ray_matrix (x, y, 1)`` at pixel ``(x,
            y)``.
        in_front: ``(B,)`` bool, the cameras that see the relief's side.
        size: the view's ``(h, w)``.
        slab_eps: :func:`clip_to_box`'s slab widening.

    Returns:
        as :func:`march`, with ``N = h w`` rays in row-major pixel order.
    """
    view_h, view_w = size
    n_rays = view_h * view_w
    batch = ray_matrix.shape[0]
    dtype = np.dtype(np.float64 if eye.dtype == np.float64 else np.float32)
    eye = np.ascontiguousarray(eye, dtype=dtype)
    height, width = disp.shape[1], disp.shape[2]
    bounds = np.array([[0.0, width], [0.0, height], [-slab_eps, 1 + slab_eps]], dtype=dtype)
    rays = (np.empty((batch, 3, n_rays), dtype=dtype), np.empty((batch, n_rays), dtype=dtype),
            np.empty((batch, n_rays), dtype=dtype), np.empty((batch, n_rays), dtype=np.bool_))
    prepare = (np.ascontiguousarray(ray_matrix, dtype=np.float64), eye,
               np.ascontiguousarray(in_front, dtype=np.bool_), bounds, dtype.type(1e-12),
               dtype.type(1e30))
    return march(disp, valid, eye, *rays, fractions, sign, refinements, out_dtype,
                 threads=threads, color=color, empty_coords=empty_coords,
                 ray_matrix=ray_matrix, view_width=view_w, field=field, _prepare=prepare)


def march(disp: np.ndarray, valid: np.ndarray | None, eye: np.ndarray, delta: np.ndarray,
          t_enter: np.ndarray, t_exit: np.ndarray, live: np.ndarray, fractions: np.ndarray,
          sign: float, refinements: int, out_dtype, threads: int = 1,
          skipping: bool = True, color: np.ndarray | None = None,
          empty_coords: float = 0.0, ray_matrix: np.ndarray | None = None,
          view_width: int = 0, field: tuple[np.ndarray, ...] | None = None,
          _prepare: tuple | None = None):
    """March every ray; returns ``(coords (B, 2, N), depth (B, N), displacement (B, N),
    mask (B, N))`` in the reference's convention (``coords`` ``empty_coords`` where
    nothing is hit: 0 as the reference, NaN for the public convention), and with ``color``
    also its fetch at the hits, ``(B, C, N)``, 0 elsewhere.

    Args:
        disp: ``(Bt, H, W)`` displacement, ``Bt`` 1 (one texture seen by every view: its
            pyramid built once) or ``B``.
        valid: ``(Bt, H, W)`` bool texel mask, or None.
        eye, delta, t_enter, t_exit, live, fractions: :func:`march_setup`'s arrays.
        sign: +1 (front) or -1 (back).
        refinements: bisection steps.
        out_dtype: the outputs' float dtype.
        threads: rays split over this many threads (the same result for any count).
        skipping: jump over the samples of stretches proven free of crossings (the same
            result; False walks every sample, the plain march the tests compare it with).
        color: ``(Bc, C, H, W)`` of ``out_dtype`` (``Bc`` 1 or ``B``), fetched at each hit
            after the march, by the thread that marched it (:func:`_fetch_hits`):
            ``grid_sample``'s bilinear value at the hit's texel (with
            ``align_corners=False``, clamped to the texel centres), at the hit as the
            coordinates give it (in ``out_dtype``, as the sampling grid has it).
        empty_coords: the coordinates written where a ray hits nothing.
        ray_matrix: ``(B, 3, 3)``, given when the rays are a view's pixels (``delta[:, :,
            y w + x] = ray_matrix (x, y, 1)``, :func:`pixel_deltas`'s rows of ``view_width``
            pixels): each ray's walk then starts where it may first enter a block's height
            range (:func:`_block_entries`, the boxes rasterised over the view); the same
            result, fewer steps (10.4 on the benchmark view without, 2.9 with).
        view_width: the view's width in pixels, with ``ray_matrix``.
        field: :func:`height_field` of ``disp``, made beforehand (a texture seen by many
            views keeps it): the field is then neither converted nor its pyramid built.
        _prepare: (:func:`march_view`'s) the ray matrix, eye, ``in_front``, box bounds and
            the clip's two constants: ``delta``, ``t_enter``, ``t_exit``, ``live`` and the
            outputs are then written by the march's first phase (:func:`_view_band`).
    """
    batch, _, n_rays = delta.shape
    channels = 0 if color is None else color.shape[1]
    if _prepare is None:
        coords = np.full((batch, 2, n_rays), empty_coords, dtype=out_dtype)
        depth = np.full((batch, n_rays), np.inf, dtype=out_dtype)
        disp_seen = np.zeros((batch, n_rays), dtype=out_dtype)
        mask = np.zeros((batch, n_rays), dtype=np.bool_)
        out_color = np.zeros((batch, channels, 1, n_rays), dtype=out_dtype)
    else:  # written empty by the first phase's bands (_view_band)
        coords = np.empty((batch, 2, n_rays), dtype=out_dtype)
        depth = np.empty((batch, n_rays), dtype=out_dtype)
        disp_seen = np.empty((batch, n_rays), dtype=out_dtype)
        mask = np.empty((batch, n_rays), dtype=np.bool_)
        out_color = np.empty((batch, channels, 1, n_rays), dtype=out_dtype)
    # the colour is fetched after the march (_fetch_hits), if given
    if color is not None:
        color = np.ascontiguousarray(color, dtype=out_dtype)
    else:
        out_color = None
    has_mask = valid is not None
    if valid is None:
        valid = np.zeros((0, disp.shape[1], disp.shape[2]), dtype=np.bool_)
    # one texture for the whole batch or one per view: its pyramid is built once per texture
    if disp.shape[0] not in (1, batch) or (has_mask and valid.shape[0] != disp.shape[0]):
        raise ValueError(f"raymarch_cpu.march: `disp` and `valid` must have batch 1 or "
                         f"{batch} (the rays'), one for both, but got {disp.shape[0]} and "
                         f"{valid.shape[0] if has_mask else 'no mask'}; pass the "
                         "texture's own batch")
    key = (*disp.shape, batch, n_rays)
    # kept between calls up to _KEEP_BYTES (a large batch's is made for the call alone:
    # the pool would hold it after the call)
    kept = _MarchScratch.bytes(key) <= _KEEP_BYTES
    scratch = _SCRATCH.take(key) if kept else _MarchScratch(key)
    try:
        return _march(scratch, disp, valid, has_mask, eye, delta, t_enter, t_exit, live,
                      fractions, sign, refinements, threads, skipping, color, coords, depth,
                      disp_seen, mask, out_color, ray_matrix, view_width, field, _prepare,
                      empty_coords)
    finally:
        if kept:
            _SCRATCH.give(key, scratch)


class _MarchScratch:
    """One call's scratch, kept between calls (:class:`ScratchPool`: fresh pages would be
    paid in first-touch page faults inside the kernels): the height field in float64, its
    min/max pyramid, the block entries and their per-ray scratch."""

    @staticmethod
    def bytes(key: tuple[int, int, int, int, int]) -> int:
        """About the bytes a scratch set of ``key`` holds, from above: the float64 height
        field, its pyramid (two arrays of at most 4/3 of the cells), the entries and their
        per-ray scratch."""
        fields, height, width, batch, n_rays = key
        return 8 * (4 * fields * height * width + (batch + 4) * n_rays)

    def __init__(self, key: tuple[int, int, int, int, int]):
        fields, height, width, batch, n_rays = key
        self.disp = np.empty((fields, height, width))
        if height >= 2 and width >= 2:
            *self.levels, total = pyramid_levels(height, width)
        else:  # no pyramid (see _march)
            self.levels, total = [np.zeros(1, dtype=np.int64)] * 3, 1
        self.low, self.high = np.empty((fields, total)), np.empty((fields, total))
        self.t_start = np.empty((batch, n_rays))
        self.inv, self.first = np.empty((3, n_rays)), np.empty(n_rays)


# two sets: a call and one beside it (a batch's views are one call), each of at most
# _KEEP_BYTES (a 256x256 view of a 256x256 texture holds 4.3 MB, 64 such views 36 MB)
_SCRATCH = ScratchPool(_MarchScratch, keep=2)
_KEEP_BYTES = 64 * 2**20


def _march(scratch, disp, valid, has_mask, eye, delta, t_enter, t_exit, live, fractions, sign,
           refinements, threads, skipping, color, coords, depth, disp_seen, mask,
           out_color, ray_matrix, view_width, field, prepare=None, empty_coords=0.0):
    """:func:`march` with its outputs made and its scratch taken."""
    batch, _, n_rays = delta.shape
    # The pyramid needs a cell between texel centres both ways; a one-texel-wide relief
    # is marched sample by sample.
    skipping = bool(skipping) and disp.shape[1] >= 2 and disp.shape[2] >= 2 and batch > 0
    if field is not None:
        disp, pyramid = field[0], field[1:]
    else:
        if not (disp.dtype == np.float64 and disp.flags.c_contiguous):
            np.copyto(scratch.disp, disp)  # float64 arithmetic whatever the texture's dtype
            disp = scratch.disp
        if skipping:
            _fill_pyramid(disp, *scratch.levels, scratch.low, scratch.high)
        pyramid = (scratch.low, scratch.high, *scratch.levels)
    # The rays stay in their dtype (the kernel reads each value into float64 once).
    float_type = np.float64 if delta.dtype == np.float64 else np.float32
    args = (disp, np.ascontiguousarray(valid),
            has_mask, np.ascontiguousarray(eye, dtype=float_type),
            np.ascontiguousarray(delta, dtype=float_type),
            np.ascontiguousarray(t_enter, dtype=float_type),
            np.ascontiguousarray(t_exit, dtype=float_type), np.ascontiguousarray(live),
            np.ascontiguousarray(fractions, dtype=np.float64), float(sign), int(refinements),
            *pyramid, skipping)
    outputs = (coords, depth, disp_seen, mask)
    t_start = np.zeros((0, 0))
    threads = max(1, min(int(threads), n_rays))
    entries = []  # the block entries' phase: bands of pixel rows
    if ray_matrix is not None and (int(view_width) < 1 or n_rays % int(view_width)):
        raise ValueError(f"raymarch_cpu.march: with `ray_matrix` the rays are a view's "
                         f"pixels, so `view_width` must divide their count {n_rays}, but "
                         f"got view_width={view_width}; pass the view's width")
    with_entries = (skipping and ray_matrix is not None
                    and pyramid[2].shape[0] > _ENTRY_LEVEL)
    if with_entries:
        t_start = scratch.t_start
    if with_entries or prepare is not None:
        view_h = n_rays // int(view_width)
        rows = [view_h * k // threads for k in range(threads + 1)]
    # Rays cost very different amounts (a miss outside the quad nothing, a grazing ray
    # hundreds of cells), so the rays are cut into many small ranges (16 per thread), each
    # thread claiming the next as it comes free (a thread that starts late takes fewer);
    # rays are independent, so the split never changes a bit.  The block entries come
    # first, in bands of pixel rows.
    pieces = min(n_rays, 16 * threads) if threads > 1 else 1
    bounds = [n_rays * k // pieces for k in range(pieces + 1)]
    if prepare is not None:
        # the rays, their segments, the empty outputs and the entries, band by band, then
        # the ranges of rays, in one compiled call per thread (_march_team)
        no_color = np.zeros((0, 0, 1, 0), dtype=coords.dtype)
        fetched = no_color if out_color is None else out_color
        run_team(_march_team, (
            *prepare, int(view_width), np.asarray(rows, dtype=np.int64), *args[4:8], coords,
            depth, disp_seen, mask, fetched, float(empty_coords), with_entries,
            *pyramid[:5], _ENTRY_LEVEL, disp.shape[2], disp.shape[1], scratch.inv,
            scratch.first, t_start if with_entries else scratch.t_start, *args[:4],
            *args[8:11], args[16], t_start,
            np.asarray(bounds, dtype=np.int64),
            np.zeros((0, 1, 1, 1), dtype=coords.dtype) if color is None else color,
            int(view_width)), threads, (threads, pieces))
        return outputs if color is None else (*outputs, out_color[:, :, 0])
    if with_entries:
        inverse = np.linalg.inv(np.asarray(ray_matrix, dtype=np.float64))

        def band(k: int) -> None:
            _block_entries(*pyramid[:5], _ENTRY_LEVEL, args[3], args[4], args[6], args[7],
                           inverse, disp.shape[2], disp.shape[1], int(view_width),
                           int(rows[k]), int(rows[k + 1]), scratch.inv, scratch.first,
                           t_start)

        entries = [(band, threads)]
    args = (*args, t_start)

    # the colour is fetched after each range is marched (_fetch_hits), in pixel order
    rows_of = int(view_width) if ray_matrix is not None else 0

    def piece(k: int) -> None:
        first, last = int(bounds[k]), int(bounds[k + 1])
        _march_rays(*args, first, last, *outputs)
        if color is not None:
            _fetch_hits(color, coords, mask, out_color, first, last, rows_of)

    run_phases((*entries, (piece, pieces)), threads)
    return outputs if color is None else (*outputs, out_color[:, :, 0])
