"""The pre-warp: constants, pre-warped coordinates and offset maps.

Oliveira et al. (2000) factor McMillan's 3D image warp of a relief texture into a pre-warp in
texture space followed by ordinary texture mapping.  With ``c = origin - C`` (``C`` the camera
centre) and the per-texel plane vectors ``a = u_axis / W``, ``b = v_axis / H``, ``f = height``,
a texel at ``(u_s, v_s)`` with displacement ``d`` pre-warps to::

    u_i = (u_s + k1 d) / (1 + k3 d),   v_i = (v_s + k2 d) / (1 + k3 d)
    k1 = f.(b x c) / a.(b x c),  k2 = f.(c x a) / b.(c x a),  k3 = f.(a x b) / c.(a x b)

Writing the camera centre in the frame, ``C = origin + u_e a + v_e b + h f``, gives
``k1 = -u_e / h``, ``k2 = -v_e / h``, ``k3 = -1 / h``: a radial scaling about the epipole
``(u_e, v_e)``, ``u_i - u_e = (u_s - u_e) h / (h - d)``.  The pre-warped point is where the
ray from the camera through the displaced texel meets the base plane.

Fujita and Kanai (2003) let the pre-warp write an *offset map* instead of colours: for every
position of the pre-warp plane, which source texel lands there.  :func:`offset_map` builds it
with one of three methods (``"mesh"``, ``"two_pass"``, ``"splat"``; see ``docs/methods.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from reliefops import _validation as V
from reliefops import budget as _budget
from reliefops.ops._splat import splat_warp
from reliefops.ops._two_pass import two_pass_warp
from reliefops.ops.projection import IN_PLANE_HEIGHT
from reliefops.ops.raster import cell_diagonals, rasterize_grid_mesh
from reliefops.types import ReliefFrame, ReliefTexture

__all__ = [
    "METHODS",
    "OffsetMap",
    "frame_coordinates",
    "prewarp_constants",
    "prewarp_coordinates",
    "texel_vertex_grid",
    "prewarp_domain",
    "offset_map",
    "viewer_sign",
]

METHODS = ("mesh", "two_pass", "splat")

# Largest extension of the pre-warp domain beyond the quad, per side, as a multiple of the
# texture's size: near-grazing views pre-warp tall texels arbitrarily far away, and a view
# never needs more than a few quads' worth of plane around the relief to see it.
_MAX_MARGIN_FACTOR = 2.0


def _plane_basis(frame: ReliefFrame, tex_size: tuple[int, int]) -> torch.Tensor:
    """``(B, 3, 3)`` matrix whose columns are ``a = u_axis / W``, ``b = v_axis / H``, ``f``."""
    height, width = tex_size
    return torch.stack([frame.u_axis / width, frame.v_axis / height, frame.height], dim=-1)


def frame_coordinates(frame: ReliefFrame, camera_center: torch.Tensor,
                      tex_size: tuple[int, int]) -> torch.Tensor:
    """The camera centre written in the frame's own coordinates.

    Solves ``C = origin + u_e a + v_e b + h f`` for ``(u_e, v_e, h)``: the epipole
    ``(u_e, v_e)`` in texels and the camera's height ``h`` above the base plane as a fraction
    of ``height`` (``h > 0``: in front; ``h < 0``: behind).

    Args:
        frame: the texture's frame, batch ``B`` or 1.
        camera_center: ``(B, 3)`` or ``(3,)`` world camera centres.
        tex_size: ``(H, W)`` of the texture in texels.

    Returns:
        ``(B, 3)`` tensor ``(u_e, v_e, h)``, in float64 for stability and cast back to the
        frame's dtype.

    Example:
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([4., 0, 0]),
        ...                     torch.tensor([0., 4, 0]), torch.tensor([0., 0, -1]))
        >>> frame_coordinates(frame, torch.tensor([2., 1, -3]), (8, 8))
        tensor([[4., 2., 3.]])
    """
    center = V.check_vec3("frame_coordinates", "camera_center", camera_center)
    tex_size = V.check_size("frame_coordinates", "tex_size", tex_size)
    batch = V.check_batch("frame_coordinates", {"frame": frame.batch, "camera_center":
                                                center.shape[0]})
    frame = frame.expand(batch)
    basis = _plane_basis(frame, tex_size).double()
    rhs = (V.broadcast_batch(center, batch).double() - frame.origin.double())[..., None]
    coords = torch.linalg.solve(basis, rhs)[..., 0]
    return coords.to(frame.origin.dtype)


def prewarp_constants(frame: ReliefFrame, camera_center: torch.Tensor,
                      tex_size: tuple[int, int]) -> torch.Tensor:
    """The pre-warp constants ``(k1, k2, k3)`` of Oliveira's equations, per batch item.

    ``k1 = f.(b x c) / a.(b x c)``, ``k2 = f.(c x a) / b.(c x a)``,
    ``k3 = f.(a x b) / c.(a x b)`` with ``c = origin - C``, ``a = u_axis / W``,
    ``b = v_axis / H``, ``f = height``.  Equal to ``(-u_e / h, -v_e / h, -1 / h)``
    (:func:`frame_coordinates`).  A camera in the base plane (``c.(a x b) = 0``) has no finite
    constants: the result is ``inf``/``nan`` there, and callers treat ``h <= 0`` explicitly.

    Returns:
        ``(B, 3)`` tensor ``(k1, k2, k3)``.

    Example:
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([4., 0, 0]),
        ...                     torch.tensor([0., 4, 0]), torch.tensor([0., 0, -1]))
        >>> prewarp_constants(frame, torch.tensor([2., 1, -3]), (8, 8))
        tensor([[-1.3333, -0.6667, -0.3333]])
    """
    center = V.check_vec3("prewarp_constants", "camera_center", camera_center)
    tex_size = V.check_size("prewarp_constants", "tex_size", tex_size)
    batch = V.check_batch("prewarp_constants", {"frame": frame.batch,
                                                "camera_center": center.shape[0]})
    frame = frame.expand(batch)
    basis = _plane_basis(frame, tex_size).double()
    a, b, f = basis[..., 0], basis[..., 1], basis[..., 2]
    c = frame.origin.double() - V.broadcast_batch(center, batch).double()

    def dot(x, y):
        return (x * y).sum(-1)

    b_x_c, c_x_a, a_x_b = (torch.cross(b, c, dim=-1), torch.cross(c, a, dim=-1),
                           torch.cross(a, b, dim=-1))
    k1 = dot(f, b_x_c) / dot(a, b_x_c)
    k2 = dot(f, c_x_a) / dot(b, c_x_a)
    k3 = dot(f, a_x_b) / dot(c, a_x_b)
    return torch.stack([k1, k2, k3], dim=-1).to(frame.origin.dtype)


def prewarp_coordinates(displacement: torch.Tensor, constants: torch.Tensor,
                        coords: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pre-warped coordinates ``(u_i, v_i)`` of every texel.

    ``u_i = (u_s + k1 d) / (1 + k3 d)``, ``v_i = (v_s + k2 d) / (1 + k3 d)``.

    Convention:
        Texel ``(row i, col j)`` has its centre at ``(u_s, v_s) = (j + 0.5, i + 0.5)`` unless
        ``coords`` gives the source positions explicitly; outputs are texel coordinates of the
        base plane, ``u`` first.

    Args:
        displacement: ``(B, 1, H, W)`` in ``[0, 1]``.
        constants: ``(B, 3)`` from :func:`prewarp_constants`.
        coords: optional ``(B, 2, H, W)`` source positions ``(u_s, v_s)``.

    Returns:
        ``(prewarped, valid)``: ``(B, 2, H, W)`` coordinates and a ``(B, 1, H, W)`` bool that
        is False where ``1 + k3 d <= 0`` (the texel is at or above the eye: its ray never
        meets the base plane in front of the camera).  Invalid entries are 0, never NaN.

    Example:
        >>> k = torch.tensor([[-1.0, -1.0, -0.5]])  # epipole (2, 2), h = 2
        >>> uv, ok = prewarp_coordinates(torch.full((1, 1, 1, 1), 1.0), k)
        >>> uv[0, :, 0, 0]  # texel (0.5, 0.5) at d = 1 scales by h / (h - d) = 2 about (2, 2)
        tensor([-1., -1.])
    """
    V.check_image("prewarp_coordinates", "displacement", displacement, channels=1)
    constants = V.check_vec3("prewarp_coordinates", "constants", constants, finite=False)
    V.check_batch("prewarp_coordinates", {"displacement": displacement.shape[0],
                                          "constants": constants.shape[0]})
    batch, _, height, width = displacement.shape
    k = constants.to(displacement.dtype)[:, :, None, None]
    if coords is None:
        coords = texel_centers((height, width), displacement.dtype, displacement.device)[None]
    denom = 1 + k[:, 2:3] * displacement
    valid = denom > 1e-9
    safe = torch.where(valid, denom, torch.ones_like(denom))
    u = (coords[:, 0:1] + k[:, 0:1] * displacement) / safe
    v = (coords[:, 1:2] + k[:, 1:2] * displacement) / safe
    out = torch.cat([u, v], dim=1)
    return torch.where(valid, out, torch.zeros_like(out)), valid


def texel_centers(tex_size: tuple[int, int], dtype=None, device=None) -> torch.Tensor:
    """``(2, H, W)`` texel-centre coordinates ``(u, v) = (j + 0.5, i + 0.5)``."""
    height, width = tex_size
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device) + 0.5,
                          torch.arange(width, dtype=dtype, device=device) + 0.5, indexing="ij")
    return torch.stack([u, v])


def texel_vertex_grid(tex: ReliefTexture) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The vertex grid the relief surface is reconstructed on, covering the whole quad.

    Vertices sit at the texel centres plus a ring on the quad's border, so the grid spans
    ``u in {0, 0.5, 1.5, ..., W - 0.5, W}`` (likewise ``v``): the border ring repeats the edge
    texels' displacement, which is exactly the border-clamped bilinear height field, and the
    reconstructed surface covers ``[0, W] x [0, H]`` rather than stopping half a texel short.

    Returns:
        ``(coords, displacement, valid)``: ``(1, 2, H+2, W+2)`` source ``(u, v)``,
        ``(B, 1, H+2, W+2)`` displacement and ``(B, 1, H+2, W+2)`` bool (the texture's mask,
        replicated likewise; all True without a mask).
    """
    height, width = tex.size
    dtype, device = tex.displacement.dtype, tex.displacement.device
    us = torch.cat([torch.zeros(1, dtype=dtype, device=device),
                    torch.arange(width, dtype=dtype, device=device) + 0.5,
                    torch.full((1,), float(width), dtype=dtype, device=device)])
    vs = torch.cat([torch.zeros(1, dtype=dtype, device=device),
                    torch.arange(height, dtype=dtype, device=device) + 0.5,
                    torch.full((1,), float(height), dtype=dtype, device=device)])
    vv, uu = torch.meshgrid(vs, us, indexing="ij")
    coords = torch.stack([uu, vv])[None]
    disp = torch.nn.functional.pad(tex.displacement, (1, 1, 1, 1), mode="replicate")
    if tex.mask is None:
        valid = torch.ones_like(disp, dtype=torch.bool)
    else:
        valid = torch.nn.functional.pad(tex.mask.to(dtype), (1, 1, 1, 1), mode="replicate") > 0.5
    return coords, disp, valid


def vertex_offsets(offset: torch.Tensor) -> torch.Tensor:
    """A texture's lateral vertex offsets ``(B, 2, H, W)`` on the vertex grid of
    :func:`texel_vertex_grid`, ``(B, 2, H+2, W+2)``.

    The border ring repeats its edge texel's offset along the border. Across it, a ring
    vertex stays on the border, except where its edge texel's vertex is moved across the
    border's direction (a rim vertex of a surface that ends inside the quad): there it sits
    on that vertex (clamped to the border), so the rim ends at its vertices instead of being
    stretched out to the border (the ring's cells are then degenerate, and not drawn).
    """
    ring = torch.nn.functional.pad(offset, (1, 1, 1, 1), mode="replicate")
    ou, ov = ring[:, 0:1].clone(), ring[:, 1:2].clone()
    zero = torch.zeros_like(ou[..., :, 0])
    left, right = ou[..., :, 0], ou[..., :, -1]
    ou[..., :, 0] = torch.where(left != 0, (left + 0.5).clamp_min(0.0), zero)
    ou[..., :, -1] = torch.where(right != 0, (right - 0.5).clamp_max(0.0), zero)
    zero = torch.zeros_like(ov[..., 0, :])
    top, bottom = ov[..., 0, :], ov[..., -1, :]
    ov[..., 0, :] = torch.where(top != 0, (top + 0.5).clamp_min(0.0), zero)
    ov[..., -1, :] = torch.where(bottom != 0, (bottom - 0.5).clamp_max(0.0), zero)
    return torch.cat([ou, ov], dim=1)


def viewer_sign(side: str) -> int:
    """+1 for ``side="front"`` (camera on the side ``height`` points to, the surface seen
    from above), -1 for ``side="back"`` (camera on the other side: object faces whose
    displacement is measured inward)."""
    V.check_choice("render", "side", side, ("front", "back"))
    return 1 if side == "front" else -1


def viewer_in_front(h, sign: int):
    """Whether a camera at height ``h`` (``frame_coordinates``' third component; a tensor or
    an array) sees the relief from ``side`` ``sign``: strictly on that side of the base
    plane, beyond rounding.  Behind or in the plane, every method sees nothing."""
    return h * sign > IN_PLANE_HEIGHT


@dataclass
class OffsetMap:
    """The seed's offset map: for every position of the pre-warp plane, where its texel is.

    Convention:
        Cell ``(row y, col x)`` has its centre at the texel coordinates
        ``(u, v) = (u0 + x + 0.5, v0 + y + 0.5)`` with ``(u0, v0) = origin``; the map covers
        ``[u0, u0 + Wo] x [v0, v0 + Ho]`` of the base plane (``origin = (0, 0)`` and the
        texture's size when there is no margin).  ``offsets`` point from the position to its
        source texel: ``source = position + offset``, in texels, ``u`` first, so
        ``cv2.remap(image, offsets[0] + dx, offsets[1] + dy, INTER_LINEAR | WARP_RELATIVE_MAP)``
        (``dx = u0``, ``dy = v0``, zero without margin) and ``grid_sample`` both fetch the
        pre-warped image (:func:`reliefops.ops.fetch.fetch_offset`).

    Attributes:
        offsets: ``(B, 2, Ho, Wo)`` source minus position, 0 where empty.
        mask: ``(B, 1, Ho, Wo)`` bool, True where some texel lands.
        displacement: ``(B, 1, Ho, Wo)`` displacement of the texel seen there, 0 where empty.
        origin: ``(u0, v0)``, the texel coordinates of the map's top-left corner (integers).
    """

    offsets: torch.Tensor
    mask: torch.Tensor
    displacement: torch.Tensor
    origin: tuple[int, int]

    @property
    def size(self) -> tuple[int, int]:
        return int(self.offsets.shape[-2]), int(self.offsets.shape[-1])

    def positions(self) -> torch.Tensor:
        """``(1, 2, Ho, Wo)`` texel coordinates of the cell centres."""
        height, width = self.size
        centers = texel_centers((height, width), self.offsets.dtype, self.offsets.device)
        shift = torch.tensor(self.origin, dtype=self.offsets.dtype, device=self.offsets.device)
        return (centers + shift[:, None, None])[None]

    def source(self) -> torch.Tensor:
        """``(B, 2, Ho, Wo)`` absolute source coordinates, NaN where empty."""
        src = self.positions() + self.offsets
        return torch.where(self.mask, src, torch.full_like(src, float("nan")))


def prewarp_domain(prewarped: torch.Tensor, valid: torch.Tensor, tex_size: tuple[int, int],
                   margin: int | str, visible_box: torch.Tensor | None = None
                   ) -> tuple[int, int, int, int]:
    """The integer texel box ``(u0, v0, u1, v1)`` the offset map covers.

    ``margin=0`` is the classical quad-bounded pre-warp ``[0, W] x [0, H]``; an integer
    ``m >= 0`` grows it by ``m`` texels on every side; ``"auto"`` grows it just enough to
    hold every valid pre-warped texel (the union over the batch), clipped to ``visible_box``
    (the part of the plane the view can see, when known) and to at most
    ``2 x`` the texture's size beyond each edge.
    """
    height, width = tex_size
    if margin == "auto":
        if bool(valid.any()):
            u = prewarped[:, 0:1][valid]
            v = prewarped[:, 1:2][valid]
            box = [float(u.min()), float(v.min()), float(u.max()), float(v.max())]
        else:
            box = [0.0, 0.0, float(width), float(height)]
        if visible_box is not None:
            vb = [float(x) for x in visible_box]
            box = [max(box[0], vb[0]), max(box[1], vb[1]), min(box[2], vb[2]), min(box[3], vb[3])]
        lim_u, lim_v = _MAX_MARGIN_FACTOR * width, _MAX_MARGIN_FACTOR * height
        u0 = int(max(min(torch.floor(torch.tensor(box[0])).item(), 0), -lim_u))
        v0 = int(max(min(torch.floor(torch.tensor(box[1])).item(), 0), -lim_v))
        u1 = int(min(max(torch.ceil(torch.tensor(box[2])).item(), width), width + lim_u))
        v1 = int(min(max(torch.ceil(torch.tensor(box[3])).item(), height), height + lim_v))
        return u0, v0, u1, v1
    if isinstance(margin, bool) or not isinstance(margin, int) or margin < 0:
        V.fail("offset_map", "margin", '"auto" or a non-negative int (texels)', repr(margin))
    return -margin, -margin, width + margin, height + margin


def offset_map(tex: ReliefTexture, frame: ReliefFrame, camera_center: torch.Tensor,
               method: str = "mesh", margin: int | str = "auto", side: str = "front",
               visible_box: torch.Tensor | None = None) -> OffsetMap:
    """Build the offset map of a relief texture for a viewpoint.

    For every cell of the pre-warp plane, the offset to the source texel that the pre-warp
    sends there, the displacement seen, and whether anything lands.  Where several texels
    land on one cell the one nearest the viewer wins (smallest ``1 + k3 d``, McMillan's
    occlusion-compatible order).

    Convention:
        See :class:`OffsetMap`: texel coordinates, ``u`` first, cell centres at half
        integers, offsets point from the position to the source.

    Args:
        tex: the relief texture, batch ``B`` or 1.
        frame: its frame, batch ``B`` or 1.
        camera_center: ``(B, 3)`` or ``(3,)`` world camera centres.
        method: ``"mesh"`` (exact, hole-free: two triangles per cell rasterised with a
            z-test), ``"two_pass"`` (Oliveira's serial warp, rows then columns) or
            ``"splat"`` (point splats with z-test and hole filling).
        margin: ``"auto"``, or a non-negative int of texels (0: the classical quad-bounded
            map), see :func:`prewarp_domain`.
        side: ``"front"`` (the camera must be above the plane, ``h > 0``) or ``"back"``
            (``h < 0``; object faces).  Viewers on the wrong side (or in the plane) get an
            empty map.
        visible_box: optional ``(4,)`` box ``(u0, v0, u1, v1)`` of the plane the view sees,
            to bound ``margin="auto"``.

    Returns:
        An :class:`OffsetMap`.

    Example:
        >>> tex = ReliefTexture(torch.rand(1, 3, 16, 16), torch.zeros(1, 1, 16, 16))
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([1., 0, 0]),
        ...                     torch.tensor([0., 1, 0]), torch.tensor([0., 0, -0.2]))
        >>> om = offset_map(tex, frame, torch.tensor([0.5, 0.5, -2.0]))
        >>> bool(om.mask.all()), float(om.offsets.abs().max())  # flat: every texel stays put
        (True, 0.0)
    """
    V.check_choice("offset_map", "method", method, METHODS)
    center = V.check_vec3("offset_map", "camera_center", camera_center)
    sign = viewer_sign(side)
    batch = V.check_batch("offset_map", {"tex": tex.batch, "frame": frame.batch,
                                         "camera_center": center.shape[0]})
    dtype, device = tex.displacement.dtype, tex.displacement.device
    frame = frame.expand(batch).to(dtype=dtype, device=device)
    center = V.broadcast_batch(center, batch).to(dtype=dtype, device=device)
    eye = frame_coordinates(frame, center, tex.size)  # (B, 3): u_e, v_e, h
    coords, disp, valid = texel_vertex_grid(tex)
    disp = V.broadcast_batch(disp, batch)
    valid = V.broadcast_batch(valid, batch)
    # the surface's triangulation, from the texture alone (before the view's own validity)
    diagonal = cell_diagonals(disp, valid) if method == "mesh" else None
    h = eye[:, 2]
    facing = viewer_in_front(h, sign)
    # The pre-warp as a radial scaling about the epipole; s = (h - d) / h = 1 + k3 d is the
    # ray parameter of the displaced point between the camera (0) and the base plane (1).
    ray_param = (h[:, None, None, None] - disp) / torch.where(facing, h, torch.ones_like(h))[
        :, None, None, None]
    valid = valid & facing[:, None, None, None] & (ray_param > 1e-9)
    safe_param = torch.where(valid, ray_param, torch.ones_like(ray_param))
    epipole = eye[:, :2, None, None]
    prewarped = epipole + (coords - epipole) / safe_param
    prewarped = torch.where(valid, prewarped, torch.zeros_like(prewarped))
    u0, v0, u1, v1 = prewarp_domain(prewarped, valid, tex.size, margin, visible_box)
    size = (v1 - v0, u1 - u0)
    # "auto" grows the domain up to 5 x 5 the texture: known only now, before the maps.
    _budget.check_memory("offset_map", float(batch) * size[0] * size[1] * (
        _budget.PREWARP_WORK_SCALARS * coords.element_size()),
        f"{batch} view(s) of a {size[0]}x{size[1]} pre-warp domain (margin={margin!r})")
    # Grid space of the map: cell (y, x) centre at (u0 + x + 0.5, v0 + y + 0.5) -> (x, y).
    shift = torch.tensor([u0 + 0.5, v0 + 0.5], dtype=dtype, device=device)[None, :, None, None]
    grid_positions = prewarped - shift
    attributes = torch.cat([V.broadcast_batch(coords, batch), disp], dim=1)
    if method == "mesh":
        values, _, mask = rasterize_grid_mesh(
            grid_positions, 1.0 / safe_param, valid, attributes, size,
            torch.ones(batch, dtype=dtype, device=device), diagonal=diagonal)
    elif method == "two_pass":
        values, mask = two_pass_warp(grid_positions, safe_param, valid, attributes, size,
                                     epipole[:, :, 0, 0] - shift[:, :, 0, 0])
    else:
        values, mask = splat_warp(grid_positions, safe_param, valid, attributes, size)
    cells = texel_centers(size, dtype, device)[None] + shift - 0.5
    offsets = torch.where(mask, values[:, :2] - cells, torch.zeros_like(values[:, :2]))
    displacement = torch.where(mask, values[:, 2:3], torch.zeros_like(values[:, 2:3]))
    return OffsetMap(offsets, mask, displacement, (u0, v0))
