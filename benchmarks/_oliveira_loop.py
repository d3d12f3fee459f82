"""The "software" baseline: Oliveira's serial two-pass pre-warp, written as a plain per-texel
Python loop, followed by ordinary perspective texture mapping of the pre-warped quad.

This is deliberately the straightforward implementation a reader of the paper would write
(the seed's table compares its hardware path to such a software renderer): loops over rows and
texels with NumPy scalars, no vectorisation, no library renderer.  It is a *timing* and
*fidelity* peer, not part of reliefops, and it imports nothing from reliefops.

Algorithm (Oliveira, Bishop and McAllister 2000, serial two-pass warp; quad-bounded, i.e. the
classical ``margin=0`` pre-warp):

1. The camera centre in the frame's own coordinates, ``C = origin + u_e a + v_e b + h f``
   (``a = u_axis / W``, ``b = v_axis / H``, ``f = height``), gives the epipole ``(u_e, v_e)``;
   a texel at ``(u_s, v_s)`` with displacement ``d`` pre-warps to
   ``u_i = u_e + (u_s - u_e) h / (h - d)`` (likewise ``v``).
2. **Horizontal pass**, row by row: texels are visited in McMillan's occlusion-compatible
   order (from both ends of the row toward the epipole's column, so later writes are nearer
   the viewer and simply overwrite); between consecutive texels the colour and the target
   row ``v_i`` are linearly interpolated into every intermediate pixel centre ``x + 0.5``
   their ``u_i`` span.
3. **Vertical pass**, column by column on the intermediate image, the same toward the
   epipole's row: consecutive filled entries are interpolated in ``v_i`` into every
   pixel centre ``y + 0.5``.
4. **Texture mapping**: the pre-warped ``W x H`` image is mapped onto the view by the base
   quad's homography (``cv2.warpPerspective``, bilinear), exactly as the graphics hardware
   textures the quad.

Known limitation (as in the paper): the row pass resolves visibility before the column pass
has moved samples apart, so tall, obliquely seen protrusions lose samples; the quad-bounded
pre-warp clips relief that projects beyond the quad.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def frame_eye(origin, u_axis, v_axis, height, tex_size, camera_center):
    """``(u_e, v_e, h)``: the camera centre in frame coordinates (texels, texels, fraction of
    ``height``)."""
    rows, cols = tex_size
    basis = np.stack([_vec3(u_axis) / cols, _vec3(v_axis) / rows, _vec3(height)], axis=1)
    return np.linalg.solve(basis, _vec3(camera_center) - _vec3(origin))


def _vec3(x) -> np.ndarray:
    return np.asarray(x, np.float64).reshape(3)


def _toward(count: int, target: float) -> list[list[int]]:
    """Occlusion-compatible visiting order of ``count`` texels (centres at ``k + 0.5``) toward
    the coordinate ``target``: up to two runs, each ending next to the target."""
    split = min(max(int(math.floor(target - 0.5)) + 1, 0), count)
    runs = [list(range(0, split)), list(range(count - 1, split - 1, -1))]
    return [run for run in runs if run]


def _row_span(inter, inter_v, inter_ok, i, prev, cur):
    """Linearly interpolate colour and target row between two pre-warped texels of row ``i``
    into every intermediate pixel centre ``x + 0.5`` their ``u_i`` span (later writes win)."""
    cols = inter.shape[1]
    pu, pv, pc = prev
    cu, cv, cc = cur
    lo, hi = min(pu, cu), max(pu, cu)
    x0 = max(int(math.ceil(lo - 0.5)), 0)
    x1 = min(int(math.floor(hi - 0.5)), cols - 1)
    for x in range(x0, x1 + 1):
        t = 0.0 if hi == lo else (x + 0.5 - pu) / (cu - pu)
        inter[i, x] = pc + t * (cc - pc)
        inter_v[i, x] = pv + t * (cv - pv)
        inter_ok[i, x] = True


def _column_span(out, filled, x, prev, cur):
    """Linearly interpolate colour between two entries of column ``x`` into every pixel
    centre ``y + 0.5`` their ``v_i`` span (later writes win)."""
    rows = out.shape[0]
    pv, pc = prev
    cv, cc = cur
    lo, hi = min(pv, cv), max(pv, cv)
    y0 = max(int(math.ceil(lo - 0.5)), 0)
    y1 = min(int(math.floor(hi - 0.5)), rows - 1)
    for y in range(y0, y1 + 1):
        t = 0.0 if hi == lo else (y + 0.5 - pv) / (cv - pv)
        out[y, x] = pc + t * (cc - pc)
        filled[y, x] = True


def prewarp_two_pass(color: np.ndarray, displacement: np.ndarray, eye) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """Oliveira's serial two-pass pre-warp as a per-texel loop.

    Each row (then column) is visited from both ends toward the epipole; the gap between the
    two texels that straddle the epipole is filled last (they are the nearest the viewer).

    Args:
        color: ``(H, W, C)`` float32 texel colours.
        displacement: ``(H, W)`` float32 in ``[0, 1]``.
        eye: ``(u_e, v_e, h)`` with ``h`` above the tallest texel.

    Returns:
        ``(prewarped, filled)``: ``(H, W, C)`` float32 pre-warped image and ``(H, W)`` bool.
    """
    rows, cols, channels = color.shape
    u_e, v_e, h = (np.float64(x) for x in eye)
    inter = np.zeros((rows, cols, channels), np.float32)
    inter_v = np.zeros((rows, cols), np.float64)
    inter_ok = np.zeros((rows, cols), bool)
    # Pass 1: rows.  Each texel moves horizontally to u_i and remembers its target row v_i.
    for i in range(rows):
        ends = []
        for run in _toward(cols, u_e):
            prev = None
            for j in run:
                d = displacement[i, j]
                scale = h / (h - d)
                cur = (u_e + (j + 0.5 - u_e) * scale, v_e + (i + 0.5 - v_e) * scale,
                       color[i, j])
                if prev is not None:
                    _row_span(inter, inter_v, inter_ok, i, prev, cur)
                prev = cur
            ends.append(prev)
        if len(ends) == 2:
            _row_span(inter, inter_v, inter_ok, i, ends[0], ends[1])
    # Pass 2: columns of the intermediate image, moving entries vertically to v_i.
    out = np.zeros((rows, cols, channels), np.float32)
    filled = np.zeros((rows, cols), bool)
    for x in range(cols):
        ends = []
        for run in _toward(rows, v_e):
            prev = None
            for i in run:
                if not inter_ok[i, x]:
                    prev = None
                    continue
                cur = (inter_v[i, x], inter[i, x])
                if prev is not None:
                    _column_span(out, filled, x, prev, cur)
                prev = cur
            ends.append(prev)
        if len(ends) == 2 and ends[0] is not None and ends[1] is not None:
            _column_span(out, filled, x, ends[0], ends[1])
    return out, filled


def quad_homography(K, R, t, origin, u_axis, v_axis, tex_size) -> np.ndarray:
    """``3 x 3`` homography from pre-warped image indices ``(x, y)`` (texel centre
    ``(u, v) = (x + 0.5, y + 0.5)``) to view pixels, for the base plane ``d = 0``."""
    rows, cols = tex_size
    K, R = np.asarray(K, np.float64).reshape(3, 3), np.asarray(R, np.float64).reshape(3, 3)
    plane = np.stack([R @ (_vec3(u_axis) / cols), R @ (_vec3(v_axis) / rows),
                      R @ _vec3(origin) + _vec3(t)], axis=1)
    half = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
    return K @ plane @ half


def render_software(color, displacement, origin, u_axis, v_axis, height, K, R, t, view_size):
    """Pre-warp (per-texel loop) + perspective texture mapping of the quad.

    Returns ``(color (h, w, C) float32, mask (h, w) bool)``.
    """
    rows, cols = displacement.shape
    center = -np.asarray(R, np.float64).reshape(3, 3).T @ _vec3(t)
    eye = frame_eye(origin, u_axis, v_axis, height, (rows, cols), center)
    prewarped, filled = prewarp_two_pass(color, displacement, eye)
    H = quad_homography(K, R, t, origin, u_axis, v_axis, (rows, cols))
    rgba = np.concatenate([prewarped * filled[..., None], filled[..., None].astype(np.float32)],
                          axis=2)
    out_h, out_w = view_size
    warped = cv2.warpPerspective(rgba, H, (out_w, out_h), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    alpha = warped[..., -1]
    mask = alpha > 0.5
    # Un-premultiply so the quad's edge and the holes' rims are not darkened.
    rgb = np.where(mask[..., None], warped[..., :-1] / np.maximum(alpha, 1e-6)[..., None], 0)
    return rgb.astype(np.float32), mask
