"""The relief texture mapping pipeline, composed from the ops.

``render`` = pre-warp (offset map) + perspective texture mapping through the base plane +
one offset-texture fetch per attribute (+ per-pixel shading).  It only composes
:mod:`reliefops.ops`; it holds no maths of its own.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops.engines import mesh_cpu, shade_cpu, splat_cpu
from reliefops.ops import fetch as _fetch
from reliefops.ops import prewarp as _prewarp
from reliefops.ops import shading as _shading
from reliefops.ops.raster import cell_diagonals, rasterize_grid_mesh
from reliefops.types import Camera, CubeMap, ReliefFrame, ReliefTexture, RenderResult

__all__ = ["render", "SHADINGS", "EYE_MODES", "RENDER_METHODS", "visible_surface"]

# "color" plus the lighting models of reliefops.ops.shading (one table)
SHADINGS = ("color", *_shading.SHADINGS)
# The offset-map methods plus the per-pixel ray search, which needs no offset map.
RENDER_METHODS = (*_prewarp.METHODS, "raymarch")
# The methods render draws straight into the view (the pre-warp plane sampled at the pixels'
# base-plane points, see visible_surface); "two_pass" goes through a texture-space offset map.
_DRAWN_IN_VIEW = ("mesh", "splat")
EYE_MODES = _shading.EYE_MODES


def _check_inputs(op, tex, frame, cam):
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


def visible_surface(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, method: str = "mesh",
                    margin: int | str = "auto", side: str = "front", with_rays: bool = True,
                    cull: str = "back") -> dict[str, torch.Tensor]:
    """Which source texel every pixel sees, and at what camera depth.

    The geometric half of :func:`render` (no colour fetched):

    - ``"mesh"``: the warped texel grid (two triangles per cell, the quad's border included)
      rasterised with a z-test.  Composing the pre-warp with the texture mapping, the offset
      map is evaluated exactly at each pixel's base-plane point ``P``: the triangles are
      rasterised at the view's own sample positions, which is the pre-warp plane seen
      through the perspective map, so no second resampling of the offset map happens.
      Attributes are perspective-correct, depth is the triangle's exact camera ``z``.
    - ``"splat"``: the warped texel grid splatted at the view's pixels, likewise the
      pre-warp plane sampled at each pixel's ``P`` (:mod:`reliefops.ops._splat`: each
      vertex's footprint is its own source cell mapped through its first-order model, z-test
      on camera ``z``, walls as lines, one ring of hole filling; a compiled kernel on the
      CPU, :mod:`reliefops.engines.splat_cpu`, and the torch function elsewhere); depth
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
    :func:`reliefops.objects.render_object`).

    Returns:
        dict with ``coords`` ``(B, 2, h, w)`` (NaN where empty), ``grid`` (the same with 0
        where empty: the finite sampling grid of the fetch; None when ``sampling_grid`` is
        given), ``sampling_grid`` (None, or the CPU mesh or splat kernel's ``(B, h, w, 2)``
        ``grid_sample`` grid, zeros-padded), ``mask`` ``(B, 1, h, w)``,
        ``depth`` ``(B, 1, h, w)`` (+inf where empty), ``displacement`` ``(B, 1, h, w)``
        (displacement seen, 0 where empty) and ``rays`` ``(B, 3, h, w)`` (world ray per
        pixel at unit depth; None when ``with_rays=False``).
    """
    op = "render"
    batch = _check_inputs(op, tex, frame, cam)
    V.check_choice(op, "method", method, RENDER_METHODS)
    sign = _prewarp.viewer_sign(side)
    cull_sign = _cull_sign(op, cull, method)
    dtype, device = tex.dtype, tex.device
    tex_size = tex.size
    if margin != "auto" and (isinstance(margin, bool) or not isinstance(margin, int)
                             or margin < 0):
        V.fail(op, "margin", '"auto" or a non-negative int (texels)', repr(margin))
    fused = method in _DRAWN_IN_VIEW and device.type == "cpu" and mesh_cpu.AVAILABLE
    if fused and margin == "auto":
        rays = _fetch.pixel_rays(cam.expand(batch), dtype, device) if with_rays else None
        # The compiled kernel already writes the public convention (NaN coords, +inf depth,
        # 0 displacement where empty) and the fetch's grid_sample grid; its set-up is NumPy
        # float64 on the frames and cameras as given (a few microseconds, where the torch
        # path's small tensor ops cost a fifth of the kernel's time at 256x256).
        values, depth, mask, sampling_grid = _fused_cpu(method, tex, frame, cam, batch, sign,
                                                        cull_sign=cull_sign)
        return {"coords": values[:, :2], "grid": None, "sampling_grid": sampling_grid,
                "mask": mask, "depth": depth, "displacement": values[:, 2:3], "rays": rays}
    frame = frame.expand(batch).to(dtype=dtype, device=device)
    cam = cam.expand(batch).to(dtype=dtype, device=device)
    rays = _fetch.pixel_rays(cam, dtype, device) if with_rays else None
    need_plane = method not in (*_DRAWN_IN_VIEW, "raymarch") or margin != "auto"
    if need_plane:
        plane, z_plane, hit = _fetch.plane_intersections(frame, cam, tex_size)
    eye = _prewarp.frame_coordinates(frame, cam.center, tex_size)
    h = eye[:, 2]

    if method == "raymarch":
        from reliefops.ops.raymarch import raymarch_surface

        found = raymarch_surface(tex, frame, cam, side=side)
        coords, depth, mask = found["coords"], found["depth"], found["mask"]
        displacement = found["displacement"]
        if margin != "auto":
            mask = mask & _within_margin(plane, hit, margin, tex_size)
    elif method in _DRAWN_IN_VIEW:
        near = 1e-6 * float(frame.u_axis.norm(dim=-1).min()) if batch else 0.0  # B = 0: no min
        if fused:
            values, depth, mask, _ = _fused_cpu(method, tex, frame, cam, batch, sign,
                                                cull_sign=cull_sign)
        elif method == "mesh":
            # Front-facing triangles keep the orientation of the flat quad seen from the
            # viewer's side (sign of (a x b).f decides how the texel grid's handedness maps);
            # a camera on the wrong side of the plane sees no front face at all.
            a_x_b = torch.cross(frame.u_axis, frame.v_axis, dim=-1)
            front = -torch.sign((a_x_b * frame.height).sum(-1)) * sign
            front = torch.where(_prewarp.viewer_in_front(h, sign), front * cull_sign,
                                torch.zeros_like(front))
            values, depth, mask = _mesh_torch(tex, frame, cam, front, near, batch)
        else:
            _check_outside_the_volume(op, method, tex, h, sign, batch)
            values, depth, mask = _splat_torch(tex, frame, cam, _prewarp.viewer_in_front(
                h, sign), near, batch)
        coords = values[:, :2]
        displacement = values[:, 2:3]
        if margin != "auto":
            mask = mask & _within_margin(plane, hit, margin, tex_size)
    else:
        _check_outside_the_volume(op, method, tex, h, sign, batch)
        visible_box = None
        if bool(hit.any()):
            pu, pv = plane[:, 0:1][hit], plane[:, 1:2][hit]
            visible_box = torch.stack([pu.min() - 1, pv.min() - 1, pu.max() + 1, pv.max() + 1])
        om = _prewarp.offset_map(tex, frame, cam.center, method=method, margin=margin,
                                 side=side, visible_box=visible_box)
        coords, displacement, mask = _fetch.sample_offset_map(om, plane, tex_size)
        mask = mask & hit
        if margin != "auto":  # the map's cells reach half a texel past its domain
            mask = mask & _within_margin(plane, hit, margin, tex_size)
        safe_h = torch.where(h != 0, h, torch.ones_like(h))[:, None, None, None]
        depth = z_plane * (safe_h - displacement) / safe_h

    depth = torch.where(mask, depth, torch.full_like(depth, float("inf")))
    # Interpolated coordinates can round an ulp past the quad's border; the contract is
    # [0, W] x [0, H] (the clamp passes gradients inside it).
    height, width = tex_size
    coords = torch.cat([coords[:, 0:1].clamp(0.0, float(width)),
                        coords[:, 1:2].clamp(0.0, float(height))], dim=1)
    grid = torch.where(mask, coords, torch.zeros_like(coords))
    displacement = torch.where(mask, displacement, torch.zeros_like(displacement))
    # `grid` is the composed sampling grid with 0 where empty (finite, for the fetch);
    # `coords` the same with NaN there (the public convention).
    coords = torch.where(mask, coords, torch.full_like(coords, float("nan")))
    return {"coords": coords, "grid": grid, "sampling_grid": None, "mask": mask,
            "depth": depth, "displacement": displacement, "rays": rays}


def _cull_sign(op, cull, method) -> float:
    """+1 for ``cull="back"`` (the rasteriser's front-facing triangles drawn), -1 for
    ``cull="front"`` (only the triangles facing away drawn; ``"mesh"`` only)."""
    V.check_choice(op, "cull", cull, ("back", "front"))
    if cull == "front" and method != "mesh":
        V.fail(op, "cull", '"back" for method=' + repr(method)
               + ' (only "mesh" draws triangles that can be culled)', repr(cull))
    return 1.0 if cull == "back" else -1.0


def _check_outside_the_volume(op, method, tex, h, sign, batch):
    """``two_pass`` and ``splat`` cannot draw a camera inside the relief volume (below its
    tallest texel, in front of the plane): a ValueError naming the batch item.  ``h``: the
    cameras' heights, ``(B,)`` or ``(1,)``, a tensor or an array."""
    h = np.broadcast_to(h.detach().cpu().numpy() if isinstance(h, torch.Tensor)
                        else np.asarray(h), (batch,)).astype(np.float64)
    in_front = _prewarp.viewer_in_front(h, 1)
    # displacement is at most 1 (validated): a camera higher than that is above all relief,
    # and the usual case costs no pass over the texture
    if sign < 0 or not bool((in_front & (h <= 1.0)).any()):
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


def _fetch_surface(image: torch.Tensor, surface: dict, backend: str, batch: int
                   ) -> torch.Tensor:
    """One offset-texture fetch of a texel image through the composed sampling grid, 0
    where nothing is seen."""
    if backend == "torch" and surface["sampling_grid"] is not None:
        # The kernel's grid is clamped to the texel centres (= border padding) and points far
        # outside where empty, so zeros padding gives the masked fetch in one pass.
        return F.grid_sample(V.broadcast_batch(image, batch),
                             surface["sampling_grid"].to(image.dtype), mode="bilinear",
                             padding_mode="zeros", align_corners=False)
    if (backend == "opencv" and surface["sampling_grid"] is not None
            and image.dtype == torch.float32):
        # The kernel's grid is 0-padded by construction: one remap, no mask pass.
        return _fetch.remap_on_grid(image, surface["sampling_grid"])
    grid = surface["grid"]
    if grid is None:
        grid = torch.nan_to_num(surface["coords"], nan=0.0)
    fetched = _fetch.sample_finite(image, grid, backend, batch)
    return fetched * surface["mask"].to(fetched.dtype)


def _within_margin(plane: torch.Tensor, hit: torch.Tensor, margin: int,
                   tex_size: tuple[int, int]) -> torch.Tensor:
    """Pixels whose base-plane point lies within ``margin`` texels of the quad: the
    classical quad-bounded relief for ``margin=0``, for the methods that draw in the view."""
    height, width = tex_size
    lo = -float(margin)
    return ((plane[:, 0:1] >= lo) & (plane[:, 0:1] <= width - lo)
            & (plane[:, 1:2] >= lo) & (plane[:, 1:2] <= height - lo) & hit)


def _mesh_torch(tex, frame, cam, front, near, batch):
    """The warped texel grid projected to the view and rasterised (any device)."""
    points, attributes, valid_v = _vertex_points(tex, frame, batch, lateral=True)
    pixels, z = _fetch.project_points(points, cam)
    # Homogeneous pixels K (R X + t): a triangle with vertices behind the near plane is drawn
    # where it is in front of the camera from these (its vertices there have no pixel).
    view = cam.expand(batch) if cam.batch == 1 else cam
    K, R, t = (x.to(points.dtype) for x in (view.K, view.R, view.t))
    homogeneous = (K @ (R @ points.reshape(batch, 3, -1) + t[..., None])).reshape(points.shape)
    in_front = z > near
    pixels = torch.where(in_front, pixels, torch.zeros_like(pixels))
    # w = 1/z in front; behind, any nonzero weight (the rasteriser divides the barycentrics
    # of crossing triangles by it before the shared interpolation multiplies them again)
    inv_z = torch.where(in_front, 1.0 / torch.where(in_front, z, torch.ones_like(z)),
                        -1.0 / torch.clamp(z, max=-near).clamp(max=-1e-300))
    inv_z = torch.where(valid_v, inv_z, torch.zeros_like(z))
    # the triangulation is the texture's (its mask, not the view's near plane)
    diagonal = cell_diagonals(attributes[:, 2:3], valid_v)
    values, weight, mask = rasterize_grid_mesh(pixels, inv_z, valid_v, attributes, cam.size,
                                               front, diagonal=diagonal,
                                               homogeneous=homogeneous, near=near)
    depth = torch.where(mask, 1.0 / torch.where(mask, weight, torch.ones_like(weight)),
                        torch.full_like(weight, float("inf")))
    return values, depth, mask


def _vertex_points(tex, frame, batch, lateral=False):
    """World points ``X(u, v, d) = origin + (u / W) u_axis + (v / H) v_axis + d height`` of the
    texel vertex grid, with its attributes ``(u, v, d)`` and validity.  ``lateral`` (the
    mesh): the texture's ``offset``, if any, moves the vertices' ``(u, v)`` (not their
    attributes)."""
    height, width = tex.size
    coords_v, disp_v, valid_v = _prewarp.texel_vertex_grid(tex)
    disp_v = V.broadcast_batch(disp_v, batch)
    valid_v = V.broadcast_batch(valid_v, batch)
    place = coords_v
    if lateral and tex.offset is not None:
        place = coords_v + V.broadcast_batch(_prewarp.vertex_offsets(tex.offset), batch)
    points = (frame.origin[:, :, None, None]
              + (place[:, 0:1] / width) * frame.u_axis[:, :, None, None]
              + (place[:, 1:2] / height) * frame.v_axis[:, :, None, None]
              + disp_v * frame.height[:, :, None, None])
    attributes = torch.cat([V.broadcast_batch(coords_v, batch), disp_v], dim=1)
    return points, attributes, valid_v


def _splat_torch(tex, frame, cam, in_front, near, batch):
    """The texel vertex grid projected to the view and splatted there (any device):
    :func:`reliefops.ops._splat.splat_warp` with pixels as its grid and camera ``z`` as its
    depth key.  Depth is ``z(P) (h - d) / h``: where the pixel's ray reaches the
    displacement found."""
    from reliefops.ops._splat import VIEW_FILL_ITERATIONS, splat_warp

    height, width = tex.size
    points, attributes, valid = _vertex_points(tex, frame, batch)
    pixels, z = _fetch.project_points(points, cam)
    valid = valid & (z > near) & in_front[:, None, None, None]
    pixels = torch.where(valid, pixels, torch.zeros_like(pixels))
    key = torch.where(valid, z, torch.ones_like(z))
    # The local magnification at fixed displacement, pixels per unit of source u and v (max
    # norm): with c = K R axis / size, d(pixel)/du = (c_xy - pixel c_z) / z.  The links
    # compare each gap with it (a wall is a gap its source step does not explain).
    KR = cam.K @ cam.R
    safe_z = torch.where(valid, z, torch.ones_like(z))
    tangents, steps = [], []
    for axis, size in ((frame.u_axis, width), (frame.v_axis, height)):
        c = (KR @ (axis / size)[..., None])[..., 0][:, :, None, None]  # (B, 3, 1, 1)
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
    basis_inv = torch.linalg.inv(_prewarp._plane_basis(frame, tex.size).double())
    rate = (basis_inv @ cam.R.double().transpose(-1, -2) @ torch.linalg.inv(cam.K.double()))
    ys, xs = torch.meshgrid(torch.arange(cam.size[0], dtype=torch.float64, device=z.device),
                            torch.arange(cam.size[1], dtype=torch.float64, device=z.device),
                            indexing="ij")
    slope = (rate[:, 2, 0, None, None] * xs + rate[:, 2, 1, None, None] * ys
             + rate[:, 2, 2, None, None])[:, None].to(values.dtype)
    h = _prewarp.frame_coordinates(frame, cam.center, tex.size)[:, 2, None, None, None]
    depth = (values[:, 2:3] - h.to(values.dtype)) / slope
    mask = mask & torch.isfinite(depth) & (depth > 0)
    depth = torch.where(mask, depth, torch.full_like(depth, float("inf")))
    return values, depth, mask


def _fused_cpu(method, tex, frame, cam, batch, sign, color=None, cull_sign=1.0):  # noqa: C901
    """``"mesh"`` as :func:`_mesh_torch` or ``"splat"`` as :func:`_splat_torch`, fused into
    one compiled CPU kernel; ``frame`` and ``cam`` as given (batch 1 or ``batch``);
    ``cull_sign`` -1 draws the mesh's triangles facing away instead (``cull="front"``).  Given
    ``color`` (no gradient), also its fetch (see
    :func:`reliefops.engines.mesh_cpu.render_mesh`) as a fifth item, and no sampling grid
    (None)."""
    height, width = tex.size

    def array(tensor):
        return tensor.detach().cpu().numpy().astype(np.float64, copy=False)

    def apply(matrix, vector):  # batched matrix @ vector, batch 1 broadcasting
        return (matrix @ vector[..., None])[..., 0]

    origin, a, b, f = (array(x) for x in (frame.origin, frame.u_axis, frame.v_axis,
                                          frame.height))
    K, R, t = array(cam.K), array(cam.R), array(cam.t)
    # Homogeneous pixel of texel (u, v, d): K (R X + t) = c0 + u c1 + v c2 + d c3.
    KR = K @ R
    c0 = apply(KR, origin) + apply(K, t)
    c1, c2, c3 = apply(KR, a / width), apply(KR, b / height), apply(KR, f)
    c0, c1, c2, c3 = np.broadcast_arrays(c0, c1, c2, c3)
    coeffs = np.broadcast_to(np.stack([c0, c1, c2, c3], axis=1), (batch, 4, 3))
    # Front-facing triangles keep the orientation of the flat quad seen from the viewer's
    # side: the sign of (a x b).f decides how the texel grid's handedness maps to the view.
    # A camera on the wrong side of the plane, or in it, sees no front face at all; its
    # height h = (a x b).(C - O) / (a x b).f (in units of `height`, as frame_coordinates).
    a_x_b = np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                      a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=-1)  # (np.cross costs more)
    center = -apply(np.swapaxes(R, -1, -2), t)
    facing = (a_x_b * f).sum(-1)
    h = (a_x_b * (center - origin)).sum(-1) / np.where(facing != 0, facing, 1.0)
    above = _prewarp.viewer_in_front(h, sign)
    if method == "splat":
        _check_outside_the_volume("render", method, tex, h, sign, batch)
    front = np.broadcast_to(np.where(above, -np.sign(facing) * sign * cull_sign, 0.0),
                            (batch,))
    near = 1e-6 * float(np.sqrt((a * a).sum(-1)).min()) if batch else 0.0
    disp = tex.displacement.detach()[:, 0].numpy()
    valid = None if tex.mask is None else tex.mask[:, 0].numpy()
    fetch = fetched = None
    if color is not None:
        fetched = torch.empty((batch, color.shape[1], *cam.size), dtype=color.dtype)

        def fetch(b0, b1, grid_chunk):
            # the same grid_sample as _fetch_surface, on this chunk of views
            image = color if color.shape[0] == 1 else color[b0:b1]
            grid_t = torch.from_numpy(grid_chunk)
            fetched[b0:b1] = F.grid_sample(image.expand(b1 - b0, -1, -1, -1), grid_t,
                                           mode="bilinear", padding_mode="zeros",
                                           align_corners=False)

    out_dtype = np.float64 if tex.dtype == torch.float64 else np.float32
    if method == "mesh":
        offset = None if tex.offset is None else tex.offset.detach().numpy()
        out, grid, mask = mesh_cpu.render_mesh(
            disp, valid, coeffs, front, cam.size, near, out_dtype,
            threads=torch.get_num_threads(), fetch=fetch, offset=offset)
    else:
        # Depth where each pixel's ray reaches the displacement found: the ray of pixel p at
        # unit camera depth changes height at the rate q . p, q = n R^T K^-1 with n the
        # third row of the frame basis' inverse, (a x b) / ((a x b) . f).
        q = apply(np.swapaxes(np.linalg.inv(K), -1, -2),
                  apply(R, a_x_b / np.where(facing != 0, facing, 1.0)[:, None]))
        depth_coeffs = np.concatenate([np.broadcast_to(q, (batch, 3)),
                                       np.broadcast_to(h[:, None], (batch, 1))], 1)
        out, grid, mask = splat_cpu.render_splat(
            disp, valid, coeffs, depth_coeffs, np.broadcast_to(above, (batch,)), cam.size, near,
            out_dtype, threads=torch.get_num_threads(), fetch=fetch)
    packed = torch.from_numpy(out)
    sampling_grid = None if grid is None else torch.from_numpy(grid)
    found = packed[:, :3], packed[:, 3:4], torch.from_numpy(mask), sampling_grid
    return found if color is None else (*found, fetched)


def _fused_reflect_options(tex, env, lights, backend, method, margin, shading,
                           shading_options) -> dict | None:
    """The options of the compiled CPU reflection (:mod:`reliefops.engines.shade_cpu`) when it
    applies to this call, else None (the torch path runs): a mirror or a blend with the
    albedo (no lights), float reflectivity and Fresnel, nothing that asks for a gradient."""

    if not (shading == "reflect" and backend == "torch" and method in _DRAWN_IN_VIEW
            and margin == "auto" and lights is None and shade_cpu.AVAILABLE
            and tex.device.type == "cpu" and isinstance(env, CubeMap)
            and env.faces.dtype == tex.dtype and env.faces.device.type == "cpu"
            and set(shading_options) <= {"reflectivity", "fresnel"}):
        return None
    reflectivity = shading_options.get("reflectivity", 1.0)
    fresnel = shading_options.get("fresnel")
    if isinstance(reflectivity, torch.Tensor) or isinstance(fresnel, torch.Tensor):
        return None
    # the torch path's own checks (and errors) on the values
    V.check_unit_float("shade", "reflectivity", reflectivity)
    if fresnel is not None:
        V.check_unit_float("shade", "fresnel", fresnel)
    blend = fresnel is not None or float(reflectivity) != 1.0
    if blend and env.faces.shape[2] != tex.color.shape[1]:
        return None  # the torch path raises the channel mismatch
    sources = (tex.color, tex.displacement, env.faces) + (
        () if tex.normal is None else (tex.normal,))
    if torch.is_grad_enabled() and any(t.requires_grad for t in sources):
        return None
    return {"reflectivity": float(reflectivity),
            "fresnel": None if fresnel is None else float(fresnel), "blend": blend}


def _reflect_cpu(tex, frame, cam, env, eye, surface, batch, reflectivity, fresnel, blend):
    """``shading="reflect"`` by the compiled CPU kernel on the mesh kernel's grid."""
    from reliefops.ops.cubemap import _atlas

    dtype = tex.dtype
    normals = _shading.texel_normals(tex, frame.to(dtype=dtype))
    cam_b = cam.expand(batch)
    K_inv = torch.linalg.inv(cam_b.K.double())
    rays = (cam_b.R.double().transpose(-1, -2) @ K_inv).numpy()
    axis = cam_b.forward.double()
    axis = (axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-300)).numpy()
    V.check_batch("shade", {"surface": batch, "env": env.batch})
    color, normal = shade_cpu.reflect_on_grid(
        surface["sampling_grid"].numpy(), surface["mask"].numpy(), normals.detach().numpy(),
        tex.color.detach().numpy() if blend else None, _atlas(env.faces).detach().numpy(),
        env.faces.shape[-1], rays, axis, eye == "per_pixel", reflectivity, fresnel)
    return RenderResult(color=torch.from_numpy(color), depth=surface["depth"],
                        mask=surface["mask"], coords=surface["coords"],
                        normal=torch.from_numpy(normal))


def render(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, method: str = "mesh",
           shading: str = "color", env: CubeMap | None = None, eye: str = "per_pixel",
           lights=None, margin: int | str = "auto", backend: str = "torch",
           side: str = "front", cull: str = "back", **shading_options) -> RenderResult:
    """Render a relief texture from a camera (batched).

    Convention:
        Cameras follow OpenCV (``x_cam = R X + t``, +z forward, +y down, pixel centres at
        integers); the frame places texel ``(u, v)`` at
        ``origin + (u / W) u_axis + (v / H) v_axis + d height``; ``coords`` are source texel
        coordinates (``u`` first, texel centres at half integers); depth is camera ``z``.

    The pipeline of Oliveira et al. and Fujita-Kanai: the pre-warp writes an offset map
    (which source texel lands where on the base plane), each pixel's ray meets the base
    plane at ``P``, the offset map there gives the source texel, and one bilinear fetch per
    attribute reads colour (and normals for shading).  Per-pixel depth is exact:
    ``z(X) = z(P) (h - d) / h``.

    Edge cases: a camera behind or in the base plane (``h <= 0`` for ``side="front"``) sees
    nothing: empty mask, zero colour, ``+inf`` depth, NaN coords, and no error.  A camera
    inside the relief volume (below its tallest texel) is drawn exactly by ``"mesh"``, which
    rasterises the relief directly, and by ``"raymarch"``; ``"two_pass"`` raises a
    ``ValueError`` there, since its pre-warp is undefined (``1 + k3 d <= 0``), and so does
    ``"splat"``, whose footprints reach a few pixels (``_splat._MAX_LINK_GAP``) while texels
    next to such a camera are magnified without bound.

    Args:
        tex: :class:`ReliefTexture`, batch ``B`` or 1.
        frame: :class:`ReliefFrame`, batch ``B`` or 1.
        cam: :class:`Camera`, batch ``B`` or 1 (one texture, many cameras broadcasts).
        method: ``"mesh"`` (default, exact and hole-free), ``"two_pass"`` (Oliveira's serial
            warp), ``"splat"`` (point splats with hole filling, for views of up to a few
            pixels per texel) or ``"raymarch"`` (per-pixel
            linear + binary search of the height field, no pre-warp:
            :mod:`reliefops.ops.raymarch`).
        shading: ``"color"``, ``"lambert"``, ``"phong"`` or ``"reflect"``.
        env: :class:`CubeMap` for ``"reflect"``.
        eye: ``"per_pixel"`` (true incident direction) or ``"constant"`` (the seed's
            constant-eye reflection: the camera's viewing axis for the whole image).
        lights: a light or a list of lights for ``"lambert"``/``"phong"``.
        margin: ``"auto"`` (relief that projects beyond the quad is kept) or a non-negative
            int of texels (0: the classical quad-bounded result).
        backend: ``"torch"`` (``grid_sample``, differentiable) or ``"opencv"``
            (``cv2.remap`` with ``WARP_RELATIVE_MAP``) for the offset-texture fetch.
        side: ``"front"`` (default: the camera on the side ``height`` points to) or
            ``"back"`` (the camera on the other side, seeing the surface from below: object
            faces whose displacement is measured inward).
        cull: ``"back"`` (default) or ``"front"`` (``"mesh"`` only: draw the triangles
            facing away from the viewer's side instead, see :func:`visible_surface`).
        **shading_options: passed to :func:`reliefops.ops.shading.shade` (``reflectivity``,
            ``fresnel``, ``ambient``, ``specular``, ``shininess``, ``shadows``...).

    Returns:
        :class:`RenderResult` with ``color (B, C, h, w)`` (0 where empty), ``depth
        (B, 1, h, w)`` (camera z, +inf where empty), ``mask (B, 1, h, w)`` and ``coords
        (B, 2, h, w)`` (NaN where empty); ``normal`` (world, 0 where empty) for lit shadings.

    Example:
        >>> import reliefops as ro
        >>> tex = ro.ReliefTexture(torch.rand(1, 3, 32, 32), torch.rand(1, 1, 32, 32) * 0.5)
        >>> frame = ro.ReliefFrame.from_quad([0., 0, 0], (1.0, 1.0), height_scale=0.2)
        >>> K = torch.tensor([[60., 0, 31.5], [0, 60., 31.5], [0, 0, 1]])
        >>> cam = ro.Camera.look_at([0.3, -0.4, -2.0], [0., 0, 0], [0., -1, 0], K, (64, 64))
        >>> out = ro.render(tex, frame, cam)
        >>> out.color.shape, out.depth.shape
        (torch.Size([1, 3, 64, 64]), torch.Size([1, 1, 64, 64]))
    """
    op = "render"
    batch = _check_inputs(op, tex, frame, cam)
    V.check_choice(op, "shading", shading, SHADINGS)
    V.check_choice(op, "eye", eye, EYE_MODES)
    V.check_choice(op, "backend", backend, _fetch.BACKENDS)
    cull_sign = _cull_sign(op, cull, method)
    if shading == "color" and shading_options:
        V.fail(op, "shading_options", 'empty for shading="color"',
               ", ".join(sorted(shading_options)), "choose a lit shading or drop them")
    if (shading == "color" and backend == "torch" and method in _DRAWN_IN_VIEW
            and margin == "auto"
            and batch > 1 and tex.device.type == "cpu" and mesh_cpu.AVAILABLE
            and not (torch.is_grad_enabled() and tex.color.requires_grad)):
        # A batch on the CPU: each view's colour is fetched (the same grid_sample, view by
        # view) by the kernel thread that drew it, right after; see mesh_cpu.render_mesh
        # for why one grid_sample of the whole batch afterwards is slower.
        with torch.no_grad():
            values, depth, mask, _, color = _fused_cpu(method, tex, frame, cam, batch,
                                                       _prewarp.viewer_sign(side),
                                                       color=tex.color, cull_sign=cull_sign)
        return RenderResult(color=color, depth=depth, mask=mask, coords=values[:, :2])
    fused_reflect = _fused_reflect_options(tex, env, lights, backend, method, margin,
                                           shading, shading_options)
    surface = visible_surface(tex, frame, cam, method=method, margin=margin, side=side,
                              with_rays=shading != "color" and fused_reflect is None, cull=cull)
    coords, mask = surface["coords"], surface["mask"]
    if fused_reflect is not None and surface["sampling_grid"] is not None:
        return _reflect_cpu(tex, frame, cam, env, eye, surface, batch, **fused_reflect)
    if surface["rays"] is None and shading != "color":
        surface["rays"] = _fetch.pixel_rays(cam.expand(batch), tex.dtype, tex.device)
    if shading == "color":
        albedo = _fetch_surface(tex.color, surface, backend, batch)
        return RenderResult(color=albedo, depth=surface["depth"], mask=mask, coords=coords)


    dtype, device = tex.dtype, tex.device
    frame_b = frame.expand(batch).to(dtype=dtype, device=device)
    cam_b = cam.expand(batch).to(dtype=dtype, device=device)
    # The frame as given (not expanded): one texture seen by N cameras converts its normals
    # once (and texel_normals caches them across calls).
    normals_tex = _shading.texel_normals(tex, frame.to(dtype=dtype, device=device))
    channels = tex.color.shape[1]
    if backend == "torch" and normals_tex.shape[0] == tex.color.shape[0]:
        # Colour and normals through one fetch: one grid_sample of C + 3 channels costs
        # less than two calls.
        fetched = _fetch_surface(torch.cat([tex.color, normals_tex], dim=1), surface,
                                 backend, batch)
        albedo, normal = fetched[:, :channels], fetched[:, channels:]
    else:
        albedo = _fetch_surface(tex.color, surface, backend, batch)
        normal = _fetch_surface(normals_tex, surface, backend, batch)
    # The fetches are already 0 where empty.  Products with the 0/1 mask instead of
    # torch.where (several times slower on CPU); a sum of squares rather than Tensor.norm
    # (over dim 1 it is ~100x slower); the clamp keeps zero normals (empty pixels) at 0 with
    # a finite gradient.
    keep = mask.to(dtype)
    inverse = torch.rsqrt((normal * normal).sum(1, keepdim=True).clamp_min(1e-24))
    normal = normal * (inverse * keep)
    depth = torch.where(mask, surface["depth"], torch.zeros_like(surface["depth"]))
    position = (cam_b.center[:, :, None, None] + depth * surface["rays"]) * keep
    sample = _shading.SurfaceSample(
        albedo=albedo, normal=normal, position=position, mask=mask, coords=coords,
        camera_center=cam_b.center, view_axis=cam_b.forward,
        displacement=V.broadcast_batch(tex.displacement, batch), frame=frame_b)
    color = _shading.shade(shading, sample, lights=lights, env=env, eye=eye, **shading_options)
    color = color * keep  # shade already returns 0 where empty; kept as the contract
    return RenderResult(color=color, depth=surface["depth"], mask=mask, coords=coords,
                        normal=normal)
