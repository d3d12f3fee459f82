"""The fragment stage of :func:`reliefops.render`: which source texel every pixel sees.

Every visibility engine returns the same :class:`Fragments` for the same inputs:

- ``coords`` ``(B, 2, h, w)``: the source texel ``(u, v)`` seen (``u`` first), NaN where
  empty, within ``[0, W] x [0, H]``;
- ``depth`` ``(B, 1, h, w)``: its camera ``z``, ``+inf`` where empty;
- ``mask`` ``(B, 1, h, w)`` bool;
- ``displacement`` ``(B, 1, h, w)``: the displacement seen, 0 where empty;
- ``plan``: a :class:`FetchPlan`, opaque: how the fetch reads texel images at these
  fragments.  Only the engine that wrote it knows what is inside.

The engines are registered in :data:`ENGINES` by ``(method, engine)``; which one runs is
decided by :func:`reliefops.engines.select`, nowhere else.  The torch engines are the
references: they compose :mod:`reliefops.ops` on any device and are differentiable.  The
compiled engines take the same set-up (:func:`reliefops.ops.projection.relief_projection`) and
run :mod:`reliefops.engines.mesh_cpu` / :mod:`reliefops.engines.splat_cpu`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops import engines
from reliefops._cache import TensorCache
from reliefops.engines import mesh_cpu, raymarch_cpu, splat_cpu
from reliefops.engines._threads import kernel_threads, one_torch_thread
from reliefops.ops import fetch as _fetch
from reliefops.ops import prewarp as _prewarp
from reliefops.ops._splat import VIEW_FILL_ITERATIONS, splat_warp
from reliefops.ops.projection import ReliefProjection, compiled_projection, relief_projection
from reliefops.ops.raster import cell_diagonals, rasterize_grid_mesh
from reliefops.ops.raymarch import _SLAB_EPS, march_setup, raymarch_surface
from reliefops.types import Camera, ReliefFrame, ReliefTexture

__all__ = ["Fragments", "FetchPlan", "ENGINES", "RENDER_METHODS", "visible_surface",
           "fragments"]

# The offset-map methods plus the per-pixel ray search, which needs no offset map.
RENDER_METHODS = (*_prewarp.METHODS, "raymarch")


class FetchPlan:
    """How to read a texel image at a set of fragments: the sampling grid of the fetch,
    0 where nothing is seen.  The generic plan holds the coordinates; an engine may hand a
    plan of its own that it reads back faster (the compiled kernels write the
    ``grid_sample`` grid while they rasterise)."""

    def __init__(self, coords: torch.Tensor, mask: torch.Tensor):
        self.coords, self.mask = coords, mask

    def sampling_grid(self) -> torch.Tensor | None:
        """The engine's own ``(B, h, w, 2)`` ``grid_sample`` grid (zeros padding), where it
        wrote one (for a compiled stage that reads the same engine's output), else None."""
        return None

    def fetch(self, image: torch.Tensor, backend: str, batch: int) -> torch.Tensor:
        """``image`` ``(B or 1, C, H, W)`` bilinearly at the fragments, 0 where empty."""
        grid = torch.where(self.mask, self.coords, torch.zeros_like(self.coords))
        fetched = _fetch.sample_finite(image, grid, backend, batch)
        return fetched * self.mask.to(fetched.dtype)


def _sample_on_kernel_grid(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``image`` ``(B, C, H, W)`` at a compiled kernel's ``(B, h, w, 2)`` grid: the grid is
    clamped to the texel centres and far outside where empty, so zeros padding gives the
    masked fetch in one pass."""
    return F.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode="zeros",
                         align_corners=False)


class _KernelGridPlan(FetchPlan):
    """The compiled kernels' plan: their ``(B, h, w, 2)`` ``grid_sample`` grid, clamped to
    the texel centres (border padding) and far outside the image where empty, so a
    zeros-padded fetch gives the masked result in one pass."""

    def __init__(self, coords: torch.Tensor, mask: torch.Tensor, grid: torch.Tensor):
        super().__init__(coords, mask)
        self.grid = grid

    def sampling_grid(self) -> torch.Tensor:
        return self.grid

    def fetch(self, image: torch.Tensor, backend: str, batch: int) -> torch.Tensor:
        if backend == "torch":
            return _sample_on_kernel_grid(V.broadcast_batch(image, batch), self.grid)
        if image.dtype == torch.float32:  # cv2.remap on the same grid: one call, no mask
            return _fetch.remap_on_grid(image, self.grid)
        return super().fetch(image, backend, batch)


@dataclass
class Fragments:
    """What every visibility engine returns (see the module docstring)."""

    coords: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    displacement: torch.Tensor
    plan: FetchPlan


@dataclass(frozen=True)
class _Call:
    """One call of the fragment stage, validated: what every engine reads."""

    tex: ReliefTexture
    frame: ReliefFrame  # as given (batch 1 or B)
    cam: Camera
    batch: int
    method: str
    side: int  # +1 front, -1 back
    cull: float  # +1 back faces culled, -1 front faces
    margin: int | str
    needs_grad: bool  # the fragments' inputs ask for a gradient (geometry_needs_grad)


def check_inputs(op: str, tex, frame, cam) -> int:
    """The common checks of the render entry points; returns the batch."""
    if not isinstance(tex, ReliefTexture):
        V.fail(op, "tex", "a reliefops.ReliefTexture", type(tex).__name__,
               "build one with ro.ReliefTexture(color, displacement)", V.ReliefTypeError)
    if not isinstance(frame, ReliefFrame):
        V.fail(op, "frame", "a reliefops.ReliefFrame", type(frame).__name__, None,
               V.ReliefTypeError)
    if not isinstance(cam, Camera):
        V.fail(op, "cam", "a reliefops.Camera", type(cam).__name__,
               "build one with ro.Camera(K, R, t, size) or ro.Camera.look_at", V.ReliefTypeError)
    return V.check_batch(op, {"tex": tex.batch, "frame": frame.batch, "cam": cam.batch})


def cull_sign(op: str, cull: str, method: str) -> float:
    """+1 for ``cull="back"`` (the rasteriser's front-facing triangles drawn), -1 for
    ``cull="front"`` (only the triangles facing away drawn; ``"mesh"`` only)."""
    V.check_choice(op, "cull", cull, ("back", "front"))
    if cull == "front" and method != "mesh":
        V.fail(op, "cull", '"back" for method=' + repr(method)
               + ' (only "mesh" draws triangles that can be culled)', repr(cull))
    return 1.0 if cull == "back" else -1.0


def _check_margin(op: str, margin) -> None:
    if isinstance(margin, str) and margin == "auto":
        return
    if isinstance(margin, bool) or not isinstance(margin, int) or margin < 0:
        V.fail(op, "margin", '"auto" or a non-negative int (texels)', repr(margin))


def geometry_needs_grad(tex: ReliefTexture, frame: ReliefFrame, cam: Camera) -> bool:
    """Whether a tensor the fragments depend on (displacement, offset, frame, camera) asks
    for a gradient: then only the torch engines can run (the compiled ones give arrays)."""
    if not torch.is_grad_enabled():
        return False
    sources = (tex.displacement, tex.offset, frame.origin, frame.u_axis, frame.v_axis,
               frame.height, cam.K, cam.R, cam.t)
    return any(x is not None and x.requires_grad for x in sources)


def make_call(op: str, tex, frame, cam, method: str, margin, side: str, cull: str,
              batch: int | None = None) -> _Call:
    """The validated call of the fragment stage (``batch``: already checked by the
    caller's :func:`check_inputs`)."""
    if batch is None:
        batch = check_inputs(op, tex, frame, cam)
    V.check_choice(op, "method", method, RENDER_METHODS)
    sign = _prewarp.viewer_sign(side)
    cull_value = cull_sign(op, cull, method)
    _check_margin(op, margin)
    return _Call(tex, frame, cam, batch, method, sign, cull_value, margin,
                 geometry_needs_grad(tex, frame, cam))


def choose(call: _Call) -> engines.Choice:
    """The visibility engine of ``call`` (:func:`reliefops.engines.select`)."""
    return engines.select("visibility", device=call.tex.device, method=call.method,
                          needs_grad=call.needs_grad, margin=call.margin, batch=call.batch)


def fragments(call: _Call, engine: str | None = None) -> Fragments:
    """Run the visibility engine ``engine`` (default: the one :func:`choose` picks)."""
    if engine is None:
        engine = choose(call).engine
    return ENGINES[(call.method, engine)](call)


def visible_surface(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, method: str = "mesh",
                    margin: int | str = "auto", side: str = "front", with_rays: bool = True,
                    cull: str = "back") -> dict[str, torch.Tensor]:
    """Which source texel every pixel sees, and at what camera depth.

    The geometric half of :func:`reliefops.render` (no colour fetched):

    - ``"mesh"``: the warped texel grid (two triangles per cell, the quad's border included)
      rasterised with a z-test.  Composing the pre-warp with the texture mapping, the offset
      map is evaluated exactly at each pixel's base-plane point ``P``: the triangles are
      rasterised at the view's own sample positions, which is the pre-warp plane seen
      through the perspective map, so no second resampling of the offset map happens.
      Attributes are perspective-correct, depth is the triangle's exact camera ``z``.
    - ``"splat"``: the warped texel grid splatted at the view's pixels, likewise the
      pre-warp plane sampled at each pixel's ``P`` (:mod:`reliefops.ops._splat`: each
      vertex's footprint is its own source cell mapped through its first-order model, z-test
      on camera ``z``, walls as lines, one ring of hole filling); depth
      ``z(X) = z(P) (h - d) / h`` on the pixel's ray.
    - ``"two_pass"``: the texture-space offset map of
      :func:`reliefops.ops.prewarp.offset_map` (rows, then columns, of the texel grid),
      read at ``P`` by :func:`reliefops.ops.fetch.sample_offset_map`; depth
      ``z(X) = z(P) (h - d) / h``.
    - ``"raymarch"``: no offset map; every pixel searches its own ray
      (:func:`reliefops.ops.raymarch.raymarch_surface`), depth is the ray parameter.

    ``cull`` (``"mesh"`` only): ``"back"`` (default) draws the triangles that face the
    viewer's side of the relief and culls the others; ``"front"`` draws only the triangles
    facing away (the underside of steep walls seen from above: the surface of a relief
    object's face seen by a camera beyond the face's opposite plane,
    :func:`reliefops.render_object`).

    The result does not depend on which engine computed it (:mod:`reliefops.engines`).

    Returns:
        dict with ``coords`` ``(B, 2, h, w)`` (NaN where empty), ``mask`` ``(B, 1, h, w)``,
        ``depth`` ``(B, 1, h, w)`` (+inf where empty), ``displacement`` ``(B, 1, h, w)``
        (displacement seen, 0 where empty) and ``rays`` ``(B, 3, h, w)`` (world ray per
        pixel at unit depth; None when ``with_rays=False``).  The keys ``grid`` and
        ``sampling_grid`` of earlier releases are deprecated: ``grid`` is ``coords`` with 0
        where empty, ``sampling_grid`` is None.

    Example:
        >>> import reliefops as ro
        >>> tex = ro.ReliefTexture(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8) * 0.5)
        >>> frame = ro.ReliefFrame.from_quad([0., 0, 0], (1.0, 1.0), height_scale=0.2)
        >>> K = torch.tensor([[30., 0, 15.5], [0, 30., 15.5], [0, 0, 1]])
        >>> cam = ro.Camera.look_at([0.2, -0.3, -2.0], [0., 0, 0], [0., -1, 0], K, (32, 32))
        >>> surface = ro.visible_surface(tex, frame, cam)
        >>> surface["coords"].shape, bool(surface["mask"].any())
        (torch.Size([1, 2, 32, 32]), True)
    """
    call = make_call("render", tex, frame, cam, method, margin, side, cull)
    V.check_bool("visible_surface", "with_rays", with_rays)
    found = fragments(call)
    rays = (_fetch.pixel_rays(cam.expand(call.batch), tex.dtype, tex.device) if with_rays
            else None)
    return _SurfaceDict(coords=found.coords, mask=found.mask, depth=found.depth,
                        displacement=found.displacement, rays=rays)


class _SurfaceDict(dict):
    """:func:`visible_surface`'s dict; the keys of earlier releases warn (one release)."""

    def __missing__(self, key):
        if key == "grid":
            warnings.warn('visible_surface()["grid"] is deprecated: use "coords" (NaN where '
                          'empty) with torch.nan_to_num', DeprecationWarning, stacklevel=2)
            return torch.nan_to_num(self["coords"], nan=0.0)
        if key == "sampling_grid":
            warnings.warn('visible_surface()["sampling_grid"] is deprecated and always None: '
                          "the fetch plan is internal to the engine", DeprecationWarning,
                          stacklevel=2)
            return None
        raise KeyError(key)


# --- the public convention, shared by the engines --------------------------------------


def _within_margin(plane: torch.Tensor, hit: torch.Tensor, margin: int,
                   tex_size: tuple[int, int]) -> torch.Tensor:
    """Pixels whose base-plane point lies within ``margin`` texels of the quad: the
    classical quad-bounded relief for ``margin=0``, for the methods that draw in the view."""
    height, width = tex_size
    lo = -float(margin)
    return ((plane[:, 0:1] >= lo) & (plane[:, 0:1] <= width - lo)
            & (plane[:, 1:2] >= lo) & (plane[:, 1:2] <= height - lo) & hit)


def _margin_mask(call: _Call, frame: ReliefFrame, cam: Camera) -> torch.Tensor | None:
    if call.margin == "auto":
        return None
    plane, _, hit = _fetch.plane_intersections(frame, cam, call.tex.size)
    return _within_margin(plane, hit, call.margin, call.tex.size)


def _finish(call: _Call, coords, depth, mask, displacement) -> Fragments:
    """The public convention from an engine's raw fragments: ``+inf`` depth, NaN coords and
    0 displacement where empty, coords clamped to the quad."""
    depth = torch.where(mask, depth, torch.full_like(depth, float("inf")))
    # Interpolated coordinates can round an ulp past the quad's border; the contract is
    # [0, W] x [0, H] (the clamp passes gradients inside it).
    height, width = call.tex.size
    coords = torch.cat([coords[:, 0:1].clamp(0.0, float(width)),
                        coords[:, 1:2].clamp(0.0, float(height))], dim=1)
    displacement = torch.where(mask, displacement, torch.zeros_like(displacement))
    plan = FetchPlan(coords, mask)
    coords = torch.where(mask, coords, torch.full_like(coords, float("nan")))
    return Fragments(coords, depth, mask, displacement, plan)


def check_outside_the_volume(op: str, method: str, tex: ReliefTexture, h, side: int,
                             batch: int) -> None:
    """``two_pass`` and ``splat`` cannot draw a camera inside the relief volume (below its
    tallest texel, in front of the plane): a ValueError naming the batch item.  ``h``: the
    cameras' heights, ``(B,)`` or ``(1,)``, a tensor or an array."""
    h = np.broadcast_to(h.detach().cpu().numpy() if isinstance(h, torch.Tensor)
                        else np.asarray(h), (batch,)).astype(np.float64)
    in_front = _prewarp.viewer_in_front(h, 1)
    # displacement is at most 1 (validated): a camera higher than that is above all relief,
    # and the usual case costs no pass over the texture
    if side < 0 or not bool((in_front & (h <= 1.0)).any()):
        return
    disp = tex.displacement.detach()
    if tex.mask is not None:
        disp = torch.where(tex.mask, disp, torch.zeros_like(disp))
    top = np.broadcast_to(disp.amax(dim=(1, 2, 3)).double().cpu().numpy(), (batch,))
    inside = in_front & (top >= h)
    if not bool(inside.any()):
        return
    i = int(np.flatnonzero(inside)[0])
    why = ("the pre-warp is undefined for texels at or above the eye: 1 + k3 d <= 0"
           if method == "two_pass" else
           "its footprints reach a few pixels, and the texels next to a camera inside the "
           "relief are magnified far beyond that")
    V.fail(op, "cam", f"above the relief for method={method!r} ({why})",
           f"batch item {i} with the camera at h = {h[i]:.4g} of the frame's height, below "
           f"the tallest texel {top[i]:.4g}",
           "move the camera above the relief or use method='mesh', which rasterises the "
           "relief directly")


# --- the torch engines (the references) -------------------------------------------------


def _torch_view(call: _Call) -> tuple[ReliefFrame, Camera, ReliefProjection]:
    """The frame and camera expanded to the batch in the texture's dtype and device, and
    their :func:`relief_projection` (computed in float64: differentiable, exact decisions)."""
    dtype, device = call.tex.dtype, call.tex.device
    frame = call.frame.expand(call.batch).to(dtype=dtype, device=device)
    cam = call.cam.expand(call.batch).to(dtype=dtype, device=device)
    view = relief_projection(*(x.double() for x in (frame.origin, frame.u_axis, frame.v_axis,
                                                    frame.height, cam.K, cam.R, cam.t)),
                             call.tex.size, call.side, call.cull)
    return frame, cam, view


def _vertex_homogeneous(call: _Call, view: ReliefProjection, lateral: bool):
    """Homogeneous pixels ``c0 + u c1 + v c2 + d c3`` ``(B, 3, Hv, Wv)`` of the texel vertex
    grid, with its attributes ``(u, v, d)`` ``(B, 3, Hv, Wv)`` and validity.  ``lateral``
    (the mesh): the texture's ``offset``, if any, moves the vertices' ``(u, v)`` (not their
    attributes)."""
    tex, batch = call.tex, call.batch
    coords_v, disp_v, valid_v = _prewarp.texel_vertex_grid(tex)
    disp_v = V.broadcast_batch(disp_v, batch)
    valid_v = V.broadcast_batch(valid_v, batch)
    place = coords_v
    if lateral and tex.offset is not None:
        place = coords_v + V.broadcast_batch(_prewarp.vertex_offsets(tex.offset), batch)
    c = view.coeffs.to(tex.dtype)[:, :, :, None, None]  # (B, 4, 3, 1, 1)
    homogeneous = c[:, 0] + place[:, 0:1] * c[:, 1] + place[:, 1:2] * c[:, 2] + disp_v * c[:, 3]
    attributes = torch.cat([V.broadcast_batch(coords_v, batch), disp_v], dim=1)
    return homogeneous, attributes, valid_v


def _pixels(homogeneous: torch.Tensor, near: float):
    """Pixels ``(x, y)`` and camera ``z`` of homogeneous pixels; pixel 0 where ``z <= near``
    (no pixel: behind the near plane)."""
    z = homogeneous[:, 2:3]
    in_front = z > near
    safe = torch.where(in_front, z, torch.ones_like(z))
    pixels = torch.where(in_front, homogeneous[:, :2] / safe, torch.zeros_like(homogeneous[:, :2]))
    return pixels, z, in_front


def _mesh_torch(call: _Call) -> Fragments:
    """The warped texel grid projected to the view and rasterised (any device)."""
    frame, cam, view = _torch_view(call)
    near = view.near
    homogeneous, attributes, valid_v = _vertex_homogeneous(call, view, lateral=True)
    pixels, z, in_front = _pixels(homogeneous, near)
    # w = 1/z in front; behind, any nonzero weight (the rasteriser divides the barycentrics
    # of crossing triangles by it before the shared interpolation multiplies them again)
    inv_z = torch.where(in_front, 1.0 / torch.where(in_front, z, torch.ones_like(z)),
                        -1.0 / torch.clamp(z, max=-near).clamp(max=-1e-300))
    inv_z = torch.where(valid_v, inv_z, torch.zeros_like(z))
    # the triangulation is the texture's (its mask, not the view's near plane)
    diagonal = cell_diagonals(attributes[:, 2:3], valid_v)
    values, weight, mask = rasterize_grid_mesh(
        pixels, inv_z, valid_v, attributes, cam.size, view.front.to(pixels.dtype),
        engine="torch", diagonal=diagonal, homogeneous=homogeneous, near=near)
    depth = torch.where(mask, 1.0 / torch.where(mask, weight, torch.ones_like(weight)),
                        torch.full_like(weight, float("inf")))
    margin = _margin_mask(call, frame, cam)
    if margin is not None:
        mask = mask & margin
    return _finish(call, values[:, :2], depth, mask, values[:, 2:3])


def _splat_torch(call: _Call) -> Fragments:
    """The texel vertex grid projected to the view and splatted there (any device):
    :func:`reliefops.ops._splat.splat_warp` with pixels as its grid and camera ``z`` as its
    depth key.  Depth is ``z(P) (h - d) / h``: where the pixel's ray reaches the
    displacement found."""
    frame, cam, view = _torch_view(call)
    check_outside_the_volume("render", call.method, call.tex, view.height, call.side,
                             call.batch)
    homogeneous, attributes, valid = _vertex_homogeneous(call, view, lateral=False)
    pixels, z, in_front = _pixels(homogeneous, view.near)
    valid = valid & in_front & view.in_front[:, None, None, None]
    pixels = torch.where(valid, pixels, torch.zeros_like(pixels))
    key = torch.where(valid, z, torch.ones_like(z))
    # The local magnification at fixed displacement, pixels per unit of source u and v (max
    # norm): with c = K R axis / size (the rows c1, c2 of the projection),
    # d(pixel)/du = (c_xy - pixel c_z) / z.  The links compare each gap with it (a wall is a
    # gap its source step does not explain).
    safe_z = torch.where(valid, z, torch.ones_like(z))
    coeffs = view.coeffs.to(pixels.dtype)
    tangents, steps = [], []
    for row in (1, 2):
        c = coeffs[:, row, :, None, None]  # (B, 3, 1, 1)
        step = (c[:, :2] - pixels * c[:, 2:3]) / safe_z
        tangents.append(step.abs().amax(1, keepdim=True))
        steps.append(step)
    # The flat quad's orientation in the view (one sign: the camera is outside the relief
    # volume): wall triangles of the other face away, as the mesh culls them.
    (ux, uy), (vx, vy) = steps[0].unbind(1), steps[1].unbind(1)
    turn = torch.where(valid[:, 0], ux * vy - uy * vx, torch.zeros_like(ux)).sum((1, 2))
    orientation = torch.where(turn < 0, -torch.ones_like(turn), torch.ones_like(turn))
    values, mask = splat_warp(pixels, key, valid, attributes, cam.size, VIEW_FILL_ITERATIONS,
                              tangents=torch.cat(tangents, 1), orientation=orientation)
    # Depth where the pixel's ray reaches the displacement found, (d - h) / (q . p): q . p
    # the rate at which the ray (at unit camera depth) changes height (in units of
    # `height`), h the camera's height.  With the camera outside the relief volume and d
    # within the texels' range, d - h has one sign; a pixel whose ray does not go towards
    # the relief (a footprint's linear model reaching past the horizon) sees nothing there.
    ys, xs = torch.meshgrid(torch.arange(cam.size[0], dtype=torch.float64, device=z.device),
                            torch.arange(cam.size[1], dtype=torch.float64, device=z.device),
                            indexing="ij")
    q = view.depth_rate
    slope = (q[:, 0, None, None] * xs + q[:, 1, None, None] * ys
             + q[:, 2, None, None])[:, None].to(values.dtype)
    h = view.height[:, None, None, None].to(values.dtype)
    depth = (values[:, 2:3] - h) / slope
    mask = mask & torch.isfinite(depth) & (depth > 0)
    margin = _margin_mask(call, frame, cam)
    if margin is not None:
        mask = mask & margin
    return _finish(call, values[:, :2], depth, mask, values[:, 2:3])


def _two_pass_torch(call: _Call) -> Fragments:
    """Oliveira's serial pre-warp into a texture-space offset map, read at each pixel's
    base-plane point ``P``; depth ``z(P) (h - d) / h``.  On the CPU, on one torch thread:
    its hundreds of small ops lose far more to the threads' hand-offs than they gain on a
    loaded machine (see :func:`reliefops.engines._threads.one_torch_thread`)."""
    with one_torch_thread(call.tex.device):
        return _two_pass_on(call)


def _two_pass_on(call: _Call) -> Fragments:
    """:func:`_two_pass_torch` on the threads in force."""
    tex = call.tex
    frame, cam, view = _torch_view(call)
    check_outside_the_volume("render", call.method, tex, view.height, call.side, call.batch)
    plane, z_plane, hit = _fetch.plane_intersections(frame, cam, tex.size)
    visible_box = None
    if bool(hit.any()):
        pu, pv = plane[:, 0:1][hit], plane[:, 1:2][hit]
        visible_box = torch.stack([pu.min() - 1, pv.min() - 1, pu.max() + 1, pv.max() + 1])
    offset_map = _prewarp.offset_map(tex, frame, cam.center, method=call.method,
                                     margin=call.margin, side="front" if call.side > 0
                                     else "back", visible_box=visible_box)
    coords, displacement, mask = _fetch.sample_offset_map(offset_map, plane, tex.size)
    mask = mask & hit
    if call.margin != "auto":  # the map's cells reach half a texel past its domain
        mask = mask & _within_margin(plane, hit, call.margin, tex.size)
    h = _prewarp.frame_coordinates(frame, cam.center, tex.size)[:, 2]
    safe_h = torch.where(h != 0, h, torch.ones_like(h))[:, None, None, None]
    depth = z_plane * (safe_h - displacement) / safe_h
    return _finish(call, coords, depth, mask, displacement)


def _raymarch_torch(call: _Call) -> Fragments:
    """Every pixel searches its own ray through the height field; no offset map."""
    dtype, device = call.tex.dtype, call.tex.device
    frame = call.frame.expand(call.batch).to(dtype=dtype, device=device)
    cam = call.cam.expand(call.batch).to(dtype=dtype, device=device)
    found = raymarch_surface(call.tex, frame, cam, side="front" if call.side > 0 else "back")
    mask = found["mask"]
    margin = _margin_mask(call, frame, cam)
    if margin is not None:
        mask = mask & margin
    return _finish(call, found["coords"], found["depth"], mask, found["displacement"])


# --- the compiled engines ------------------------------------------------------------------


def _raymarch_arrays(call: _Call, color: torch.Tensor | None = None,
                     empty_coords: float = 0.0):
    """:func:`reliefops.engines.raymarch_cpu.march` on the call's rays: ``(coords, depth,
    displacement, mask)`` arrays ``(B, ..., N)`` and, given ``color``, its fetch at the
    hits ``(B, C, N)``."""
    tex, cam = call.tex, call.cam
    dtype = tex.dtype
    # (march_setup broadcasts and casts the frame and camera itself)
    rays = march_setup(tex, call.frame, cam, "front" if call.side > 0 else "back", 2.0,
                       for_kernel=True)
    # (the rays are formed and clipped by the march's threads: march_view)
    # the height field's own batch (1 or B): one seen by B views gets one pyramid
    fields = max(tex.displacement.shape[0], 1 if tex.mask is None else tex.mask.shape[0])
    disp = V.broadcast_batch(tex.displacement.detach(), fields)[:, 0].numpy()
    field = _height_field(tex.displacement, disp)
    valid = None if tex.mask is None else V.broadcast_batch(tex.mask, fields)[:, 0].numpy()
    return raymarch_cpu.march_view(
        disp, valid, rays["eye"].numpy(), rays["ray_matrix"].numpy(),
        rays["in_front"].numpy(), cam.size, _SLAB_EPS, rays["fractions"].numpy(),
        rays["sign"], 24, np.float64 if dtype == torch.float64 else np.float32,
        threads=kernel_threads(), empty_coords=empty_coords,
        color=None if color is None else color.detach().numpy(), field=field)


# The ray-march's float64 height fields and their pyramids (raymarch_cpu.height_field), kept
# per displacement tensor (by identity and in-place version) up to this size each: a
# texture seen from many views, one call after another, builds them once (on the 256x256
# benchmark texture they took 0.2 ms of a 5 ms render).
_HEIGHT_FIELDS = TensorCache(4)
_HEIGHT_FIELD_KEEP_BYTES = 16 << 20


def _height_field(displacement: torch.Tensor, disp: np.ndarray) -> tuple | None:
    """:func:`reliefops.engines.raymarch_cpu.height_field` of ``disp`` (``displacement``'s
    ``(Bt, H, W)`` array), kept for the tensor (:data:`_HEIGHT_FIELDS`); None (built by
    the march itself) for a field above the size kept."""
    if 4 * 8 * disp.size > _HEIGHT_FIELD_KEEP_BYTES:
        return None
    extra = (disp.shape,)
    hit = _HEIGHT_FIELDS.get(displacement, extra)
    if hit is not None:
        return hit
    return _HEIGHT_FIELDS.put(displacement, raymarch_cpu.height_field(disp), extra)


def _raymarch_compiled(call: _Call) -> Fragments:
    """The torch reference's search (same set-up, same samples, same first crossing), ray
    by ray, skipping the stretches it proves crossing-free
    (:mod:`reliefops.engines.raymarch_cpu`)."""
    batch, (h, w) = call.batch, call.cam.size
    margin = call.margin != "auto"
    # Without a margin the kernel writes the public convention itself (NaN coordinates,
    # +inf depth, 0 displacement where empty; a hit lies in the quad, so no clamp).
    coords, depth, displacement, mask = _raymarch_arrays(
        call, empty_coords=0.0 if margin else math.nan)

    def image(array: np.ndarray, channels: int = 1) -> torch.Tensor:
        return torch.from_numpy(array).reshape(batch, channels, h, w)

    if margin:
        frame = call.frame.expand(batch).to(dtype=call.tex.dtype)
        cam = call.cam.expand(batch).to(dtype=call.tex.dtype)
        mask_image = image(mask) & _margin_mask(call, frame, cam)
        return _finish(call, image(coords, 2), image(depth), mask_image, image(displacement))
    # the fetch's grid written as the rasterising kernels write theirs: one zeros-padded
    # grid_sample, no masking passes around it
    grid = raymarch_cpu.sampling_grid(coords, mask, call.tex.size).reshape(batch, h, w, 2)
    coords_image, mask_image = image(coords, 2), image(mask)
    return Fragments(coords_image, image(depth), mask_image, image(displacement),
                     _KernelGridPlan(coords_image, mask_image, torch.from_numpy(grid)))


def _array(tensor: torch.Tensor) -> np.ndarray:
    """A CPU tensor's values as a NumPy array (a view where the dtype is float32 or float64;
    the compiled set-up reads either as float64)."""
    if tensor.dtype not in (torch.float32, torch.float64):
        tensor = tensor.double()
    return _numpy(tensor)


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    """A CPU tensor's NumPy view (through ``detach`` only where it asks for a gradient: right
    after a render each distinct torch op costs tens of microseconds)."""
    return (tensor.detach() if tensor.requires_grad else tensor).numpy()


def compiled_view(call: _Call) -> ReliefProjection:
    """:func:`relief_projection` of the frame and camera as given, for the compiled kernels:
    its compiled restatement (:func:`compiled_projection`) on their values in float64 (NumPy
    arrays)."""
    frame, cam = call.frame, call.cam
    return compiled_projection(*(_array(x) for x in (
        frame.origin, frame.u_axis, frame.v_axis, frame.height, cam.K, cam.R, cam.t)),
        call.tex.size, call.side, call.cull, batch=call.batch)


class Drawn(NamedTuple):
    """What a compiled kernel drew (:func:`run_compiled`), CPU tensors over its NumPy
    outputs, in the public convention (NaN coords, ``+inf`` depth, 0 displacement where
    empty): ``coords (B, 2, h, w)``, ``displacement (B, 1, h, w)``, ``depth (B, 1, h,
    w)``, ``mask (B, 1, h, w)``; ``grid`` the fetch's ``(B, h, w, 2)`` sampling grid (None
    where the kernel fetched ``color (B, C, h, w)`` itself; ``color`` None where not)."""

    coords: torch.Tensor
    displacement: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    grid: torch.Tensor | None
    color: torch.Tensor | None


def run_compiled(call: _Call, color: torch.Tensor | None = None) -> Drawn:
    """``"mesh"``, ``"splat"`` or ``"raymarch"`` by one compiled CPU kernel
    (:class:`Drawn`; ``call.margin`` "auto").  Given ``color`` (no gradient), also its
    fetch, and no sampling grid: fetched by the mesh and splat kernels themselves as they
    finish each pixel, by the ray-march at each hit (see
    :func:`reliefops.engines.mesh_cpu.render_mesh`).  ``"raymarch"`` comes here with a
    ``color`` only: its visibility alone is :func:`_raymarch_compiled`'s.  The outputs are
    sliced as NumPy arrays, each then wrapped once (``torch.from_numpy``): after a render
    a torch slice costs several times a NumPy one."""
    tex, batch, cam = call.tex, call.batch, call.cam
    h, w = cam.size
    if call.method == "raymarch":
        # the colour fetched by the kernel at each hit
        coords, depth, displacement, mask, fetched = _raymarch_arrays(
            call, color, empty_coords=math.nan)
        return Drawn(*(torch.from_numpy(x.reshape(batch, channels, h, w)) for x, channels in (
            (coords, 2), (displacement, 1), (depth, 1), (mask, 1))), None,
            torch.from_numpy(fetched.reshape(batch, color.shape[1], h, w)))
    view = compiled_view(call)
    if call.method == "splat":
        check_outside_the_volume("render", call.method, tex, view.height, call.side, batch)
    disp = _numpy(tex.displacement)[:, 0]
    valid = None if tex.mask is None else tex.mask.numpy()[:, 0]
    out_dtype = np.float64 if tex.dtype == torch.float64 else np.float32
    offset = None if tex.offset is None else _numpy(tex.offset)
    # given a colour, the kernel fetches it itself as it writes each pixel, and writes no grid
    fetch = {} if color is None else {"color": _numpy(color)}
    if call.method == "mesh":
        drawn = mesh_cpu.render_mesh(
            disp, valid, view.coeffs, view.front, cam.size, view.near, out_dtype,
            threads=kernel_threads(), offset=offset, **fetch)
    else:
        depth_coeffs = np.concatenate([view.depth_rate, view.height[:, None]], 1)
        drawn = splat_cpu.render_splat(
            disp, valid, view.coeffs, depth_coeffs, view.in_front, cam.size, view.near,
            out_dtype, threads=kernel_threads(), **fetch)
    out, grid, mask = drawn[:3]
    return Drawn(torch.from_numpy(out[:, :2]), torch.from_numpy(out[:, 2:3]),
                 torch.from_numpy(out[:, 3:4]), torch.from_numpy(mask),
                 None if grid is None else torch.from_numpy(grid),
                 None if color is None else torch.from_numpy(drawn[3]))


def _compiled(call: _Call) -> Fragments:
    drawn = run_compiled(call)
    if call.margin == "auto":
        # The kernel already writes the public convention and the fetch's grid.
        return Fragments(drawn.coords, drawn.depth, drawn.mask, drawn.displacement,
                         _KernelGridPlan(drawn.coords, drawn.mask, drawn.grid))
    frame = call.frame.expand(call.batch).to(dtype=call.tex.dtype)
    cam = call.cam.expand(call.batch).to(dtype=call.tex.dtype)
    mask = drawn.mask & _margin_mask(call, frame, cam)
    return _finish(call, torch.nan_to_num(drawn.coords, nan=0.0), drawn.depth, mask,
                   drawn.displacement)


# Every visibility engine, by (method, engine): a new engine gets the whole test matrix
# (tests/test_engine_matrix.py, the metamorphic and property suites) by being listed here.
ENGINES: dict[tuple[str, str], Callable[[_Call], Fragments]] = {
    ("mesh", "torch"): _mesh_torch,
    ("mesh", "compiled"): _compiled,
    ("splat", "torch"): _splat_torch,
    ("splat", "compiled"): _compiled,
    ("two_pass", "torch"): _two_pass_torch,
    ("raymarch", "torch"): _raymarch_torch,
    ("raymarch", "compiled"): _raymarch_compiled,
}
