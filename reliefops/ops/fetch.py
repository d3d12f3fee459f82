"""View rays through the base plane and the offset-texture fetch.

The final step of relief texture mapping is ordinary perspective texture mapping: each target
pixel's ray meets the base plane at ``P``; the offset map there says which source texel is
seen; one bilinear fetch per attribute (colour, normals, anything per texel) then reads it.
Two fetch backends agree to float32 rounding: ``grid_sample`` (``"torch"``, differentiable)
and ``cv2.remap`` with ``INTER_LINEAR | WARP_RELATIVE_MAP`` (``"opencv"``).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops._cache import TensorCache
from reliefops.ops.prewarp import OffsetMap, _plane_basis, frame_coordinates
from reliefops.types import Camera, ReliefFrame

__all__ = [
    "BACKENDS",
    "pixel_rays",
    "plane_intersections",
    "project_points",
    "sample_texels",
    "fetch_offset",
    "sample_offset_map",
]

BACKENDS = ("torch", "opencv")

# Two neighbouring cells of an offset map belong to one continuous surface when their source
# texels are at most this far apart (texels, per axis); farther apart, the cells straddle an
# occlusion edge and must not be blended (a blend would fetch the hidden texels in between).
_CONTINUITY_TEXELS = 2.5


def pixel_rays(camera: Camera, dtype=None, device=None) -> torch.Tensor:
    """World-space ray directions of every pixel, scaled to unit camera depth.

    Convention:
        Pixel ``(row y, col x)`` is the integer point ``(x, y)`` of OpenCV's image plane;
        the ray is ``R^T K^-1 (x, y, 1)``, so a point at camera depth ``z`` on it is
        ``C + z * ray``.

    Returns:
        ``(B, 3, h, w)`` directions.
    """
    dtype = dtype or camera.K.dtype
    height, width = camera.size
    K_inv = torch.linalg.inv(camera.K.double())
    M = (camera.R.double().transpose(-1, -2) @ K_inv).to(dtype)  # (B, 3, 3)
    if device is not None:
        M = M.to(device)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype, device=M.device),
                            torch.arange(width, dtype=dtype, device=M.device), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)])  # (3, h, w)
    return torch.einsum("bij,jhw->bihw", M, pix)


def plane_intersections(frame: ReliefFrame, camera: Camera, tex_size: tuple[int, int]
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each pixel's ray meets the texture's base plane.

    Convention:
        Returns texel coordinates ``(u, v)`` on the base plane (``u`` first) and the camera
        depth ``z(P)`` of that point; rays parallel to the plane or meeting it behind the
        camera do not hit (``hit`` False, ``P = 0``, ``z = inf``).

    Args:
        frame: batch ``B`` or 1.
        camera: batch ``B`` or 1.
        tex_size: ``(H, W)`` in texels.

    Returns:
        ``(P, z_plane, hit)``: ``(B, 2, h, w)``, ``(B, 1, h, w)`` and ``(B, 1, h, w)`` bool.
    """
    batch = V.check_batch("plane_intersections", {"frame": frame.batch, "camera": camera.batch})
    dtype = frame.origin.dtype
    frame, camera = frame.expand(batch), camera.expand(batch)
    eye = frame_coordinates(frame, camera.center.to(dtype), tex_size).double()
    basis_inv = torch.linalg.inv(_plane_basis(frame, tex_size).double())
    K_inv = torch.linalg.inv(camera.K.double())
    # Ray direction of pixel (x, y) in frame coordinates: M @ (x, y, 1).
    M = basis_inv @ camera.R.double().transpose(-1, -2) @ K_inv
    height, width = camera.size
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                            torch.arange(width, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)]).to(M.device)
    delta = torch.einsum("bij,jhw->bihw", M, pix)
    h = eye[:, 2, None, None]
    dh = delta[:, 2]
    safe = torch.where(dh != 0, dh, torch.ones_like(dh))
    s = torch.where(dh != 0, -h / safe, torch.full_like(dh, -1.0))
    hit = (s > 0) & torch.isfinite(s)
    s = torch.where(hit, s, torch.zeros_like(s))
    P = torch.stack([eye[:, 0, None, None] + s * delta[:, 0],
                     eye[:, 1, None, None] + s * delta[:, 1]], dim=1)
    P = torch.where(hit[:, None], P, torch.zeros_like(P))
    z = torch.where(hit, s, torch.full_like(s, float("inf")))
    return P.to(dtype), z[:, None].to(dtype), hit[:, None]


def project_points(points: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points ``(B, 3, ...)`` to pixels ``(B, 2, ...)`` (x first) and depth
    ``(B, 1, ...)``: ``x_cam = R X + t``, ``pixel = (K x_cam)_xy / z``.  Points at or behind
    the camera (``z <= 0``) get pixel 0 (test ``z > 0``)."""
    batch = points.shape[0]
    camera = camera.expand(batch) if camera.batch == 1 else camera
    shape = points.shape
    flat = points.reshape(batch, 3, -1)
    R, t, K = (x.to(points.dtype) for x in (camera.R, camera.t, camera.K))
    cam_pts = R @ flat + t[..., None]
    z = cam_pts[:, 2:3]
    safe = torch.where(z > 0, z, torch.ones_like(z))
    pix = (K[:, :2] @ cam_pts) / safe
    pix = torch.where(z > 0, pix, torch.zeros_like(pix))
    return pix.reshape(batch, 2, *shape[2:]), z.reshape(batch, 1, *shape[2:])


def sample_texels(image: torch.Tensor, coords: torch.Tensor, backend: str = "torch"
                  ) -> torch.Tensor:
    """Bilinear, border-clamped fetch of a texel image at texel coordinates.

    Convention:
        ``image`` is ``(B, C, H, W)`` with texel ``(row i, col j)`` centred at
        ``(u, v) = (j + 0.5, i + 0.5)``; ``coords`` are ``(B, 2, h, w)`` absolute texel
        coordinates, channel 0 = ``u`` (along width), channel 1 = ``v``.  Outside the
        texel centres the edge texels are repeated (``padding_mode="border"``,
        ``cv2.BORDER_REPLICATE``).  NaN coordinates fetch 0.

    Args:
        image: ``(B, C, H, W)`` float, batch ``B`` or 1.
        coords: ``(B, 2, h, w)``, batch ``B`` or 1.
        backend: ``"torch"`` (``grid_sample``, differentiable in ``image``) or ``"opencv"``
            (``cv2.remap`` with ``INTER_LINEAR | WARP_RELATIVE_MAP``, not differentiable).

    Returns:
        ``(B, C, h, w)`` in the image's dtype and device.

    Example:
        >>> img = torch.arange(4.).reshape(1, 1, 2, 2)
        >>> sample_texels(img, torch.tensor([1.0, 1.0]).reshape(1, 2, 1, 1))
        tensor([[[[1.5000]]]])
    """
    op = "sample_texels"
    V.check_choice(op, "backend", backend, BACKENDS)
    V.check_image(op, "image", image)
    V.check_nonempty_image(op, "image", image)  # no texel to sample
    V.check_image(op, "coords", coords, channels=2)
    batch = V.check_batch(op, {"image": image.shape[0], "coords": coords.shape[0]})
    empty = torch.isnan(coords).any(dim=1, keepdim=True)
    coords = torch.where(empty, torch.zeros_like(coords), coords)
    out = sample_finite(image, coords, backend, batch)
    if bool(empty.any()):
        out = torch.where(V.broadcast_batch(empty, batch), torch.zeros_like(out), out)
    return out


def sample_finite(image: torch.Tensor, coords: torch.Tensor, backend: str, batch: int
                  ) -> torch.Tensor:
    """:func:`sample_texels` without the checks and the NaN handling, for callers that
    already hold validated, finite coordinates and mask the result themselves (render)."""
    if backend == "torch":
        return _sample_torch(V.broadcast_batch(image, batch),
                             V.broadcast_batch(coords, batch).to(image.dtype))
    return _sample_opencv(image, coords, batch)


def _sample_torch(image: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    height, width = image.shape[-2:]
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=coords.dtype, device=coords.device)
    grid = coords.permute(0, 2, 3, 1) * scale - 1.0
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border",
                         align_corners=False)


def _remap_groups(channels: int) -> list[tuple[int, int]]:
    """Channel ranges of at most 4 channels, none of exactly 2: OpenCV 5 interpolates float
    maps exactly for 1-, 3- and 4-channel float32 images, but a 2-channel one takes the
    1/32 fixed-point weights (errors of 1e-2, measured)."""
    groups = [(c0, min(c0 + 4, channels)) for c0 in range(0, channels, 4)]
    if groups and groups[-1][1] - groups[-1][0] == 2:
        c0 = groups.pop()[0]
        groups += [(c0, c0 + 1), (c0 + 1, c0 + 2)]
    return groups


def _sample_opencv(image: torch.Tensor, coords: torch.Tensor, batch: int) -> torch.Tensor:
    """``cv2.remap`` with ``INTER_LINEAR | WARP_RELATIVE_MAP``, minding OpenCV's quirks.

    OpenCV 5 interpolates float maps exactly only for float32 images of 1, 3 or 4 channels
    (others fall back to 1/32 fixed-point weights), it has no batch axis, and it adds a
    relative map to the absolute destination row in float32.  So: one call per batch item
    (rows stay small, below SHRT_MAX), channels in groups of 1, 3 or 4
    (:func:`_remap_groups`), and float64 images as a float32 high part plus a float32
    remainder, summed back in float64.
    """
    _, channels, height, width = image.shape
    out_h, out_w = coords.shape[-2:]
    dtype = image.dtype
    if batch == 0 or channels == 0 or out_h == 0 or out_w == 0:  # cv2.remap rejects empties
        return image.new_zeros(batch, channels, out_h, out_w)
    flags = cv2.INTER_LINEAR | cv2.WARP_RELATIVE_MAP
    # Border clamp first (texel centres u - 0.5 in [0, W - 1]), the replicate border of
    # grid_sample; the relative map is source pixel minus destination pixel.  float32
    # images take float32 maps (the offsets are small: a float32 relative map is what
    # OpenCV adds to the destination pixel anyway); float64 ones float64 arithmetic first.
    work = torch.float64 if dtype == torch.float64 else torch.float32
    c = V.broadcast_batch(coords, batch).detach().to("cpu", work).numpy()
    xs = np.arange(out_w, dtype=c.dtype)[None, None, :]
    ys = np.arange(out_h, dtype=c.dtype)[None, :, None]
    map_x = (np.clip(c[:, 0] - 0.5, 0, width - 1) - xs).astype(np.float32)
    map_y = (np.clip(c[:, 1] - 0.5, 0, height - 1) - ys).astype(np.float32)
    if dtype != torch.float64:
        # .to returns the image itself when it already is a float32 CPU tensor, so a static
        # texture's channels-last copy is found in the cache
        out = _remap_items(image.to("cpu", work), map_x, map_y, flags, cv2.BORDER_REPLICATE)
        return out.to(device=image.device, dtype=dtype)
    src = image.detach().to("cpu", work).permute(0, 2, 3, 1).numpy()  # (Bi, H, W, C)
    parts = [src.astype(np.float32)]
    parts.append((src - parts[0].astype(np.float64)).astype(np.float32))
    out = np.zeros((batch, out_h, out_w, channels), dtype=np.float64)
    # OpenCV has no batched remap: this loop is over the calls OpenCV needs, at its boundary.
    for b in range(batch):
        item = 0 if src.shape[0] == 1 else b
        for part in parts:
            for c0, c1 in _remap_groups(channels):
                chunk = np.ascontiguousarray(part[item, :, :, c0:c1])
                res = cv2.remap(chunk, map_x[b], map_y[b], flags,
                                borderMode=cv2.BORDER_REPLICATE)
                out[b, :, :, c0:c1] += res.reshape(out_h, out_w, -1)
    return torch.from_numpy(out).permute(0, 3, 1, 2).to(device=image.device, dtype=dtype)


_CHANNELS_LAST_CACHE = TensorCache(4)
# Larger images are converted on every call rather than kept twice in memory.
_CHANNELS_LAST_CACHE_BYTES = 64 << 20


def _channels_last(image: torch.Tensor) -> list:
    """Per batch item, the image's channel groups (:func:`_remap_groups`) as contiguous
    ``(H, W, c)`` float32 arrays, the layout ``cv2.remap`` takes.  Cached (a few entries,
    by identity and in-place version, through a weak reference): a static texture seen from
    many cameras is converted once, and the conversion costs as much as the remap."""
    groups = _CHANNELS_LAST_CACHE.get(image)
    if groups is not None:
        return groups
    hwc = image.detach().permute(0, 2, 3, 1).numpy()
    groups = [[np.ascontiguousarray(item[:, :, c0:c1]) for c0, c1 in
               _remap_groups(image.shape[1])] for item in hwc]
    if image.numel() * image.element_size() <= _CHANNELS_LAST_CACHE_BYTES:
        _CHANNELS_LAST_CACHE.put(image, groups)
    return groups


def _remap_items(image: torch.Tensor, map_x: np.ndarray, map_y: np.ndarray, flags: int,
                 border: int) -> torch.Tensor:
    """``(B, C, h, w)`` float32: one ``cv2.remap`` per batch item (OpenCV has no batch axis)
    and channel group of the float32 CPU ``image`` (``(B, C, H, W)`` or batch 1), with the
    ``(B, h, w)`` maps, a zero border value, written straight into the channel-first
    result."""
    batch, out_h, out_w = map_x.shape
    channels = image.shape[1]
    items = _channels_last(image)
    out = np.empty((batch, channels, out_h, out_w), dtype=np.float32)
    for b in range(batch):
        item = items[0 if len(items) == 1 else b]
        for (c0, c1), chunk in zip(_remap_groups(channels), item, strict=True):
            res = cv2.remap(chunk, map_x[b], map_y[b], flags, borderMode=border,
                            borderValue=0)
            # OpenCV drops the channel axis of single-channel images.
            out[b, c0:c1] = res.reshape(out_h, out_w, -1).transpose(2, 0, 1)
    return torch.from_numpy(out)


def remap_on_grid(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``cv2.remap`` through a ``grid_sample`` grid whose points are clamped to the texel
    centres where covered and far outside where empty (the CPU mesh kernel's grid): float32,
    channels in groups of 1, 3 or 4 (:func:`_remap_groups`),
    absolute float32 maps (exact for views below 2^16 pixels: OpenCV 5 interpolates float
    maps exactly), ``BORDER_CONSTANT`` 0 where empty, so no separate mask.  Same values as
    :func:`sample_texels` with ``backend="opencv"`` there, to float32 rounding.

    Args:
        image: ``(B, C, H, W)`` float32 (batch ``B`` or 1), on the CPU.
        grid: ``(B, h, w, 2)`` float32, ``align_corners=False`` normalised.

    Returns:
        ``(B, C, h, w)`` float32.
    """
    batch, out_h, out_w = grid.shape[:3]
    _, channels, height, width = image.shape
    if batch == 0 or channels == 0 or out_h == 0 or out_w == 0:
        return image.new_zeros(batch, channels, out_h, out_w)
    g = grid.detach().numpy()
    # grid_sample's unnormalisation: pixel x = ((g + 1) W - 1) / 2
    map_x = np.ascontiguousarray(g[..., 0] * (0.5 * width) + (0.5 * width - 0.5),
                                 dtype=np.float32)
    map_y = np.ascontiguousarray(g[..., 1] * (0.5 * height) + (0.5 * height - 0.5),
                                 dtype=np.float32)
    return _remap_items(image, map_x, map_y, cv2.INTER_LINEAR, cv2.BORDER_CONSTANT)


def fetch_offset(image: torch.Tensor, offset_map: OffsetMap, backend: str = "torch"
                 ) -> torch.Tensor:
    """The seed's offset-texture fetch (OFFSET_TEXTURE_2D): the pre-warped image.

    ``prewarped(p) = image(p + offset(p))`` at every cell ``p`` of the offset map, bilinear,
    0 where the map is empty.  One offset map fetches colour, normals, or any texel image.

    Convention:
        See :class:`reliefops.ops.prewarp.OffsetMap`.  Without margin (``origin = (0, 0)``)
        the offsets are exactly OpenCV's relative map in texel units:
        ``cv2.remap(img, off_u, off_v, INTER_LINEAR | WARP_RELATIVE_MAP)``.

    Args:
        image: ``(B, C, H, W)`` texel image.
        offset_map: from :func:`reliefops.ops.prewarp.offset_map`.
        backend: ``"torch"`` or ``"opencv"``.

    Returns:
        ``(B, C, Ho, Wo)``.
    """
    _check_offset_map("fetch_offset", offset_map)
    return sample_texels(image, offset_map.source(), backend)


def _check_offset_map(op: str, offset_map: object) -> None:
    if not isinstance(offset_map, OffsetMap):
        V.fail(op, "offset_map", "a reliefops.OffsetMap", type(offset_map).__name__,
               "build one with reliefops.offset_map(tex, frame, camera_center)",
               V.ReliefTypeError)


def sample_offset_map(offset_map: OffsetMap, positions: torch.Tensor,
                      tex_size: tuple[int, int] | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Read an offset map at arbitrary plane positions, without blending across edges.

    The offset map is bilinear-interpolated where its four neighbouring cells belong to one
    continuous surface; across an occlusion edge (neighbouring sources more than 2.5 texels
    apart) only the cells on the side of the cell that contains the position are blended, so
    the fetch never reads the hidden texels between a foreground and a background.

    Convention:
        ``positions`` are ``(B, 2, h, w)`` base-plane texel coordinates (``u`` first);
        a position is covered when at least half of its bilinear footprint (the weights of
        its four neighbouring cell centres) is; the surface it sees is that of its heaviest
        covered neighbour.  Given ``tex_size`` ``(H, W)``, the quad's own border is cut where
        the source crosses it rather than at the nearest half cell: a position whose source
        falls outside ``[0, W] x [0, H]`` is empty, and within a texel of the border any
        covered neighbour covers it.  The edge is then placed to within a cell times the
        map's local stretch (``|1 - (h - d) / h|`` for a plateau at ``d``: hundredths of a
        texel for ordinary relief), the error of carrying the nearest cell's offset.

    Returns:
        ``(source, displacement, mask)``: ``(B, 2, h, w)`` source texel coordinates
        ``position + offset`` (NaN where empty), ``(B, 1, h, w)`` displacement seen and the
        ``(B, 1, h, w)`` bool mask.
    """
    _check_offset_map("sample_offset_map", offset_map)
    V.check_image("sample_offset_map", "positions", positions, channels=2)
    batch = V.check_batch("sample_offset_map", {"offset_map": offset_map.offsets.shape[0],
                                                "positions": positions.shape[0]})
    offsets = V.broadcast_batch(offset_map.offsets, batch)
    mask = V.broadcast_batch(offset_map.mask, batch)
    disp = V.broadcast_batch(offset_map.displacement, batch)
    positions = V.broadcast_batch(positions, batch).to(offsets.dtype)
    ho, wo = offset_map.size
    u0, v0 = offset_map.origin
    gx = positions[:, 0] - u0 - 0.5
    gy = positions[:, 1] - v0 - 0.5
    x0, y0 = torch.floor(gx), torch.floor(gy)
    fx, fy = gx - x0, gy - y0
    # The four neighbouring cells at once: (B, 4, h, w) indices and bilinear weights.
    xi = x0.long()[:, None] + torch.tensor([0, 1, 0, 1], device=gx.device)[None, :, None, None]
    yi = y0.long()[:, None] + torch.tensor([0, 0, 1, 1], device=gx.device)[None, :, None, None]
    wx = torch.stack([1 - fx, fx, 1 - fx, fx], dim=1)
    wy = torch.stack([1 - fy, 1 - fy, fy, fy], dim=1)
    weights = wx * wy
    inside = (xi >= 0) & (xi < wo) & (yi >= 0) & (yi < ho)
    lin = (yi.clamp(0, ho - 1) * wo + xi.clamp(0, wo - 1)).flatten(1)
    valid = inside & torch.gather(mask.flatten(1), 1, lin).reshape(xi.shape)
    off_u = torch.gather(offsets[:, 0].flatten(1), 1, lin).reshape(xi.shape)
    off_v = torch.gather(offsets[:, 1].flatten(1), 1, lin).reshape(xi.shape)
    disp_k = torch.gather(disp[:, 0].flatten(1), 1, lin).reshape(xi.shape)
    src_u = off_u + (xi + u0).to(offsets.dtype) + 0.5
    src_v = off_v + (yi + v0).to(offsets.dtype) + 0.5
    # A position is covered when at least half of its bilinear footprint is (a silhouette
    # as sharp as the map allows); the reference surface is its heaviest covered cell.
    valid_w = weights * valid
    covered = valid_w.sum(1) >= 0.5
    ref = valid_w.argmax(dim=1, keepdim=True)
    ref_u = torch.gather(src_u, 1, ref)
    ref_v = torch.gather(src_v, 1, ref)
    close = ((src_u - ref_u).abs() <= _CONTINUITY_TEXELS) & (
        (src_v - ref_v).abs() <= _CONTINUITY_TEXELS)
    wk = valid_w * close
    total_w = wk.sum(1)
    safe_w = torch.where(total_w > 0, total_w, torch.ones_like(total_w))
    acc_off = torch.stack([(wk * off_u).sum(1), (wk * off_v).sum(1)], dim=1)
    source = positions + acc_off / safe_w[:, None]
    if tex_size is not None:
        height, width = V.check_size("sample_offset_map", "tex_size", tex_size)
        ref_u, ref_v = ref_u[:, 0], ref_v[:, 0]
        near_border = ((ref_u <= 1.0) | (ref_u >= width - 1.0) | (ref_v <= 1.0)
                       | (ref_v >= height - 1.0))
        covered = torch.where(near_border, valid_w.sum(1) > 0, covered)
        su, sv = source[:, 0], source[:, 1]
        covered = covered & (su >= 0) & (su <= width) & (sv >= 0) & (sv <= height)
    mask_out = covered & (total_w > 0)
    source = torch.where(mask_out[:, None], source, torch.full_like(source, float("nan")))
    displacement = torch.where(mask_out, (wk * disp_k).sum(1) / safe_w,
                               torch.zeros_like(total_w))
    return source, displacement[:, None], mask_out[:, None]
