"""Warp an RGB-D frame to a new camera: the frame as a depth-displaced pixel grid, rasterised.

An RGB-D frame is a relief in the source camera: pixel ``(x, y)`` with camera depth ``z``
is the point ``X = z K^-1 (x, y, 1)``.  Connecting neighbouring pixels into two triangles per
cell of four gives a surface; moved by ``src_to_dst`` and projected with ``K_dst`` it is
rasterised exactly and without holes by :func:`reliefops.ops.raster.rasterize_grid_mesh`
(the ``"mesh"`` engine of :func:`reliefops.render`).  Where neighbouring pixels lie on
different surfaces (a depth discontinuity) the cells between them are *torn*, not drawn: the
target shows a hole, which a disocclusion really is, and its mask says so.

This is McMillan's 3D image warp drawn as a mesh instead of splatted pixel by pixel (as
``cv2.warpFrame`` does, leaving cracks), and forward, so it needs no target depth (as
``kornia.geometry.depth.warp_frame_depth``, a backward warp, does).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from reliefops import _validation as V
from reliefops import budget as _budget
from reliefops import engines
from reliefops.engines import warp_cpu
from reliefops.ops import fetch as _fetch
from reliefops.ops.raster import cell_diagonals, rasterize_grid_mesh
from reliefops.types import RenderResult

__all__ = ["warp_frame", "tear_mask", "rgbd_from_opencv", "pose_from_kornia",
           "METHODS", "FILLS"]

METHODS = ("mesh",)
FILLS = (None, "far_side", "inpaint")
CULLS = ("back", "none")
ENGINES = ("auto", "torch", "compiled", "numba")

# Defaults of the tear rule, chosen on benchmarks/rgbd.py (see docs/rgbd.md): a triangle is
# torn where the source sees it at less than 12 degrees (a wall between two surfaces, along
# the rays: 0.01 % of the pixels drawn across a tear there, 0.78 % at 6 degrees), or where
# its depths differ by more than 4 % of the nearest (a large jump seen at any angle; smooth
# slopes stay whole up to tan(theta) = 0.04 f, 58 degrees at f = 40 pixels).
DEFAULT_MAX_DEPTH_RATIO = 0.04
DEFAULT_MIN_ANGLE_DEG = 12.0
_FILL_ITERATIONS = 256


def warp_frame(
    color: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    src_to_dst: torch.Tensor,
    size: tuple[int, int] | None = None,
    K_dst: torch.Tensor | None = None,
    method: str = "mesh",
    max_depth_ratio: float | None = DEFAULT_MAX_DEPTH_RATIO,
    min_angle_deg: float | None = DEFAULT_MIN_ANGLE_DEG,
    cull: str = "back",
    fill: str | None = None,
    engine: str = "auto",
    extend: bool = True,
) -> RenderResult:
    r"""Re-project an RGB-D frame into another camera, hole-free and torn at discontinuities.

    Convention:
        - Cameras follow OpenCV: ``x_cam`` has +x right, +y down, +z forward; pixel
          ``(col x, row y)`` has its centre at the integer point ``(x, y)``, ``(0, 0)`` the
          centre of the top-left pixel; ``pixel = K x_cam / z``.
        - ``depth`` is camera z (not the distance along the ray), as OpenCV and kornia depth
          maps; 0 or non-finite means "no data" (the pixel is not part of the surface).
        - ``src_to_dst`` maps source camera coordinates to target camera coordinates,
          ``x_dst = R x_src + t`` with ``src_to_dst = [[R, t], [0, 1]]``: OpenCV's ``Rt`` of
          ``cv2.warpFrame``, the inverse of kornia's ``src_trans_dst``.
        - ``coords`` of the result is the *source pixel* ``(x, y)`` (x first) seen at each
          target pixel, in the source's pixel convention above (NaN where empty); colour is
          0 and depth ``+inf`` where empty.

    The surface: pixel ``(x, y)`` with depth ``z > 0`` is the vertex
    ``X = z K^{-1} (x, y, 1)^T``; its target pixel is ``p = K_dst (R X + t)`` divided by its
    third component, the target depth.  Each cell of four neighbouring pixels with data is
    split into two triangles along the diagonal whose depths differ least
    (:func:`reliefops.ops.raster.cell_diagonals`), rasterised with a z-test in the target
    (perspective-correct, conservative: no cracks), with vertices behind the target camera
    clipped at its near plane.  Colour is then fetched bilinearly at ``coords`` from
    ``color`` (``grid_sample``, differentiable in ``color``); the target depth is exact for
    the triangles drawn.

    Tears (:func:`tear_mask`): a triangle with depths ``z_0, z_1, z_2`` is not drawn where
    ``max z / min z - 1 > max_depth_ratio`` or where the source sees it at a grazing angle:
    ``|n . X_c| / (|n| |X_c|) < sin(min_angle_deg)`` with ``n`` its normal and ``X_c`` its
    centroid (the ray to it).  Either rule is switched off by ``None``.

    Back faces: every triangle faces the source camera (it is a depth map); a triangle seen
    from behind in the target is the far side of an opaque surface turned away from it,
    which the target cannot see (what it sees there is a surface the source does not hold).
    ``cull="back"`` (default) drops those, ``"none"`` draws them too (thin two-sided
    surfaces: a sheet seen from behind).  Front-facing triangles have the orientation sign
    ``sign(det K[:2, :2]) sign(det K_dst[:2, :2])`` in the target, so mirrored intrinsics
    (negative focal lengths) cull correctly.

    Args:
        color: ``(B, C, H, W)`` float32/float64 source image (any channel count).
        depth: ``(B, 1, H, W)`` source camera z, same dtype family; ``>= 0`` where finite.
        K: ``(B, 3, 3)`` or ``(3, 3)`` source intrinsics (last row ``0 0 1``).
        src_to_dst: ``(B, 4, 4)`` or ``(4, 4)`` rigid transform, source camera to target
            camera (``R`` orthonormal with ``det R = +1``, last row ``0 0 0 1``).
        size: ``(h, w)`` of the target image (default: the source's ``(H, W)``).
        K_dst: target intrinsics (default ``K``).
        method: ``"mesh"`` (the only method: exact and hole-free).
        max_depth_ratio: relative depth jump above which a triangle is torn (default 0.04;
            ``None``: never by depth).  Between neighbouring pixels a surface at angle
            ``theta`` from the viewing direction has a jump of about ``tan(theta) / f``
            (``f`` the focal length in pixels), so 0.04 keeps smooth surfaces up to 58
            degrees at ``f = 40`` and 85 degrees at ``f = 300``.
        min_angle_deg: grazing angle (degrees, in ``[0, 90)``) between the triangle and the
            source ray below which it is torn (default 12; ``None`` or 0: never by angle).
            Scale-free: it does not depend on the focal length or the depth units.
        cull: ``"back"`` or ``"none"`` (see above).
        fill: ``None`` (default: disocclusions stay holes), ``"far_side"`` (each pixel of
            a torn region that nothing covers takes the source pixel of its farthest
            covered neighbour, grown inward until the region is full: the background
            side of the tear) or ``"inpaint"`` (the same region in-painted in colour by
            ``cv2.inpaint``, Telea, radius 3, not differentiable there; coordinates and
            depth as ``"far_side"``).  The pixels filled are marked in ``result.filled``
            and stay False in ``result.mask``.
        engine: ``"auto"`` (the compiled CPU kernel where :func:`reliefops.engines.select`
            picks it: CPU tensors, no gradient asked of depth or pose; a frame with a vertex
            behind the target camera's near plane goes to the torch rasteriser, which
            clips it), ``"torch"`` or ``"compiled"`` (``"numba"``, its older name: the
            kernel, a ``ValueError`` where it cannot run).
        extend: the surface covers the source pixels' whole footprints: at the borders of
            the data (the image's, and those next to pixels without data) it reaches half a
            pixel beyond the outermost pixel centres, at their depth, reporting (and
            fetching) the border pixel there (default True).  False: it ends at the pixel
            centres, as the vertices of a plain pixel grid do.

    Returns:
        :class:`~reliefops.RenderResult` in the target view: ``color`` ``(B, C, h, w)``,
        ``depth`` ``(B, 1, h, w)`` target camera z, ``mask`` ``(B, 1, h, w)`` bool,
        ``coords`` ``(B, 2, h, w)`` source pixels; ``filled`` ``(B, 1, h, w)`` bool when
        ``fill`` is given (else None).

    Raises:
        ReliefValueError: wrong shapes, negative depth, a singular ``K``, a non-rigid
            ``src_to_dst``, an unknown option.
        ReliefTypeError: non-tensor or integer inputs.

    Example:
        >>> import torch, reliefops as ro
        >>> color = torch.rand(1, 3, 32, 32)
        >>> depth = torch.full((1, 1, 32, 32), 2.0)
        >>> K = torch.tensor([[40., 0, 15.5], [0, 40., 15.5], [0, 0, 1]])
        >>> out = ro.warp_frame(color, depth, K, torch.eye(4))  # identity pose
        >>> bool(out.mask.all()), torch.allclose(out.color, color, atol=1e-5)
        (True, True)
        >>> pose = torch.eye(4); pose[0, 3] = 0.1  # the camera moves 0.1 to the left
        >>> out = ro.warp_frame(color, depth, K, pose)
        >>> round(float(out.coords[0, 0, 16, 16]), 3)  # target x 16 sees source x 14
        14.0
    """
    op = "warp_frame"
    V.check_choice(op, "method", method, METHODS)
    V.check_choice(op, "fill", fill, FILLS)
    V.check_choice(op, "cull", cull, CULLS)
    V.check_choice(op, "engine", engine, ENGINES)
    color = V.check_image(op, "color", color)
    depth = V.check_image(op, "depth", depth, channels=1)
    V.check_same_size(op, "depth", depth, color)
    K = V.check_intrinsics(op, "K", K)
    K_dst = K if K_dst is None else V.check_intrinsics(op, "K_dst", K_dst)
    pose = V.check_rigid(op, "src_to_dst", src_to_dst)
    height, width = color.shape[-2:]
    size = (int(height), int(width)) if size is None else V.check_size(op, "size", size)
    max_depth_ratio = V.check_optional_positive(op, "max_depth_ratio", max_depth_ratio)
    min_angle_deg = V.check_angle(op, "min_angle_deg", min_angle_deg)
    batch = V.check_batch(op, {"color": color.shape[0], "depth": depth.shape[0],
                               "K": K.shape[0], "src_to_dst": pose.shape[0],
                               "K_dst": K_dst.shape[0]})
    dtype = torch.promote_types(color.dtype, depth.dtype)
    device = color.device
    # float64 vertex grid and triangles of the source, z-buffer and outputs of the target
    source_px, target_px = float(batch) * height * width, float(batch) * size[0] * size[1]
    _budget.check_memory(op, 8 * (_budget.WARP_SOURCE_SCALARS * source_px + (
        _budget.WARP_TARGET_SCALARS + color.shape[1]) * target_px),
        f"{batch} frame(s) of {int(height)}x{int(width)} to {size[0]}x{size[1]}")

    found = None
    if _use_kernel(engine, device, depth, K, K_dst, pose):
        # the compiled kernel checks the depth's sign as it reads it
        geometry = _kernel_geometry(K, K_dst, pose)
        depth_np = depth.detach().to(dtype)[:, 0].numpy()
        if fill is None:
            result = _warp_compiled(color, depth, depth_np, geometry, dtype, cull, extend,
                                    max_depth_ratio, min_angle_deg, size, batch, engine)
            if result is not None:
                return result
        else:
            status, buffers = warp_cpu.warp_buffers(
                np.ascontiguousarray(depth_np), *geometry, batch, extend, cull == "none",
                max_depth_ratio, min_angle_deg, True, size)
            _check_kernel_status(op, status, depth)
            if status == warp_cpu.DRAWN:
                found = _kernel_tensors(*buffers)

    if found is None:  # the torch path (any device, gradients in depth and pose, clipping)
        _check_depth_sign(op, depth)
        # -- the vertex grid in the source camera, then in the target ----------------------
        work = torch.float64  # exact enough that the identity pose lands on the pixel centres
        z = V.broadcast_batch(depth, batch).to(work)
        valid = torch.isfinite(z) & (z > 0)
        z = torch.where(valid, z, torch.zeros_like(z))
        z, valid, pos, att = _vertex_grid(z, valid, extend)
        K_src = V.broadcast_batch(K, batch).to(work)
        K_out = V.broadcast_batch(K_dst, batch).to(work)
        T = V.broadcast_batch(pose, batch).to(work)
        scale = float(z.detach().amax()) if z.numel() else 1.0
        near = 1e-6 * (scale if scale > 0 else 1.0)
        front = (torch.sign(torch.linalg.det(K_src[:, :2, :2]))
                 * torch.sign(torch.linalg.det(K_out[:, :2, :2])))
        found = _warp_torch(z, valid, pos, att, K_src, K_out, T, front, cull,
                            max_depth_ratio, min_angle_deg, fill is not None, near, size,
                            "torch" if engine == "torch" else engine)
    values, w_win, mask, gap = found

    filled = None
    if fill is not None:
        # the region a stretched surface would have covered, and nothing covers
        values, w_win, filled = _fill_far_side(values, w_win, mask, gap)

    drawn = mask if filled is None else (mask | filled)
    depth_out = torch.where(drawn, 1.0 / torch.where(drawn, w_win, torch.ones_like(w_win)),
                            torch.full_like(w_win, math.inf)).to(dtype)
    coords = values.to(dtype)
    grid = torch.where(drawn, coords, torch.zeros_like(coords)) + 0.5  # texel convention
    fetched = _fetch.sample_finite(color.to(dtype), grid, "torch", batch)
    color_out = fetched * drawn.to(dtype)
    if fill == "inpaint":
        color_out = _inpaint(color_out, filled)
    coords = torch.where(drawn, coords, torch.full_like(coords, math.nan))
    return RenderResult(color=color_out, depth=depth_out, mask=mask, coords=coords,
                        filled=filled)


def _vertex_grid(z, valid, extend):
    """The vertex grid: ``(z, valid, pos, att)`` with ``pos`` each vertex's source pixel
    ``(x, y)`` and ``att`` the source pixel it reports.  Without ``extend``, the pixel
    centres.  With it, the grid gains a ring (one vertex beyond each image border) and every
    pixel without data next to pixels with data (4-neighbours) becomes a vertex half a pixel
    from them (``0.5`` times the sum of the directions to them), at their mean depth, that
    reports the first of them (left, right, up, down): the surface then covers its pixels'
    whole footprints, to their edges, as a camera's pixels do, instead of stopping at the
    outermost pixel centres."""
    batch, _, height, width = z.shape
    device, work = z.device, z.dtype
    if extend:
        z = torch.nn.functional.pad(z, (1, 1, 1, 1))
        valid = torch.nn.functional.pad(valid, (1, 1, 1, 1))
    off = 1 if extend else 0
    ys, xs = torch.meshgrid(torch.arange(z.shape[2], dtype=work, device=device) - off,
                            torch.arange(z.shape[3], dtype=work, device=device) - off,
                            indexing="ij")
    pos = torch.stack([xs, ys]).expand(batch, 2, *z.shape[2:])
    if not extend:
        return z, valid, pos, pos
    zp = torch.nn.functional.pad(z, (1, 1, 1, 1))
    vp = torch.nn.functional.pad(valid, (1, 1, 1, 1))
    h, w = z.shape[2:]
    # neighbours: left, right, up, down, each (validity, depth, direction)
    shifts = [((1, 0), (-1.0, 0.0)), ((1, 2), (1.0, 0.0)), ((0, 1), (0.0, -1.0)),
              ((2, 1), (0.0, 1.0))]
    count = torch.zeros_like(z)
    depth_sum = torch.zeros_like(z)
    off_x, off_y = torch.zeros_like(z), torch.zeros_like(z)
    first_x = torch.full_like(z, math.nan)
    first_y = torch.full_like(z, math.nan)
    for (r, c), (dx, dy) in shifts:  # four shifted views, not a loop over pixels
        ok = vp[..., r:r + h, c:c + w]
        okf = ok.to(work)
        count = count + okf
        depth_sum = depth_sum + zp[..., r:r + h, c:c + w] * okf
        off_x, off_y = off_x + 0.5 * dx * okf, off_y + 0.5 * dy * okf
        take = ok & torch.isnan(first_x)
        first_x = torch.where(take, xs + dx, first_x)
        first_y = torch.where(take, ys + dy, first_y)
    ext = ~valid & (count > 0)
    z = torch.where(ext, depth_sum / count.clamp_min(1), z)
    pos = torch.where(ext, pos + torch.cat([off_x, off_y], 1), pos)
    att = torch.where(ext, torch.cat([first_x, first_y], 1), pos)
    return z, valid | ext, pos, att


def _use_kernel(engine, device, *tensors) -> bool:
    """Whether the compiled kernel draws this call (:func:`reliefops.engines.select`): CPU
    frames where nothing asks for a gradient of the geometry (the torch path carries
    those); ``engine="torch"`` never, ``"numba"`` whenever it can."""
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    return engines.select("warp_frame", device=device, needs_grad=needs_grad,
                          engine=engine).compiled


def _kernel_geometry(K, K_dst, pose):
    """The compiled kernel's cameras: ``K``, ``K_dst`` and ``src_to_dst`` as float64 NumPy
    arrays (a batch of 1 broadcasts in the kernel, which derives ``K^-1``,
    ``K_dst R K^-1``, ``K_dst t`` and the front-face sign per frame: small matrices, whose
    NumPy or torch calls would cost more than the arithmetic)."""
    return tuple(np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)
                 for x in (K, K_dst, pose))


def _warp_compiled(color, depth, depth_np, geometry, dtype, cull, extend, max_depth_ratio,
                   min_angle_deg, size, batch, engine):
    """The kernel's public outputs as a :class:`RenderResult`, the colour fetched by the
    kernel (bilinear at ``coords``) where :func:`reliefops.engines.select` picks the fused
    fetch (``"warp_color"``: nothing asks for a gradient of the colour), else by
    ``grid_sample`` on the kernel's grid; None where the torch path must draw the frame (a
    vertex behind the near plane)."""
    needs_grad = torch.is_grad_enabled() and color.requires_grad
    fused = engines.select("warp_color", device=color.device, needs_grad=needs_grad,
                           engine=engine).compiled
    color = color.to(dtype)
    color_np = np.ascontiguousarray(color.detach().numpy()) if fused else None
    status, depth_out, coords, mask, color_out, grid = warp_cpu.warp_outputs(
        np.ascontiguousarray(depth_np), color_np, *geometry, batch, extend, cull == "none",
        max_depth_ratio, min_angle_deg, size)
    _check_kernel_status("warp_frame", status, depth)
    if status != warp_cpu.DRAWN:
        return None
    if fused:
        color_out = torch.from_numpy(color_out)
    else:
        color_out = torch.nn.functional.grid_sample(
            V.broadcast_batch(color, batch), torch.from_numpy(grid), mode="bilinear",
            padding_mode="zeros", align_corners=False)
    return RenderResult(color=color_out, depth=torch.from_numpy(depth_out),
                        mask=torch.from_numpy(mask), coords=torch.from_numpy(coords))


def _check_kernel_status(op, status, depth):
    """Raise the depth-sign error where the kernel found a negative depth."""
    if status == warp_cpu.NEGATIVE_DEPTH:
        _check_depth_sign(op, depth)


def _check_depth_sign(op, depth):
    """``depth >= 0`` where finite (0 and non-finite values are "no data")."""
    finite = torch.isfinite(depth)
    if bool((finite & (depth < 0)).any()):
        V.fail(op, "depth", ">= 0 where finite (camera z; 0 or non-finite = no data)",
               f"{int((finite & (depth < 0)).sum())} negative value(s), the lowest "
               f"{float(depth[finite].min()):.4g}", "use depth.clamp_min(0) to drop them")


def _kernel_tensors(best_w, out_x, out_y, gap):
    """The kernel's z-buffer as the torch path's ``(coords, weight, mask, gap)``."""
    mask = torch.from_numpy(best_w > 0)[:, None]
    values = torch.from_numpy(np.stack([out_x, out_y], 1))
    values = torch.where(mask, values, torch.zeros_like(values))
    weight = torch.from_numpy(best_w)[:, None]
    gap = None if gap is None else torch.from_numpy(gap)[:, None]
    return values, weight, mask, gap


def _warp_torch(z, valid, pos, att, K_src, K_out, T, front, cull, max_depth_ratio,
                min_angle_deg, want_gap, near, size, engine):
    """The vertex grid drawn by :func:`rasterize_grid_mesh` (either engine):
    ``(coords, weight, mask, gap)``; differentiable in depth and pose through the weight
    (the target depth)."""
    batch, _, height, width = z.shape
    n = height * width  # explicit sizes: a batch of 0 has no -1 to infer
    pix = torch.cat([pos, torch.ones_like(pos[:, :1])], 1).reshape(batch, 3, n)
    rays = torch.linalg.solve(K_src, pix)  # K^-1 (x, y, 1), z = 1
    points = rays * z.reshape(batch, 1, n)  # (B, 3, H*W) source camera coordinates
    homogeneous = K_out @ (T[:, :3, :3] @ points + T[:, :3, 3:])
    z_dst = homogeneous[:, 2:3]
    in_front = z_dst > near
    safe = torch.where(in_front, z_dst, torch.ones_like(z_dst))
    positions = torch.where(in_front, homogeneous[:, :2] / safe, torch.zeros_like(safe))
    # w = 1/z in front; behind, any nonzero weight (see rasterize_grid_mesh)
    weight = torch.where(in_front, 1.0 / safe, -1.0 / torch.clamp(z_dst, max=-near))
    weight = torch.where(valid.reshape(batch, 1, n), weight, torch.zeros_like(weight))
    positions, weight, homogeneous, points = (
        x.reshape(batch, x.shape[1], height, width)
        for x in (positions, weight, homogeneous, points))

    diagonal = cell_diagonals(z, valid)
    torn = _tears(points.detach(), valid, diagonal, max_depth_ratio, min_angle_deg)
    attributes = att

    def draw(sign, drop):
        return rasterize_grid_mesh(positions, weight, valid, attributes, size, sign,
                                   engine=engine, diagonal=diagonal, homogeneous=homogeneous,
                                   near=near, drop=drop)

    values, w_win, mask = draw(front, torn)
    if cull == "none":
        values_b, w_b, mask_b = draw(-front, torn)
        back_wins = mask_b & (~mask | (w_b > w_win))
        values = torch.where(back_wins, values_b, values)
        w_win = torch.where(back_wins, w_b, w_win)
        mask = mask | mask_b
    gap = None
    if want_gap:
        gap = draw(front, ~torn)[1]
        if cull == "none":
            gap = torch.maximum(gap, draw(-front, ~torn)[1])
    return values, w_win, mask, gap


def tear_mask(depth: torch.Tensor, K: torch.Tensor,
              max_depth_ratio: float | None = DEFAULT_MAX_DEPTH_RATIO,
              min_angle_deg: float | None = DEFAULT_MIN_ANGLE_DEG) -> torch.Tensor:
    """Which triangles of an RGB-D frame's pixel grid :func:`warp_frame` tears.

    Args:
        depth: ``(B, 1, H, W)`` camera z (0 / non-finite = no data).
        K: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics.
        max_depth_ratio, min_angle_deg: the rule (see :func:`warp_frame`).

    Returns:
        ``(B, H-1, W-1, 2)`` bool, True for triangle ``k`` of cell ``(i, j)`` when it is torn
        (its vertices all have data and the rule rejects it); the triangles are those of
        :func:`reliefops.ops.raster.rasterize_grid_mesh` with the split of
        :func:`reliefops.ops.raster.cell_diagonals` on the depths.

    Example:
        >>> depth = torch.ones(1, 1, 2, 3); depth[..., 2] = 2.0  # a step between columns 1, 2
        >>> K = torch.tensor([[10., 0, 1], [0, 10., 0.5], [0, 0, 1]])
        >>> tear_mask(depth, K)[0, 0].tolist()
        [[False, False], [True, True]]
    """
    op = "tear_mask"
    depth = V.check_image(op, "depth", depth, channels=1)
    K = V.check_intrinsics(op, "K", K)
    max_depth_ratio = V.check_optional_positive(op, "max_depth_ratio", max_depth_ratio)
    min_angle_deg = V.check_angle(op, "min_angle_deg", min_angle_deg)
    batch = V.check_batch(op, {"depth": depth.shape[0], "K": K.shape[0]})
    height, width = depth.shape[-2:]
    z = V.broadcast_batch(depth, batch).double()
    valid = torch.isfinite(z) & (z > 0)
    z = torch.where(valid, z, torch.zeros_like(z))
    ys, xs = torch.meshgrid(torch.arange(height, dtype=z.dtype, device=z.device),
                            torch.arange(width, dtype=z.dtype, device=z.device), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(1, 3, -1).expand(batch, -1, -1)
    rays = torch.linalg.solve(V.broadcast_batch(K, batch).double(), pix)
    points = (rays * z.reshape(batch, 1, -1)).reshape(batch, 3, height, width)
    return _tears(points, valid, cell_diagonals(z, valid), max_depth_ratio, min_angle_deg)


def _tears(points, valid, diagonal, max_depth_ratio, min_angle_deg) -> torch.Tensor:
    """``(B, Hv-1, Wv-1, 2)`` bool: the triangles the rule tears (see :func:`warp_frame`).
    ``points`` ``(B, 3, Hv, Wv)`` in the source camera, ``diagonal`` the cells' splits."""
    a, b = points[..., :-1, :-1], points[..., :-1, 1:]
    c, d = points[..., 1:, :-1], points[..., 1:, 1:]
    ad = diagonal[:, None]
    # rasterize_grid_mesh's triangles: along A-D (A, B, D), (A, D, C); else (A, B, C), (D, C, B)
    tri0 = (a, b, torch.where(ad, d, c))
    tri1 = (torch.where(ad, a, d), torch.where(ad, d, c), torch.where(ad, c, b))
    shape = (points.shape[0], points.shape[2] - 1, points.shape[3] - 1)
    torn = torch.zeros(*shape, 2, dtype=torch.bool, device=points.device)
    if max_depth_ratio is None and min_angle_deg is None:
        return torn
    out = []
    for p0, p1, p2 in (tri0, tri1):
        bad = torch.zeros(shape, dtype=torch.bool, device=points.device)
        if max_depth_ratio is not None:
            zs = torch.stack([p0[:, 2], p1[:, 2], p2[:, 2]])
            lo = zs.amin(0)
            bad = bad | (zs.amax(0) > (1.0 + max_depth_ratio) * lo)
        if min_angle_deg is not None:
            n = torch.linalg.cross(p1 - p0, p2 - p0, dim=1)
            centroid = (p0 + p1 + p2) / 3.0
            cos = (n * centroid).sum(1).abs()
            bad = bad | (cos < math.sin(math.radians(min_angle_deg))
                         * n.norm(dim=1) * centroid.norm(dim=1))
        out.append(bad)
    return torch.stack(out, -1)


def _fill_far_side(values, weight, mask, sheet):
    """Grow the far side of each tear into the hole it leaves: the pixels nothing covers
    where a torn triangle would (``sheet`` > 0: the nearest torn triangle's ``1/z``), each
    taking the attributes and weight of its farthest (smallest weight = largest depth)
    known 8-neighbour, when that one lies behind the torn sheet (the near side never
    grows), one ring a round until the hole is full (at most ``_FILL_ITERATIONS``)."""
    hole = (sheet > 0) & ~mask
    filled = torch.zeros_like(mask)
    known = mask.clone()
    values, weight = values.clone(), weight.clone()
    batch, channels, height, width = values.shape
    for _ in range(_FILL_ITERATIONS):  # rounds of a dilation, not a loop over pixels
        todo = hole & ~known
        if not bool(todo.any()):
            break
        # farthest neighbour = the smallest positive weight: max-pool of -weight (known only)
        key = torch.where(known, -weight, torch.full_like(weight, -math.inf))
        best, index = torch.nn.functional.max_pool2d(key, 3, stride=1, padding=1,
                                                     return_indices=True)
        # -best is the neighbour's 1/z: behind the sheet where it is smaller than the sheet's
        grow = todo & torch.isfinite(best) & (-best <= sheet * (1 + 1e-9))
        if not bool(grow.any()):
            break
        flat = index.reshape(batch, 1, -1)
        new_values = values.reshape(batch, channels, -1).gather(
            2, flat.expand(-1, channels, -1)).reshape(values.shape)
        new_weight = weight.reshape(batch, 1, -1).gather(2, flat).reshape(weight.shape)
        values = torch.where(grow, new_values, values)
        weight = torch.where(grow, new_weight, weight)
        known = known | grow
        filled = filled | grow
    return values, weight, filled


def _inpaint(color, filled):
    """``cv2.inpaint`` (Telea, radius 3) of the colour where ``filled``; one call per image
    and channel at the OpenCV boundary (it has no batched form)."""
    if not bool(filled.any()):
        return color
    images = color.detach().cpu().to(torch.float32).numpy()  # (B, C, h, w)
    holes = filled[:, 0].cpu().numpy().astype(np.uint8)
    # float images are in-painted one channel at a time (OpenCV's float inpaint is 1-channel)
    out = np.stack([np.stack([cv2.inpaint(np.ascontiguousarray(channel), hole, 3,
                                          cv2.INPAINT_TELEA) for channel in img])
                    for img, hole in zip(images, holes, strict=True)])
    painted = torch.from_numpy(out).to(color)
    return torch.where(filled, painted, color)


# -- interop -----------------------------------------------------------------------------------

def rgbd_from_opencv(image, depth, K, Rt=None, depth_scale: float = 1e-3, bgr: bool = True,
                     dtype=torch.float32):
    """OpenCV RGB-D inputs as :func:`warp_frame`'s tensors.

    Args:
        image: ``H x W x 3`` uint8 (``/ 255``), uint16 (``/ 65535``) or float array, BGR when
            ``bgr`` (OpenCV's order; returned as RGB), or ``H x W`` grey.
        depth: ``H x W`` depth map: uint16 in sensor units (times ``depth_scale``: the
            default ``1e-3`` turns millimetres into metres; 0 = no data) or float camera z.
        K: ``3 x 3`` camera matrix.
        Rt: optional ``4 x 4`` source-to-target transform (``cv2.warpFrame``'s ``Rt``).
        depth_scale: metres (or any unit) per integer depth step.
        bgr: whether ``image`` is in OpenCV's BGR order.
        dtype: the tensors' float dtype.

    Returns:
        ``(color, depth, K)`` or, with ``Rt``, ``(color, depth, K, src_to_dst)``: ``(1, C, H,
        W)``, ``(1, 1, H, W)``, ``(1, 3, 3)``, ``(1, 4, 4)``.

    Example:
        >>> import numpy as np
        >>> img = np.zeros((4, 5, 3), np.uint8); img[..., 0] = 255  # blue in BGR
        >>> depth_mm = np.full((4, 5), 1500, np.uint16)
        >>> color, depth, K = rgbd_from_opencv(img, depth_mm, np.eye(3))
        >>> color[0, :, 0, 0].tolist(), float(depth[0, 0, 0, 0])
        ([0.0, 0.0, 1.0], 1.5)
    """
    op = "rgbd_from_opencv"
    image = np.asarray(image)
    depth = np.asarray(depth)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3:
        V.fail(op, "image", "an H x W x C (or H x W) array", f"shape {image.shape}")
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or depth.shape != image.shape[:2]:
        V.fail(op, "depth", f"an H x W array of shape {image.shape[:2]} like `image`",
               f"shape {depth.shape}")
    if image.dtype == np.uint8:
        img = image.astype(np.float64) / 255.0
    elif image.dtype == np.uint16:
        img = image.astype(np.float64) / 65535.0
    elif np.issubdtype(image.dtype, np.floating):
        img = image.astype(np.float64)
    else:
        V.fail(op, "image", "uint8, uint16 or float", f"dtype {image.dtype}",
               kind=V.ReliefTypeError)
    if bgr and img.shape[-1] >= 3:
        img = np.concatenate([img[..., 2::-1], img[..., 3:]], axis=-1)
    if np.issubdtype(depth.dtype, np.integer):
        z = depth.astype(np.float64) * float(depth_scale)
    elif np.issubdtype(depth.dtype, np.floating):
        z = depth.astype(np.float64)
    else:
        V.fail(op, "depth", "an integer or float array", f"dtype {depth.dtype}",
               kind=V.ReliefTypeError)
    color = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].to(dtype)
    z_t = torch.from_numpy(np.ascontiguousarray(z))[None, None].to(dtype)
    K_t = torch.as_tensor(np.asarray(K, dtype=np.float64)).reshape(1, 3, 3).to(dtype)
    if Rt is None:
        return color, z_t, K_t
    Rt_t = torch.as_tensor(np.asarray(Rt, dtype=np.float64)).reshape(1, 4, 4).to(dtype)
    return color, z_t, K_t, Rt_t


def pose_from_kornia(src, dst):
    """``(K, src_to_dst, K_dst, size)`` for :func:`warp_frame` from two
    ``kornia.geometry.camera.PinholeCamera`` (world-to-camera extrinsics, as kornia's):
    ``src_to_dst = E_dst E_src^-1``; ``size`` is the target's ``(height, width)``.

    Example:
        >>> from kornia.geometry.camera import PinholeCamera
        >>> I = torch.eye(4)[None]
        >>> cam = PinholeCamera(I, I, torch.tensor([4.]), torch.tensor([6.]))
        >>> K, pose, K_dst, size = pose_from_kornia(cam, cam)
        >>> torch.equal(pose, I), size
        (True, (4, 6))
    """
    K = src.intrinsics[:, :3, :3]
    K_dst = dst.intrinsics[:, :3, :3]
    pose = dst.extrinsics @ torch.linalg.inv(src.extrinsics)
    size = (int(dst.height.reshape(-1)[0]), int(dst.width.reshape(-1)[0]))
    return K, pose, K_dst, size


# -- checks ------------------------------------------------------------------------------------
