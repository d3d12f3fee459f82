"""The compiled kernels' view set-up: :func:`reliefops.ops.projection.relief_projection` in one
compiled call (through :func:`reliefops.ops.projection.compiled_projection`).

The mesh and splat kernels (and the objects' fused path) need, before they touch a texel,
the projection of texel space to homogeneous pixels, the camera's height above the base
plane, the side it sees, the front-face sign and the near plane.  Evaluated as NumPy ops
over the frame's and camera's arrays, that is about thirty small ops; right after a render
each of them costs 5-50 us (its code has left the caches), and on the 256x256 benchmark
view the set-up took 0.33-0.37 ms of a 1.5-3.5 ms render, all of it on one thread ahead of
the kernels' split.  Here it is one compiled call of a few microseconds.

It restates the reference's arithmetic (its products and sums in the same order, the same
decisions against the same thresholds, handed in by the reference's module: this layer
imports nothing above it), in float64;
tests/engines/test_projection_cpu.py holds it to the reference evaluated in float64 torch,
to a few ulps, over random frames and cameras (both handednesses, both sides, batches that
broadcast).

Convention:
    As :func:`reliefops.ops.projection.relief_projection`: texel ``(u, v)`` with
    displacement ``d`` is the world point ``origin + (u / W) u_axis + (v / H) v_axis + d
    height`` (``u`` first, texels); OpenCV cameras ``x_cam = R X + t``; its homogeneous
    pixel is ``c0 + u c1 + v c2 + d c3``.
"""

from __future__ import annotations

import math

import numpy as np

from reliefops.engines._linalg import batch_item, solve3
from reliefops.engines._numba import njit

__all__ = ["relief_view"]


@njit
def _project(origin, u_axis, v_axis, height_axis, K, R, t, cols, rows, side, cull,
             in_plane_height, near_fraction, coeffs, height, in_front, front, depth_rate):
    """:func:`relief_view` into ``coeffs`` ``(B, 4, 3)``, ``height``, ``front``, ``in_front``
    ``(B,)`` and ``depth_rate`` ``(B, 3)`` (float64, ``in_front`` bool); each input has
    batch 1 (broadcast) or ``B``.  Returns the near plane."""
    kr = np.empty((3, 3))
    basis = np.empty((3, 3))
    cross, normal, turned = np.empty(3), np.empty(3), np.empty(3)
    k_inv = np.empty((3, 3))
    identity = np.eye(3)
    k_in = np.empty((3, 3))
    for b in range(coeffs.shape[0]):
        bo, bu, bv = batch_item(origin, b), batch_item(u_axis, b), batch_item(v_axis, b)
        bh, bk, br = batch_item(height_axis, b), batch_item(K, b), batch_item(R, b)
        bt, bc = batch_item(t, b), batch_item(cull, b)
        # K R, then its products with the basis' columns (u_axis / W, v_axis / H, height)
        for i in range(3):
            for j in range(3):
                kr[i, j] = (K[bk, i, 0] * R[br, 0, j] + K[bk, i, 1] * R[br, 1, j]) \
                    + K[bk, i, 2] * R[br, 2, j]
        for i in range(3):
            basis[i, 0] = u_axis[bu, i] / cols
            basis[i, 1] = v_axis[bv, i] / rows
            basis[i, 2] = height_axis[bh, i]
        for i in range(3):
            # c0 = K R origin + K t
            coeffs[b, 0, i] = (((kr[i, 0] * origin[bo, 0] + kr[i, 1] * origin[bo, 1])
                                + kr[i, 2] * origin[bo, 2])
                               + ((K[bk, i, 0] * t[bt, 0] + K[bk, i, 1] * t[bt, 1])
                                  + K[bk, i, 2] * t[bt, 2]))
            for col in range(3):
                coeffs[b, 1 + col, i] = (kr[i, 0] * basis[0, col] + kr[i, 1] * basis[1, col]) \
                    + kr[i, 2] * basis[2, col]
        # a x b as the reference's two products of rolled copies
        for i in range(3):
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            cross[i] = u_axis[bu, i1] * v_axis[bv, i2] - u_axis[bu, i2] * v_axis[bv, i1]
        facing = (cross[0] * height_axis[bh, 0] + cross[1] * height_axis[bh, 1]) \
            + cross[2] * height_axis[bh, 2]
        safe_facing = facing if facing != 0.0 else 1.0
        # h = (a x b).(C - O) / (a x b).f, the camera centre C = -R^T t
        offset = 0.0
        for i in range(3):
            center = -((R[br, 0, i] * t[bt, 0] + R[br, 1, i] * t[bt, 1])
                       + R[br, 2, i] * t[bt, 2])
            offset = offset + cross[i] * (center - origin[bo, i])
        h = offset / safe_facing
        height[b] = h
        seen = h * side > in_plane_height
        in_front[b] = seen
        facing_sign = 1.0 if facing > 0.0 else (-1.0 if facing < 0.0 else 0.0)
        front[b] = -facing_sign * (side * cull[bc]) if seen else 0.0
        # q = K^-T (R n), n = (a x b) / (a x b).f (the splat's depth along each ray)
        for i in range(3):
            for j in range(3):
                k_in[i, j] = K[bk, i, j]
        solve3(k_in, identity, k_inv)
        for i in range(3):
            normal[i] = cross[i] / safe_facing
        for j in range(3):
            turned[j] = (R[br, j, 0] * normal[0] + R[br, j, 1] * normal[1]) \
                + R[br, j, 2] * normal[2]
        for i in range(3):
            depth_rate[b, i] = (k_inv[0, i] * turned[0] + k_inv[1, i] * turned[1]) \
                + k_inv[2, i] * turned[2]
    # the near plane: a fraction of the frame's shortest u_axis
    shortest = np.inf
    for b in range(u_axis.shape[0]):
        length = math.sqrt((u_axis[b, 0] * u_axis[b, 0] + u_axis[b, 1] * u_axis[b, 1])
                           + u_axis[b, 2] * u_axis[b, 2])
        shortest = min(shortest, length)
    return near_fraction * shortest if coeffs.shape[0] else 0.0


def relief_view(origin: np.ndarray, u_axis: np.ndarray, v_axis: np.ndarray,
                height: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                tex_size: tuple[int, int], side: int, cull, batch: int | None,
                in_plane_height: float, near_fraction: float):
    """:func:`reliefops.ops.projection.relief_projection` of NumPy arrays, compiled; called
    through :func:`reliefops.ops.projection.compiled_projection`, which passes the
    reference's two thresholds and wraps the result.

    Args:
        origin, u_axis, v_axis, height: the frame's ``(Bf, 3)`` vectors.
        K, R, t: the camera's ``(Bc, 3, 3)``, ``(Bc, 3, 3)``, ``(Bc, 3)``.
        tex_size: ``(H, W)`` of the texture in texels.
        side: +1 (the camera on the side ``height`` points to) or -1.
        cull: +1 or -1, or a ``(B,)`` array of them (one per view).
        batch: the call's batch where it is larger than the inputs' (each input has batch 1,
            broadcast, or the call's); None: theirs, as broadcasting gives it.
        in_plane_height: a camera with ``|h|`` at most this is in the base plane.
        near_fraction: the near plane as a fraction of the frame's shortest ``u_axis``.

    Every input is converted to float64 (a copy only where it is not).

    Returns:
        ``(coeffs (B, 4, 3), height (B,), in_front (B,) bool, front (B,), near (float),
        depth_rate (B, 3))``, float64 NumPy arrays: the fields of
        :class:`reliefops.ops.projection.ReliefProjection`.

    Raises:
        ValueError: ``cull`` holds neither one value nor one per view.
    """
    arrays = [np.ascontiguousarray(x, dtype=np.float64)
              for x in (origin, u_axis, v_axis, height, K, R, t)]
    cull = np.ascontiguousarray(np.atleast_1d(cull), dtype=np.float64)
    # the inputs' batch as broadcasting gives it (1 against 0 is 0, as in the reference)
    sizes = [x.shape[0] for x in arrays if x.shape[0] != 1]
    count = max(sizes[0] if sizes else 1, batch or 0)
    if cull.shape[0] not in (1, count):
        raise ValueError(f"projection_cpu.relief_view: `cull` must be one value or one per "
                         f"view ({count}), but got {cull.shape[0]} values; pass one per view")
    rows, cols = tex_size
    coeffs = np.empty((count, 4, 3))
    heights = np.empty(count)
    in_front = np.empty(count, dtype=np.bool_)
    front = np.empty(count)
    depth_rate = np.empty((count, 3))
    near = _project(*arrays, float(cols), float(rows), float(side), cull,
                    float(in_plane_height), float(near_fraction), coeffs, heights, in_front,
                    front, depth_rate)
    return coeffs, heights, in_front, front, float(near), depth_rate
