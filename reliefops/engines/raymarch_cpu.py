"""The compiled CPU ray-march: :func:`reliefops.ops.raymarch.raymarch_surface`'s search, one
ray at a time.

The torch reference evaluates every linear-search sample of every ray, then refines the
first crossing.  This kernel marches each ray's samples in order and stops at its first
crossing that lies on surface, so its work is the samples in front of the hit, not all of
them.  It walks exactly the reference's samples (the same set-up,
:func:`reliefops.ops.raymarch.march_setup`: the same segments and fractions), with the same
rules:

- the height is the bilinear, border-clamped displacement as ``grid_sample``
  (``align_corners=False``, ``padding_mode="border"``) reads it;
- a crossing is a sample pair with ``gap > 0`` then ``gap <= 0``, ``gap = sign (d_ray -
  height)``; with a mask, one of the pair must lie over a texel that holds surface;
- ``refinements`` bisections place it; with a mask, a refined point over an empty texel is
  no hit and the ray goes on to its next crossing.

Convention:
    Inputs and outputs as the reference's (``coords`` in texels ``(u, v)``, 0 where empty;
    depth the ray parameter, ``+inf`` where empty).  Arithmetic is float64 whatever the
    texture's dtype: float64 results agree with the torch reference to ~1e-12 texel;
    float32 ones to float32 rounding (the reference rounds every step to float32).

Rays are independent, so splitting them across threads (``threads > 1``: row bands of
every view on a thread pool; the kernel releases the GIL) gives the single-threaded result
bit for bit.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from reliefops.engines._numba import njit, njit_inline

__all__ = ["march"]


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


@njit
def _march_rays(disp, valid, has_mask, eye, delta, t_enter, t_exit, live, fractions, sign,
                refinements, first_ray, last_ray, coords, depth, disp_seen, mask):
    """Rays ``first_ray .. last_ray - 1`` of every view (``(B, ..., N)`` arrays): the
    reference's samples in its order, so the first crossing found is the reference's."""
    batch = delta.shape[0]
    steps = fractions.shape[0] - 1
    for b in range(batch):
        ex, ey, ez = eye[b, 0], eye[b, 1], eye[b, 2]
        for n in range(first_ray, last_ray):
            if not live[b, n]:
                continue
            dx, dy, dz = delta[b, 0, n], delta[b, 1, n], delta[b, 2, n]
            t0, t1 = t_enter[b, n], t_exit[b, n]
            span = t1 - t0
            t_prev = t0 + span * fractions[0]
            u, v = ex + t_prev * dx, ey + t_prev * dy
            gap_prev = sign * (ez + t_prev * dz - _height(disp, b, u, v))
            exists_prev = (not has_mask) or _holds_surface(valid, b, u, v)
            for k in range(1, steps + 1):
                t_k = t0 + span * fractions[k]
                u, v = ex + t_k * dx, ey + t_k * dy
                gap_k = sign * (ez + t_k * dz - _height(disp, b, u, v))
                exists_k = (not has_mask) or _holds_surface(valid, b, u, v)
                if gap_prev > 0.0 and gap_k <= 0.0 and (exists_prev or exists_k):
                    low, high = t_prev, t_k
                    for _ in range(refinements):
                        mid = 0.5 * (low + high)
                        mu, mv = ex + mid * dx, ey + mid * dy
                        if sign * (ez + mid * dz - _height(disp, b, mu, mv)) <= 0.0:
                            high = mid
                        else:
                            low = mid
                    hu, hv = ex + high * dx, ey + high * dy
                    if (not has_mask) or _holds_surface(valid, b, hu, hv):
                        coords[b, 0, n] = hu
                        coords[b, 1, n] = hv
                        depth[b, n] = high
                        disp_seen[b, n] = min(max(_height(disp, b, hu, hv), 0.0), 1.0)
                        mask[b, n] = True
                        break
                t_prev, gap_prev, exists_prev = t_k, gap_k, exists_k


def march(disp: np.ndarray, valid: np.ndarray | None, eye: np.ndarray, delta: np.ndarray,
          t_enter: np.ndarray, t_exit: np.ndarray, live: np.ndarray, fractions: np.ndarray,
          sign: float, refinements: int, out_dtype, threads: int = 1):
    """March every ray; returns ``(coords (B, 2, N), depth (B, N), displacement (B, N),
    mask (B, N))`` in the reference's convention.

    Args:
        disp: ``(B, H, W)`` displacement (batch ``B`` or 1, broadcast by the caller).
        valid: ``(B, H, W)`` bool texel mask, or None.
        eye, delta, t_enter, t_exit, live, fractions: :func:`march_setup`'s arrays.
        sign: +1 (front) or -1 (back).
        refinements: bisection steps.
        out_dtype: the outputs' float dtype.
        threads: rays split into this many contiguous ranges on a thread pool.
    """
    batch, _, n_rays = delta.shape
    coords = np.zeros((batch, 2, n_rays), dtype=out_dtype)
    depth = np.full((batch, n_rays), np.inf, dtype=out_dtype)
    disp_seen = np.zeros((batch, n_rays), dtype=out_dtype)
    mask = np.zeros((batch, n_rays), dtype=np.bool_)
    has_mask = valid is not None
    if valid is None:
        valid = np.zeros((0, disp.shape[1], disp.shape[2]), dtype=np.bool_)
    disp = np.ascontiguousarray(disp, dtype=np.float64)
    if disp.shape[0] != batch:
        disp = np.ascontiguousarray(np.broadcast_to(disp, (batch, *disp.shape[1:])))
    args = (disp, np.ascontiguousarray(valid),
            has_mask, np.ascontiguousarray(eye, dtype=np.float64),
            np.ascontiguousarray(delta, dtype=np.float64),
            np.ascontiguousarray(t_enter, dtype=np.float64),
            np.ascontiguousarray(t_exit, dtype=np.float64), np.ascontiguousarray(live),
            np.ascontiguousarray(fractions, dtype=np.float64), float(sign), int(refinements))
    outputs = (coords, depth, disp_seen, mask)
    threads = max(1, min(int(threads), n_rays))
    if threads == 1:
        _march_rays(*args, 0, n_rays, *outputs)
        return outputs
    # Interleaved row bands would balance better, but contiguous ranges keep each thread's
    # writes in its own cache lines; rays are independent, so the split never changes a bit.
    bounds = np.linspace(0, n_rays, threads + 1).astype(np.int64)
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(lambda k: _march_rays(*args, int(bounds[k]), int(bounds[k + 1]),
                                            *outputs), range(threads)))
    return outputs
