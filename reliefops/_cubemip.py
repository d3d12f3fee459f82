"""Filtered cube-map lookups: a seamless mip pyramid, level of detail from the footprint of
the looked-up direction across a pixel, and roughness-prefiltered (glossy) environments.

Convention:
    Faces are ``(B, 6, C, S, S)`` in the layout of :mod:`reliefops.ops.cubemap`.  Level ``k``
    of the pyramid has faces of ``S_k = max(1, S // 2^k)`` texels, each the area average of
    the level above (``F.interpolate(mode="area")``: 2 x 2 texels for even sizes); levels
    run down to ``1 x 1``, so ``L = floor(log2 S) + 1`` levels.  Every level is sampled
    through the one-texel ring of :func:`reliefops.ops.cubemap.pad_faces`: bilinear, and
    continuous across face edges and corners at every level.

    The level of detail of a lookup follows OpenGL's isotropic rule on the selected face:
    with ``u = sc / |ma|``, ``v = tc / |ma|`` the face coordinates in ``[-1, 1]`` of the
    direction ``R`` and ``x, y`` the image's column and row,

    ``rho = (S / 2) max(|d(u, v)/dx|, |d(u, v)/dy|)`` (texels of level 0 per pixel) and
    ``lod = clamp(log2(rho) + bias, 0, L - 1)``.

    The derivatives are one-sided differences of ``R`` between neighbouring pixels (the
    smaller of the forward and backward one where both neighbours hold a direction, so a
    crease of the surface does not blur the pixels beside it), differentiated through the
    face projection of the pixel's own face.  Each lookup is the linear blend of the two
    nearest levels (trilinear: ``GL_LINEAR_MIPMAP_LINEAR``); :func:`sample_cubemap_grad`
    (what :func:`sample_cubemap_filtered` runs) takes up to ``max_anisotropy`` of them
    along the footprint's longer side at the level of its shorter one (anisotropic
    filtering), and ``min_footprint`` raises both sides to a floor (narrow glossy lobes).

Edge cases:
    A pixel with no valid neighbour in a direction takes that derivative as 0 (a lone pixel
    is looked up at level 0, like a point lookup, or at the floor's level).  Zero-length or
    non-finite directions give colour 0 and no gradient, as
    :func:`reliefops.ops.cubemap.sample_cubemap`.  The
    level of detail carries no gradient (as on GPUs); the colour's gradient flows to the
    faces (through every level) and to the directions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops import engines
from reliefops._cache import TensorCache
from reliefops._cubemap import (
    _major_axis,
    check_directions,
    check_faces,
    face_directions,
    pad_faces,
)
from reliefops.engines import envmap_cpu

__all__ = [
    "ENV_FILTERS",
    "mip_levels",
    "direction_derivatives",
    "environment_lod",
    "sample_cubemap_lod",
    "sample_cubemap_grad",
    "sample_cubemap_filtered",
    "phong_exponent",
    "lobe_width",
    "glossy_footprint",
    "glossy_is_prefiltered",
    "prefilter_cubemap",
]

ENV_FILTERS = ("mip", "point")


def mip_levels(faces: torch.Tensor) -> list[torch.Tensor]:
    """The cube map's mip pyramid, level 0 first.

    Args:
        faces: ``(B, 6, C, S, S)``.

    Returns:
        ``floor(log2 S) + 1`` tensors ``(B, 6, C, S_k, S_k)``, ``S_k = max(1, S // 2^k)``;
        level 0 is ``faces`` itself, each further level the area average of the one above.

    Example:
        >>> [tuple(level.shape[-2:]) for level in mip_levels(torch.rand(1, 6, 3, 8, 8))]
        [(8, 8), (4, 4), (2, 2), (1, 1)]
    """
    faces = check_faces("mip_levels", "faces", faces)
    B, _, C, S, _ = faces.shape
    levels = [faces]
    while levels[-1].shape[-1] > 1:
        size = levels[-1].shape[-1] // 2
        flat = levels[-1].reshape(B * 6, C, *levels[-1].shape[-2:])
        levels.append(F.interpolate(flat, size=(size, size), mode="area")
                      .reshape(B, 6, C, size, size))
    return levels


class _MipAtlas:
    """Every level's padded faces in one ``(B, C, H, S + 2)`` image (levels stacked from
    the top, each level's six faces stacked too), and where each level starts."""

    def __init__(self, faces: torch.Tensor):
        levels = mip_levels(faces)
        B, _, C, S, _ = faces.shape
        width = S + 2
        blocks, offsets, sizes = [], [], []
        row = 0
        for level in levels:
            size = level.shape[-1]
            padded = pad_faces(level).permute(0, 2, 1, 3, 4)  # (B, C, 6, P, P)
            block = padded.reshape(B, C, 6 * (size + 2), size + 2)
            blocks.append(F.pad(block, (0, width - (size + 2))))
            offsets.append(row)
            sizes.append(size)
            row += 6 * (size + 2)
        self.image = torch.cat(blocks, dim=2)
        dtype, device = faces.dtype, faces.device
        self.offsets = torch.tensor(offsets, dtype=dtype, device=device)
        self.sizes = torch.tensor(sizes, dtype=dtype, device=device)
        self.levels = len(levels)
        self.face_size = S


_MIP_CACHE = TensorCache(8)


def _mip_atlas(faces: torch.Tensor) -> _MipAtlas:
    """The atlas of ``faces``, cached (by identity and version) when no gradient is needed:
    a fixed environment looked up by many renders builds its pyramid once."""
    if faces.requires_grad and torch.is_grad_enabled():
        return _MipAtlas(faces)
    atlas = _MIP_CACHE.get(faces)
    if atlas is None:
        atlas = _MIP_CACHE.put(faces, _MipAtlas(faces.detach()))
    return atlas


def _face_change(R: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """``|d(u, v)|`` ``(B, ...)`` for a change ``delta`` ``(B, 3, ...)`` of the directions
    ``R``, on the face each direction of ``R`` selects (``u = sc / ma``, ``v = tc / ma``;
    quotient rule).  0 for a zero ``R``."""
    face, sc, tc, ma = _major_axis(R)
    pick_x = (face < 2).to(R.dtype)
    pick_y = ((face >= 2) & (face < 4)).to(R.dtype)
    pick_z = (face >= 4).to(R.dtype)
    sgn = 1 - 2 * torch.remainder(face, 2)
    dx, dy, dz = delta.unbind(1)
    d_sc = sgn * (pick_z * dx - pick_x * dz) + pick_y * dx
    d_tc = pick_y * sgn * dz - (1 - pick_y) * dy
    d_ma = sgn * (pick_x * dx + pick_y * dy + pick_z * dz)
    inverse = torch.where(ma > 0, 1.0 / (ma * ma).clamp_min(1e-300), torch.zeros_like(ma))
    du = (d_sc * ma - sc * d_ma) * inverse
    dv = (d_tc * ma - tc * d_ma) * inverse
    return torch.sqrt(du * du + dv * dv)


def _check_direction_image(op: str, directions) -> torch.Tensor:
    directions = check_directions(op, "directions", directions)
    if directions.ndim != 4:
        V.fail(op, "directions", "of shape (B, 3, h, w) (an image of directions)",
               f"shape {tuple(directions.shape)}")
    return directions


def direction_derivatives(directions: torch.Tensor, valid: torch.Tensor | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Screen-space derivatives ``(dR/dx, dR/dy)`` of an image of directions.

    Args:
        directions: ``(B, 3, h, w)``, e.g. the reflected directions of a render's pixels.
        valid: optional ``(B, 1, h, w)`` bool, the pixels holding a direction; the others
            neither get nor lend a difference.

    Returns:
        Two ``(B, 3, h, w)`` tensors (no gradient).  Along each image axis: the forward
        difference ``R[i + 1] - R[i]`` or the backward one ``R[i] - R[i - 1]``, whichever
        moves the face coordinates less (where both neighbours are valid; the one that is,
        else 0).  Taking the smaller keeps a crease of the surface (where the directions
        jump) from widening the footprint of the pixels beside it.

    Example:
        >>> d = torch.randn(1, 3, 4, 5)
        >>> [tuple(x.shape) for x in direction_derivatives(d)]
        [(1, 3, 4, 5), (1, 3, 4, 5)]
    """
    op = "direction_derivatives"
    directions = _check_direction_image(op, directions)
    with torch.no_grad():
        R = torch.nan_to_num(directions.detach(), nan=0.0, posinf=0.0, neginf=0.0)
        ok = (R * R).sum(1, keepdim=True) > 0
        if valid is not None:
            ok = ok & valid.to(torch.bool)
        out = []
        for dim in (3, 2):  # columns (x), then rows (y)
            n = R.shape[dim]
            if n < 2:
                out.append(torch.zeros_like(R))
                continue
            step = R.narrow(dim, 1, n - 1) - R.narrow(dim, 0, n - 1)      # R[i+1] - R[i]
            both = ok.narrow(dim, 1, n - 1) & ok.narrow(dim, 0, n - 1)
            after = (0, 1) if dim == 3 else (0, 0, 0, 1)
            before = (1, 0) if dim == 3 else (0, 0, 1, 0)
            fwd, bwd = F.pad(step, after), F.pad(step, before)
            fwd_ok, bwd_ok = F.pad(both, after), F.pad(both, before)
            inf = torch.tensor(math.inf, dtype=R.dtype, device=R.device)
            change_fwd = torch.where(fwd_ok[:, 0], _face_change(R, fwd), inf)
            change_bwd = torch.where(bwd_ok[:, 0], _face_change(R, bwd), inf)
            use_fwd = (change_fwd <= change_bwd) & fwd_ok[:, 0]
            use_bwd = ~use_fwd & bwd_ok[:, 0]
            out.append(fwd * use_fwd[:, None] + bwd * use_bwd[:, None])
        return out[0], out[1]


def _footprints(R, dRdx, dRdy, size: int):
    """Texels of level 0 per pixel along x and along y (``(S / 2) |d(u, v)|``)."""
    return _face_change(R, dRdx) * (size / 2.0), _face_change(R, dRdy) * (size / 2.0)


def environment_lod(directions: torch.Tensor, face_size: int,
                    valid: torch.Tensor | None = None, bias: float = 0.0) -> torch.Tensor:
    """Isotropic level of detail of each pixel's cube-map lookup (OpenGL's rule).

    Args:
        directions: ``(B, 3, h, w)`` directions of an image's pixels (e.g. reflected ones).
        face_size: ``S``, the level-0 face size of the cube map to be looked up.
        valid: optional ``(B, 1, h, w)`` bool: pixels holding a direction (see
            :func:`direction_derivatives`).
        bias: added to ``log2(rho)`` before the clamp (negative: sharper).

    Returns:
        ``(B, h, w)`` levels ``clamp(log2(max(rho_x, rho_y)) + bias, 0, floor(log2 S))``
        (float, no gradient); see the module docstring.

    Example:
        >>> d = torch.randn(1, 3, 8, 8)
        >>> lod = environment_lod(d, 16)
        >>> lod.shape, bool(lod.min() >= 0), bool(lod.max() <= 4)
        (torch.Size([1, 8, 8]), True, True)
    """
    op = "environment_lod"
    directions = _check_direction_image(op, directions)
    size = V.check_positive_int(op, "face_size", face_size)
    levels = int(math.floor(math.log2(size))) + 1
    with torch.no_grad():
        R = torch.nan_to_num(directions.detach(), nan=0.0, posinf=0.0, neginf=0.0)
        rho_x, rho_y = _footprints(R, *direction_derivatives(R, valid), size)
        footprint = torch.maximum(rho_x, rho_y)
        lod = torch.log2(footprint.clamp_min(1e-30)) + float(bias)
        return lod.clamp(0, levels - 1)


class _Points:
    """Directions flattened to a list of points, with the atlas of every batch item stacked
    into one image (item ``b``'s rows follow item ``b - 1``'s), so that any subset of points
    is one ``grid_sample`` call."""

    def __init__(self, faces: torch.Tensor, directions: torch.Tensor, batch: int):
        self.atlas = _mip_atlas(faces)
        image = self.atlas.image                                          # (Bf, C, H, W)
        self.channels = image.shape[1]
        self.height = image.shape[2]
        self.stacked = image.transpose(0, 1).reshape(1, self.channels, -1, image.shape[3])
        self.rest = tuple(directions.shape[2:])
        points = math.prod(self.rest)
        d = directions.to(faces.dtype).expand(batch, 3, *self.rest)
        self.R = d.reshape(batch, 3, points).transpose(1, 2).reshape(-1, 3)  # (N, 3)
        item = torch.arange(batch, device=faces.device).repeat_interleave(points)
        self.item = item.to(faces.dtype) if faces.shape[0] > 1 else torch.zeros_like(
            item, dtype=faces.dtype)
        self.batch = batch

    def lookup(self, R: torch.Tensor, lod: torch.Tensor, index=None) -> torch.Tensor:
        """Trilinear colours ``(n, C)`` along ``R`` ``(n, 3)`` at levels ``lod`` ``(n,)``
        (``index``: which of the points they are, for their batch item; default all)."""
        atlas = self.atlas
        finite = torch.isfinite(R.sum(1))
        face, sc, tc, ma = _major_axis(torch.nan_to_num(R, nan=0.0, posinf=0.0,
                                                        neginf=0.0)[..., None])
        face, sc, tc, ma = face[:, 0], sc[:, 0], tc[:, 0], ma[:, 0]
        valid = (finite & (ma > 0)).to(R.dtype)
        inverse = valid / (ma + (1 - valid))
        s = 0.5 * (sc * inverse + 1)
        t = 0.5 * (tc * inverse + 1)
        item = self.item if index is None else self.item[index]
        lod = torch.nan_to_num(lod, nan=0.0).clamp(0, atlas.levels - 1)
        low = lod.floor()
        frac = (lod - low)[:, None]
        low_index = low.long()
        width = self.stacked.shape[-1]
        total = self.stacked.shape[-2]

        def at_level(level):
            size = atlas.sizes[level]
            # continuous pixel coordinates (edges at integers) inside the padded face, then
            # grid_sample's normalised ones (align_corners=False)
            x = 1 + s * size
            y = item * self.height + atlas.offsets[level] + face * (size + 2) + 1 + t * size
            grid = torch.stack([2 * x / width - 1, 2 * y / total - 1], dim=-1)
            out = F.grid_sample(self.stacked, grid.view(1, -1, 1, 2), mode="bilinear",
                                padding_mode="border", align_corners=False)
            return out.view(self.channels, -1).T                           # (n, C)

        colour = at_level(low_index)
        if bool((frac > 0).any()):
            high_index = (low_index + 1).clamp_max(atlas.levels - 1)
            colour = colour + frac * (at_level(high_index) - colour)
        return colour * valid[:, None]

    def image(self, colours: torch.Tensor) -> torch.Tensor:
        """``(N, C)`` -> ``(B, C, ...)``."""
        return colours.reshape(self.batch, -1, self.channels).transpose(1, 2).reshape(
            self.batch, self.channels, *self.rest)


def _check_filter_options(op: str, bias, max_anisotropy, min_footprint
                          ) -> tuple[float, float]:
    """The filtered lookup's options, checked once for both engines: ``(bias, floor)``."""
    if max_anisotropy not in (1, 2, 4, 8, 16):
        V.fail(op, "max_anisotropy", "one of 1, 2, 4, 8, 16", repr(max_anisotropy))
    return (V.check_finite_float(op, "bias", bias),
            V.check_finite_float(op, "min_footprint", min_footprint))


def _batch_of(op, faces, directions):
    return V.check_batch(op, {"faces": faces.shape[0], "directions": directions.shape[0]})


def sample_cubemap_lod(faces: torch.Tensor, directions: torch.Tensor,
                       lod: torch.Tensor) -> torch.Tensor:
    """Trilinear, seamless lookup of a cube map at a given level of detail.

    Args:
        faces: ``(B, 6, C, S, S)``.
        directions: ``(B, 3, ...)`` directions, any length; batch 1 broadcasts against N.
        lod: ``(B, ...)`` (or broadcasting to it) levels; clamped to ``[0, L - 1]``.  Level
            0 is :func:`reliefops.ops.cubemap.sample_cubemap`'s bilinear lookup.

    Returns:
        ``(B, C, ...)``: ``(1 - f) level_k(R) + f level_{k+1}(R)``, ``k = floor(lod)``,
        ``f = lod - k``; 0 (and no gradient) for zero or non-finite directions.

    Example:
        >>> faces = torch.rand(1, 6, 3, 8, 8)
        >>> sample_cubemap_lod(faces, torch.randn(1, 3, 4, 5), torch.full((1, 4, 5), 1.5)).shape
        torch.Size([1, 3, 4, 5])
    """
    op = "sample_cubemap_lod"
    faces = check_faces(op, "faces", faces)
    directions = check_directions(op, "directions", directions)
    lod = V.check_tensor(op, "lod", lod)
    batch = _batch_of(op, faces, directions)
    rest = tuple(directions.shape[2:])
    try:
        lod = torch.broadcast_to(lod.detach(), (batch, *rest))
    except RuntimeError:
        V.fail(op, "lod", f"a tensor broadcasting to {(batch, *rest)}",
               f"shape {tuple(lod.shape)}")
    if batch == 0 or directions.numel() == 0:
        return faces.new_zeros(batch, faces.shape[2], *rest)
    points = _Points(faces, directions, batch)
    return points.image(points.lookup(points.R, lod.reshape(-1).to(faces.dtype)))


def sample_cubemap_grad(faces: torch.Tensor, directions: torch.Tensor, dRdx: torch.Tensor,
                        dRdy: torch.Tensor, bias: float = 0.0, max_anisotropy: int = 8,
                        min_footprint: float = 0.0) -> torch.Tensor:
    """Anisotropic, seamless lookup of a cube map with explicit derivatives (GLSL
    ``textureGrad`` with anisotropic filtering).

    Args:
        faces: ``(B, 6, C, S, S)``.
        directions: ``(B, 3, ...)`` directions ``R``; batch 1 broadcasts against N.
        dRdx, dRdy: the change of ``R`` across the footprint's two sides (a pixel's
            ``dR/dx`` and ``dR/dy``), shaped like ``directions``.
        bias: level-of-detail bias: the derivatives are scaled by ``2^bias`` (the level
            moves by ``bias``, the anisotropic spread shrinks or grows with it).
        max_anisotropy: 1 (isotropic trilinear) to 16; a power of two.
        min_footprint: the least side of the footprint, in level-0 texels (a glossy
            lobe's width: see :func:`glossy_footprint`); both sides are raised to it.

    Returns:
        ``(B, C, ...)``.  With ``rho_x, rho_y`` the footprint's sides in level-0 texels
        (module docstring), ``major``/``minor`` the longer/shorter: ``N = min(2^ceil(log2
        (major / minor)), max_anisotropy)`` trilinear lookups at ``lod = log2(major / N)``
        along ``R + ((k + 1/2) / N - 1/2) dR_major``, ``k < N``, averaged (the
        footprint assembly of GPU anisotropic filtering).  Gradients flow to the faces and
        to ``directions`` (not through the derivatives or the level of detail).

    Example:
        >>> faces = torch.rand(1, 6, 3, 8, 8)
        >>> d = torch.randn(1, 3, 4, 5)
        >>> sample_cubemap_grad(faces, d, 0.1 * torch.randn(1, 3, 4, 5),
        ...                     torch.zeros(1, 3, 4, 5)).shape
        torch.Size([1, 3, 4, 5])
    """
    op = "sample_cubemap_grad"
    faces = check_faces(op, "faces", faces)
    directions = check_directions(op, "directions", directions)
    for arg, value in (("dRdx", dRdx), ("dRdy", dRdy)):
        value = check_directions(op, arg, value)
        if value.shape[2:] != directions.shape[2:]:
            V.fail(op, arg, f"shaped like directions {tuple(directions.shape)}",
                   f"shape {tuple(value.shape)}")
    bias, floor = _check_filter_options(op, bias, max_anisotropy, min_footprint)
    batch = _batch_of(op, faces, directions)
    rest = tuple(directions.shape[2:])
    if batch == 0 or directions.numel() == 0:
        return faces.new_zeros(batch, faces.shape[2], *rest)
    points = _Points(faces, directions, batch)
    size = faces.shape[-1]
    with torch.no_grad():
        def flat(x):
            x = x.detach().to(faces.dtype).expand(batch, 3, *rest)
            return x.reshape(batch, 3, -1).transpose(1, 2).reshape(-1, 3)
        R0 = torch.nan_to_num(points.R.detach(), nan=0.0, posinf=0.0, neginf=0.0)
        # the bias scales the footprint itself: the level and the anisotropic spread
        scale = 2.0 ** bias
        dx, dy = flat(dRdx) * scale, flat(dRdy) * scale
        rho_x, rho_y = _footprints(R0[..., None], dx[..., None], dy[..., None], size)
        rho_x, rho_y = rho_x[:, 0].clamp_min(floor), rho_y[:, 0].clamp_min(floor)
        x_major = rho_x >= rho_y
        major = torch.where(x_major, rho_x, rho_y)
        minor = torch.where(x_major, rho_y, rho_x)
        axis = torch.where(x_major[:, None], dx, dy)
        ratio = major / minor.clamp_min(1e-30)
        count = torch.exp2(torch.ceil(torch.log2(ratio.clamp(1, max_anisotropy))))
        count = torch.where(major > 0, count, torch.ones_like(count))
        # a pixel without a derivative along the major side (a floor, no real extent)
        # takes one lookup
        count = torch.where((axis * axis).sum(1) > 0, count, torch.ones_like(count))
        lod = torch.log2((major / count).clamp_min(1e-30))
    total = None
    for k in range(int(count.max()) if count.numel() else 1):
        index = None if k == 0 else torch.nonzero(count > k)[:, 0]
        n = count if index is None else count[index]
        offset = ((k + 0.5) / n - 0.5)[:, None]
        R = points.R if index is None else points.R[index]
        step = axis if index is None else axis[index]
        colour = points.lookup(R + offset * step, lod if index is None else lod[index],
                               index) / n[:, None]
        total = colour if total is None else total.index_add(0, index, colour)
    return points.image(total)


def sample_cubemap_filtered(faces: torch.Tensor, directions: torch.Tensor,
                            valid: torch.Tensor | None = None, bias: float = 0.0,
                            max_anisotropy: int = 8, min_footprint: float = 0.0
                            ) -> torch.Tensor:
    """A cube map looked up along an image of directions, each pixel filtered over its
    footprint: :func:`direction_derivatives` then :func:`sample_cubemap_grad`.

    Args:
        faces: ``(B, 6, C, S, S)``.
        directions: ``(B, 3, h, w)``.
        valid: optional ``(B, 1, h, w)`` bool, the pixels holding a direction.
        bias: level-of-detail bias.
        max_anisotropy, min_footprint: see :func:`sample_cubemap_grad`.

    Returns:
        ``(B, C, h, w)``.

    Example:
        >>> faces = torch.rand(1, 6, 3, 8, 8)
        >>> sample_cubemap_filtered(faces, torch.randn(1, 3, 4, 5)).shape
        torch.Size([1, 3, 4, 5])
    """
    op = "sample_cubemap_filtered"
    faces = check_faces(op, "faces", faces)
    directions = _check_direction_image(op, directions)
    if valid is not None:
        valid = V.check_image(op, "valid", valid, channels=1, float_only=False)
        if valid.shape[2:] != directions.shape[2:] or valid.dtype != torch.bool:
            V.fail(op, "valid", f"a bool (B, 1, {directions.shape[2]}, {directions.shape[3]})"
                   " mask", f"{valid.dtype} of shape {tuple(valid.shape)}")
    needs_grad = torch.is_grad_enabled() and (faces.requires_grad or directions.requires_grad)
    choice = engines.select("env_lookup", device=faces.device, needs_grad=needs_grad)
    if choice.compiled and directions.device == faces.device:
        bias, floor = _check_filter_options(op, bias, max_anisotropy, min_footprint)
        batch = _batch_of(op, faces, directions)
        atlas = _mip_atlas(faces)
        d = directions.detach().expand(batch, *directions.shape[1:])
        mask = (torch.ones(1, 1, 1, 1, dtype=torch.bool) if valid is None else valid
                ).expand(batch, 1, *directions.shape[2:])
        out = envmap_cpu.filtered_lookup(d.numpy(), mask.numpy(), atlas.image.numpy(),
                                         atlas.offsets.double().numpy(),
                                         atlas.sizes.double().numpy(), faces.shape[-1], bias,
                                         max_anisotropy, floor)
        return torch.from_numpy(out)
    dRdx, dRdy = direction_derivatives(directions, valid)
    return sample_cubemap_grad(faces, directions, dRdx, dRdy, bias, max_anisotropy,
                               min_footprint)


# -- glossy prefiltering ----------------------------------------------------------------------

def phong_exponent(roughness: float) -> float:
    """The Phong exponent ``n = 2 / roughness^2 - 2`` of a roughness in ``(0, 1]`` (the
    Blinn-Phong equivalent of a Beckmann roughness; Walter et al. 2007): roughness 1 is the
    uniform hemisphere (``n = 0``), smaller is glossier."""
    return 2.0 / (roughness * roughness) - 2.0


# The largest face of the dense Phong sum (6 S^2 outputs times 6 S^2 inputs: 38 M weights at
# 32), and the narrowest lobe read from it: one of its texels wide (roughness ~0.07).  The
# dense sum at 32 texels beats the pyramid's filter down to there (26 against 23.5 dB at
# roughness 0.1 in tests/test_reflection_filtering.py's scene); narrower lobes are closer
# to a mirror than to that 32-texel blur.
PREFILTER_MAX_FACE = 32
_NARROWEST_EXACT_LOBE = (math.pi / 2) / PREFILTER_MAX_FACE


def lobe_width(roughness: float) -> float:
    """The Phong lobe's angular width ``1 / sqrt(n + 1)`` in radians (its standard
    deviation about the mirror direction, for large ``n``)."""
    return 1.0 / math.sqrt(phong_exponent(roughness) + 1.0)


def glossy_footprint(roughness: float, face_size: int) -> float:
    """The footprint floor, in level-0 texels of an ``S = face_size`` cube map, that stands
    in for a lobe too narrow for the dense prefilter (:func:`prefilter_cubemap`): twice the
    lobe's width in radians at the face centre's ``S / 2`` texels per radian (the pyramid's
    trilinear filter at that footprint matched the lobe-integrated truth best); 0 where the
    lobe is wide enough to be prefiltered."""
    if roughness <= 0 or lobe_width(roughness) >= _NARROWEST_EXACT_LOBE:
        return 0.0
    return 2.0 * lobe_width(roughness) * face_size / 2.0


def glossy_is_prefiltered(roughness: float) -> bool:
    """Whether a glossy lookup of this roughness reads the exact Phong prefilter (wide
    lobes) rather than the pyramid at the lobe's footprint (narrow ones)."""
    return roughness > 0 and lobe_width(roughness) >= _NARROWEST_EXACT_LOBE


def _texel_solid_angles(size: int, dtype, device) -> torch.Tensor:
    """``(6, S, S)`` solid angle of every texel: ``du dv / (1 + u^2 + v^2)^(3/2)`` at the
    centre, ``du = dv = 2 / S`` (they sum to ``4 pi`` within 1 % for ``S >= 4``)."""
    centres = (torch.arange(size, dtype=torch.float64, device=device) + 0.5) / size * 2 - 1
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    area = (2.0 / size) ** 2 / (1 + u * u + v * v) ** 1.5
    return area.expand(6, size, size).to(dtype)


_PREFILTER_CACHE = TensorCache(8)
# The prefilter's matrix of weights is built this many output texels at a time (memory).
_PREFILTER_CHUNK = 1024


def prefilter_cubemap(faces: torch.Tensor, roughness: float,
                      face_size: int | None = None) -> torch.Tensor:
    """The environment convolved with a normalised Phong lobe: what a rough mirror reflects.

    Args:
        faces: ``(B, 6, C, S, S)``.
        roughness: in ``[0, 1]``; 0 returns ``faces`` unchanged (a mirror).
        face_size: the result's face size; default: the smallest power-of-two fraction of
            ``S`` whose texels stay below a third of the lobe's width, at most 32 (the
            dense sum costs ``(6 S'^2)^2``); narrower lobes than 32 texels resolve are
            what :func:`glossy_footprint` is for.

    Returns:
        ``(B, 6, C, S', S')``:
        ``out(e) = sum_j w_j c_j / sum_j w_j``, ``w_j = max(0, e . d_j)^n omega_j`` over the
        texels ``j`` (directions ``d_j``, solid angles ``omega_j``) of the pyramid level
        whose face size is ``S'``, ``n = phong_exponent(roughness)``.  For a linear
        environment ``c(d) = a . d + b`` this is ``a . e (n + 1) / (n + 2) + b`` (the
        lobe's mean cosine).  Cached per faces tensor and roughness when no gradient is
        needed.

    Example:
        >>> faces = torch.ones(1, 6, 3, 8, 8)
        >>> bool(torch.allclose(prefilter_cubemap(faces, 0.5), torch.ones(1, 6, 3, 8, 8)))
        True
    """
    op = "prefilter_cubemap"
    faces = check_faces(op, "faces", faces)
    V.check_unit_float(op, "roughness", roughness)
    roughness = float(roughness)
    S = faces.shape[-1]
    if roughness == 0.0:
        return faces
    exponent = phong_exponent(roughness)
    if face_size is None:
        # the lobe's angular width ~ 1 / sqrt(n + 1); a face spans pi / 2 over S' texels;
        # at most PREFILTER_MAX_FACE (the dense sum's cost grows as S'^4)
        width = lobe_width(roughness)
        face_size = S
        while face_size > 4 and face_size % 2 == 0 and (
                face_size > PREFILTER_MAX_FACE
                or (math.pi / 2) / (face_size // 2) < width / 3):
            face_size //= 2
    face_size = V.check_positive_int(op, "face_size", face_size)
    if face_size > S:
        V.fail(op, "face_size", f"at most the cube map's face size {S}", repr(face_size))
    grad = faces.requires_grad and torch.is_grad_enabled()
    if not grad:
        hit = _PREFILTER_CACHE.get(faces, (roughness, face_size))
        if hit is not None:
            return hit
    # the first pyramid level at most face_size (differentiable: area averages)
    source = next(level for level in mip_levels(faces) if level.shape[-1] <= face_size)
    B, _, C, Si, _ = source.shape
    dtype, device = faces.dtype, faces.device
    compute = torch.float64 if dtype == torch.float64 else torch.float32
    d_in = face_directions(Si, dtype=torch.float64, device=device)          # (6, 3, Si, Si)
    d_in = (d_in / d_in.norm(dim=1, keepdim=True)).permute(0, 2, 3, 1).reshape(-1, 3)
    omega = _texel_solid_angles(Si, torch.float64, device).reshape(-1)
    d_out = face_directions(face_size, dtype=torch.float64, device=device)
    d_out = (d_out / d_out.norm(dim=1, keepdim=True)).permute(0, 2, 3, 1).reshape(-1, 3)
    values = source.permute(0, 1, 3, 4, 2).reshape(B, -1, C).to(compute)    # (B, 6 Si^2, C)
    d_in, omega, d_out = d_in.to(compute), omega.to(compute), d_out.to(compute)
    parts = []
    for start in range(0, d_out.shape[0], _PREFILTER_CHUNK):
        cosine = (d_out[start:start + _PREFILTER_CHUNK] @ d_in.T).clamp_min(0)
        weights = cosine.pow(exponent) * omega if exponent > 0 else (cosine > 0) * omega
        weights = weights / weights.sum(1, keepdim=True)
        parts.append(torch.einsum("oi,bic->boc", weights, values))
    out = torch.cat(parts, dim=1).reshape(B, 6, face_size, face_size, C)
    out = out.permute(0, 1, 4, 2, 3).to(dtype).contiguous()
    if not grad:
        _PREFILTER_CACHE.put(faces, out, (roughness, face_size))
    return out
