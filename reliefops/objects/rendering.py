"""Rendering a :class:`~reliefops.objects.box.ReliefObject`: which faces to draw, one batched
:func:`reliefops.render` call over them, and the faces' z-compositing.

:func:`render_object` draws the faces the camera is in front of (at most three), and the
faces that alone hold surface the camera sees (:func:`chosen_faces`), in ONE batched
:func:`reliefops.render` call, and z-composites them, preferring the best-sampled face where
faces agree on the depth (:func:`reliefops.objects.box.face_sampling`).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import weakref
from collections.abc import Callable

import numpy as np
import torch

from reliefops import _validation as V
from reliefops import budget as _budget
from reliefops import engines
from reliefops._cache import TensorCache
from reliefops.engines import mesh_cpu, object_cpu, splat_cpu
from reliefops.engines._threads import kernel_threads, kernels_keep_threads, stand_down
from reliefops.objects.box import (
    _AXIS_OF_FACE,
    ReliefObject,
    _camera_heights,
    _camera_in_box_cpu,
    _camera_local,
    _frame_tensors,
    face_axes,
    face_points,
    face_sampling,
    visible_faces,
)
from reliefops.ops import antialias
from reliefops.ops import shading as _shading
from reliefops.ops.depth import zmin_stack
from reliefops.ops.fetch import sample_texels
from reliefops.ops.projection import compiled_projection
from reliefops.render import EYE_MODES, RENDER_METHODS, SHADINGS, render
from reliefops.types import (
    Camera,
    CubeMap,
    DirectionalLight,
    PointLight,
    ReliefFrame,
    ReliefTexture,
    RenderResult,
)

__all__ = [
    "chosen_faces",
    "render_object",
]


def _texel_normals(points: torch.Tensor, height: torch.Tensor) -> torch.Tensor:
    """Outward unit normals ``(B, 6, 3, H, W)`` of every face's height field, from central
    differences of its surface points ``(B, 6, 3, H, W)`` (NaN where empty); one-sided
    beside an empty texel, NaN where a texel has no valid neighbour along u or v.
    ``height``: ``(B, 6, 3)`` the faces' inward height vectors."""

    def derivative(dim: int) -> torch.Tensor:
        pad = [0, 0] * (points.ndim - 1 - dim)
        nan = float("nan")
        fwd = torch.nn.functional.pad(points.narrow(dim, 1, points.shape[dim] - 1)
                                      - points.narrow(dim, 0, points.shape[dim] - 1),
                                      pad + [0, 1], value=nan)
        bwd = torch.nn.functional.pad(points.narrow(dim, 1, points.shape[dim] - 1)
                                      - points.narrow(dim, 0, points.shape[dim] - 1),
                                      pad + [1, 0], value=nan)
        both = 0.5 * (fwd + bwd)
        one = torch.where(torch.isnan(fwd), bwd, fwd)
        return torch.where(torch.isnan(both), one, both)

    normal = torch.cross(derivative(4), derivative(3), dim=2)
    normal = normal / normal.norm(dim=2, keepdim=True).clamp_min(1e-300)
    # Outward: against the face's inward height (the surface faces the face that sees it).
    inward = (height[..., None, None] * normal).sum(2, keepdim=True)
    return torch.where(inward > 0, -normal, normal)


def _faces_holding(obj: ReliefObject, points: torch.Tensor, quality: torch.Tensor,
                   min_quality: float) -> torch.Tensor:
    """``(Bf, 6, 6, H, W)`` bool: whether face ``j`` also holds the surface point of texel
    ``(k, i, j')`` of face ``k`` (dims: object batch, k, j, H, W): the point projects onto a
    valid texel of face ``j`` sampled at least ``min_quality`` (:func:`face_sampling`), and
    nothing face ``j`` sees there lies more than two texels in front of it (the point is the
    first surface face ``j``'s inward ray meets, up to the reconstruction of steep slopes).
    The diagonal (``j = k``) is False."""
    _, disp, _, mask = obj.stacked()
    dtype = points.dtype
    h, w = obj.face_size
    bp = points.shape[0]
    center = V.broadcast_batch(obj.center.to(dtype), bp)
    rot = V.broadcast_batch(obj.rotation.to(dtype), bp)
    half = V.broadcast_batch(obj.half_extents.to(dtype), bp)
    # Box-local points scaled to [-1, 1]^3: (Bp, 6, H, W, 3)
    rel = points.permute(0, 1, 3, 4, 2) - center[:, None, None, None, :]
    local = (rel @ rot[:, None, None]) / half[:, None, None, None, :]
    M, S, T = face_axes(dtype, points.device)
    a = local @ S.T  # (Bp, 6k, H, W, 6j)
    b = local @ T.T
    depth_j = (1 - local @ M.T) / 2
    col = ((a + 1) / 2 * w - 0.5).round().long().clamp(0, w - 1)
    row = ((b + 1) / 2 * h - 0.5).round().long().clamp(0, h - 1)
    disp = V.broadcast_batch(disp, bp)[:, :, 0]  # (Bp, 6j, H, W)
    valid = V.broadcast_batch(mask, bp)[:, :, 0] & (V.broadcast_batch(quality, bp)[:, :, 0]
                                                     >= min_quality)
    flat = (torch.arange(6, device=points.device) * h)[None, None, None, None, :] + row
    flat = flat * w + col  # index into (6j, H, W)
    seen = disp.reshape(bp, 1, -1).expand(-1, 6, -1).gather(
        2, flat.reshape(bp, 6, -1)).reshape(flat.shape)
    ok = valid.reshape(bp, 1, -1).expand(-1, 6, -1).gather(
        2, flat.reshape(bp, 6, -1)).reshape(flat.shape)
    axis = torch.tensor(_AXIS_OF_FACE, device=points.device)
    full = 2 * half[:, axis]  # (Bp, 6j)
    texel = torch.maximum(2 * (half[:, None, :] * S).norm(dim=-1) / w,
                          2 * (half[:, None, :] * T).norm(dim=-1) / h)  # (Bp, 6j)
    slack = (2 * texel / full)[:, None, None, None, :]
    inside = (a.abs() <= 1) & (b.abs() <= 1)
    holds = ok & inside & (seen >= depth_j - slack) & torch.isfinite(depth_j)
    holds = holds & ~torch.eye(6, dtype=torch.bool, device=points.device)[None, :, None, None, :]
    return holds.permute(0, 1, 4, 2, 3)


def chosen_faces(obj: ReliefObject, cam: Camera, method: str = "mesh") -> torch.Tensor:
    """``(B, 6)`` bool: the faces :func:`render_object` draws for each camera.

    Every face the camera is in front of (:func:`visible_faces`), and every other face that
    holds surface the camera can see and those faces do not: a valid texel whose outward
    normal (estimated from the displacement) faces the camera and whose point no chosen
    front face holds with a sampling quality of at least ``_HOLD_QUALITY``
    (:func:`face_sampling`; a torus's inner wall below its equator, seen through the hole
    from above, is held only by the bottom face). Extra faces are drawn by ``"mesh"`` only
    (from inside their relief volume, or with ``cull="front"`` from beyond the opposite
    plane); the other methods draw the faces in front.

    The part that depends on the object alone (surface points, normals, which faces hold
    which texels) is computed once per object and cached (:func:`_face_choice_data`); per
    camera only the facing test runs: on the CPU by a compiled kernel face by face, which
    stops at a face's first texel that calls for it and skips the faces in front
    (:func:`reliefops.engines.object_cpu.needed_faces`, in float64), elsewhere as torch
    products over every texel (in the object's dtype).
    """
    return _chosen_faces(obj, cam, method, visible_faces(obj, cam))


def _chosen_faces(obj: ReliefObject, cam: Camera, method: str, front: torch.Tensor,
                  eyes: np.ndarray | None = None) -> torch.Tensor:
    """:func:`chosen_faces` given the faces in front ``(B, 6)`` (:func:`visible_faces`) and,
    optionally the CPU cameras' centres ``(Bc, 3)`` float64 (:func:`_camera_in_box_cpu`'s
    first array; computed here where not given)."""
    batch = front.shape[0]
    if method != "mesh":
        # The pre-warp and the splat need the camera outside the relief volume, and only
        # the mesh can cull either side; the ray search is left as it was (measured worse
        # with the extra faces).
        return front
    points, normal, offset, sq_norm, holders = _face_choice_data(obj)
    if eyes is None and points.device.type == "cpu":
        in_box = _camera_in_box_cpu(obj, cam, batch)  # None without numba or off the CPU
        eyes = None if in_box is None else in_box[0]
    if eyes is not None and points.device.type == "cpu":
        h, w = obj.face_size
        eye = np.broadcast_to(eyes, (batch, 3)).copy()
        needed = object_cpu.needed_faces(points.numpy(), normal.numpy(), offset.numpy(),
                                         sq_norm.numpy(), holders.numpy(), eye,
                                         front.numpy(), h * w, _FACING_COSINE)
        return front | torch.from_numpy(needed)
    eye = V.broadcast_batch(cam.center.to(points.dtype), batch)  # (B, 3)
    # Facing the camera, and not at a grazing angle (which covers few pixels and is where
    # every face's estimate of the normal is least sure): n . (e - p) > c |e - p|, with the
    # per-texel n . p and |p|^2 precomputed so a camera costs two matrix products. NaN
    # (empty texels) compares False.
    if points.shape[0] == 1:
        ahead = (normal[0] @ eye.T).T - offset  # (B, N)
        dist2 = (eye * eye).sum(-1, keepdim=True) - 2 * (points[0] @ eye.T).T + sq_norm
    else:
        ahead = (normal @ eye[:, :, None])[..., 0] - offset
        dist2 = (eye * eye).sum(-1, keepdim=True) - 2 * (points @ eye[:, :, None])[..., 0] \
            + sq_norm
    facing = (ahead > 0) & (ahead * ahead > _FACING_COSINE ** 2 * dist2)
    bits = (front.to(torch.uint8) << torch.arange(6, dtype=torch.uint8,
                                                   device=front.device)).sum(1, dtype=torch.uint8)
    covered = (holders & bits[:, None]) != 0  # (B, N)
    needed = (facing & ~covered).reshape(batch, 6, -1).any(dim=2)
    return front | needed


def _in_front(heights: torch.Tensor) -> torch.Tensor:
    """:func:`visible_faces` from :func:`_camera_heights` ``(B, 6)``: ``h < 0`` exactly when
    ``sign * local > half`` (``half - sign * local`` of two distinct floats keeps the sign
    of the exact difference, and ``2 half > 0``), so one camera-to-box transform serves
    both."""
    return heights < 0


_OBJECT_CACHE = TensorCache(16)


def _cached(obj: ReliefObject, name: str, compute: Callable[[], object],
            extra: list[torch.Tensor] = ()):
    """``compute()`` for ``obj``, cached under ``name`` on the identity and in-place version
    of every tensor of the object's box and faces' geometry (displacements, masks, vertex
    offsets) and of the ``extra`` tensors it also reads (the faces' colour), so a render of
    a static object pays for it once and an edited or rebuilt object misses."""
    parts = [obj.center, obj.half_extents, obj.rotation]
    for face in obj.faces:
        parts += [face.displacement] + ([] if face.mask is None else [face.mask])
        parts += [] if face.offset is None else [face.offset]
    parts += list(extra)
    key = (name,) + tuple((id(t), t._version) for t in parts[1:])
    hit = _OBJECT_CACHE.get(parts[0], key)
    if hit is not None and all(ref() is t for ref, t in zip(hit[0], parts[1:], strict=True)):
        return hit[1]
    with torch.no_grad():
        value = compute()
    _OBJECT_CACHE.put(parts[0], (tuple(weakref.ref(t) for t in parts[1:]), value), key)
    return value


def _face_choice_data(obj: ReliefObject) -> tuple[torch.Tensor, ...]:
    """The camera-independent part of :func:`chosen_faces`, over the ``N = 6 H W`` texels of
    the faces in order: world surface points and outward unit normals ``(Bf, N, 3)`` (NaN
    where empty), ``n . p`` and ``|p|^2`` ``(Bf, N)``, and ``(Bf, N)`` uint8 codes whose bit
    ``j`` says that face ``j`` holds the texel's point (:func:`_faces_holding`); cached per
    object (:func:`_cached`)."""
    return _cached(obj, "face_choice", lambda: _compute_face_choice_data(obj))


def _compute_face_choice_data(obj: ReliefObject) -> tuple[torch.Tensor, ...]:
    """:func:`_face_choice_data` uncached."""
    points = face_points(obj)  # (Bf, 6, 3, H, W)
    quality = face_sampling(obj).to(points.dtype)
    normal = _texel_normals(points, _frame_tensors(obj)[3].to(points.dtype))
    offset = obj.stacked_offsets()
    if offset is not None:
        # A rim vertex on the silhouette is edge-on to its own face: it never calls for its
        # face (its neighbours do where the face sees surface others do not).
        rim = (offset != 0).any(dim=2, keepdim=True)
        normal = torch.where(rim, torch.full_like(normal, float("nan")), normal)
    held = _faces_holding(obj, points, quality, _HOLD_QUALITY)  # (Bf, 6k, 6j, H, W)
    weight = (1 << torch.arange(6, dtype=torch.uint8, device=held.device))
    holders = (held.to(torch.uint8) * weight[None, None, :, None, None]).sum(
        2, dtype=torch.uint8)
    bf = points.shape[0]
    points = points.permute(0, 1, 3, 4, 2).reshape(bf, -1, 3).contiguous()
    normal = normal.permute(0, 1, 3, 4, 2).reshape(bf, -1, 3).contiguous()
    value = (points, normal, (normal * points).sum(-1), (points * points).sum(-1),
             holders.reshape(bf, -1))
    return value


_HOLD_QUALITY = 0.2
_FACING_COSINE = 0.25


def _gather_batch(value, index: torch.Tensor, batch: int):
    """Index batched shading inputs (lights, cube maps, per-camera tensors) by camera."""
    if isinstance(value, (list, tuple)):
        return type(value)(_gather_batch(v, index, batch) for v in value)
    if isinstance(value, CubeMap):
        return CubeMap(value.faces[index]) if value.batch == batch and batch > 1 else value
    if isinstance(value, DirectionalLight):
        if batch > 1 and max(value.direction.shape[0], value.color.shape[0]) == batch:
            return DirectionalLight(V.broadcast_batch(value.direction, batch)[index],
                                    V.broadcast_batch(value.color, batch)[index])
        return value
    if isinstance(value, PointLight):
        if batch > 1 and max(value.position.shape[0], value.color.shape[0]) == batch:
            return PointLight(V.broadcast_batch(value.position, batch)[index],
                              V.broadcast_batch(value.color, batch)[index], value.attenuation)
        return value
    if isinstance(value, torch.Tensor) and batch > 1 and value.ndim >= 2 \
            and value.shape[0] == batch:
        return value[index]
    return value


def _object_needs_grad(obj: ReliefObject, cam: Camera) -> bool:
    """Whether the object's geometry (box, faces' displacement or offsets) or the camera asks
    for a gradient."""
    if not torch.is_grad_enabled():
        return False
    sources = [obj.center, obj.half_extents, obj.rotation, cam.K, cam.R, cam.t]
    sources += [x for face in obj.faces for x in (face.displacement, face.offset)]
    return any(x is not None and x.requires_grad for x in sources)


def _largest_texel(obj: ReliefObject) -> torch.Tensor:
    """``(B,)`` the box's largest texel size (world units) over its faces' two axes."""
    _, S, T = face_axes(obj.half_extents.dtype, obj.half_extents.device)
    h, w = obj.face_size
    half = obj.half_extents[:, None, :]
    return torch.maximum(2 * (half * S).norm(dim=-1) / w,
                         2 * (half * T).norm(dim=-1) / h).amax(1).detach()


def _surface_points(result: RenderResult, obj: ReliefObject) -> torch.Tensor:
    """``(N, 3, h, w)`` world point of the surface each sample of a ``render_object`` result
    sees, held fixed on its face: the face's source ``(u, v)`` detached, the displacement the
    bilinear height of that face there (:func:`reliefops.ops.antialias.surface_pixels` for
    objects); 0 where empty."""
    drawn = result.mask
    dtype = result.color.dtype
    n = drawn.shape[0]
    face = torch.where(drawn, result.face, torch.zeros_like(result.face)).long()  # (N, 1, h, w)
    coords = torch.where(drawn, result.coords, torch.zeros_like(result.coords)).detach()
    height, width = obj.face_size
    grid = torch.stack([coords[:, 0] * (2.0 / width) - 1.0,
                        coords[:, 1] * (2.0 / height) - 1.0], dim=-1)
    displacement = V.broadcast_batch(obj.stacked()[1][:, :, 0].to(dtype), n)  # (N, 6, H, W)
    d = torch.nn.functional.grid_sample(displacement, grid, mode="bilinear",
                                        padding_mode="border", align_corners=False)
    d = d.gather(1, face)  # the seen face's
    flat = face.flatten(1)  # (N, h w)

    def of_face(vector):  # (Bo, 6, 3) -> (N, 3, h, w): the seen face's
        vector = V.broadcast_batch(vector.to(dtype), n)
        picked = vector.gather(1, flat[..., None].expand(-1, -1, 3))  # (N, h w, 3)
        return picked.transpose(1, 2).reshape(n, 3, *face.shape[2:])

    origin, u_axis, v_axis, normal = _frame_tensors(obj)
    points = (of_face(origin) + coords[:, 0:1] / width * of_face(u_axis)
              + coords[:, 1:2] / height * of_face(v_axis) + d * of_face(normal))
    return points * drawn.to(dtype)


def _kernels_on_cpu(obj: ReliefObject, cam: Camera, method: str) -> bool:
    """Whether the call would run compiled kernels on several threads
    (:func:`reliefops.engines.compiled_on_threads` of its tensors)."""
    tensors = [obj.center, obj.half_extents, obj.rotation, cam.K, cam.R, cam.t]
    for face in obj.faces:
        tensors += [face.color, face.displacement, face.offset]
    return engines.compiled_on_threads(obj.center.device, method, tensors)


def render_object(obj: ReliefObject, cam: Camera, method: str = "mesh", shading: str = "color",
                  env: CubeMap | None = None, eye: str = "per_pixel", lights=None,
                  margin: int | str = "auto", backend: str = "torch",
                  face_select: str = "sampling", samples: int = 1,
                  **shading_options) -> RenderResult:
    """Render a :class:`ReliefObject`: the visible faces in one batched render, z-composited.

    For every camera, the faces whose plane it is in front of (:func:`visible_faces`, at most
    three) are stacked into the batch dimension of ONE :func:`reliefops.render` call (no loop
    over faces or cameras), each with its own frame (:func:`face_frames`), its mask (empty
    texels never drawn or stretched into) and ``margin="auto"`` (samples that pre-warp beyond
    the face's quad are kept, so silhouettes are not clipped); the per-face results are then
    z-composited per pixel.

    Two faces often see the same surface (a sphere's side is in the +X and the +Z face);
    their depths then differ only by reconstruction error, and a plain z-min would pick
    whichever face happens to reconstruct the surface slightly in front, often the one that
    sees it at a grazing angle (coarse, stretched texels). ``face_select="sampling"``
    (default) therefore takes, among the faces within one texel (the box's largest texel
    size, in camera z) of the nearest sample, the one that samples the surface best
    (:func:`face_sampling`, fetched per pixel at the source texel the render reports);
    ``"nearest"`` is the plain z-min (the lower face index wins exact ties).

    Convention:
        As :func:`reliefops.render`: OpenCV camera, ``depth`` camera z (``+inf`` empty),
        ``coords`` the source texel ``(u, v)`` in the winning face, ``face`` its index
        (0..5 for +X..-Z, -1 where empty). Batched over cameras; an object of batch 1
        broadcasts. Batched ``env`` / lights / per-camera tensors in ``shading_options``
        (leading dim ``B``) are indexed per camera.

    Args:
        obj: the object, batch ``B`` or 1.
        cam: camera(s), batch ``B`` or 1.
        method, shading, env, eye, lights, margin, backend, **shading_options: passed to
            :func:`reliefops.render` unchanged.
        face_select: ``"sampling"`` or ``"nearest"`` (see above).
        samples: 1, 4 or 16 sub-pixel samples per pixel (antialiasing, as
            :func:`reliefops.render`'s ``samples``): each sample's view is the whole object
            render (faces chosen and z-composited per sample), then resolved; ``face`` is
            the drawn sample's nearest the pixel centre.  Where the geometry or camera asks
            for a gradient, ``color`` and ``alpha`` also carry the silhouettes' motion, as
            :func:`reliefops.render`'s (docs/gradients.md).

    Returns:
        :class:`RenderResult` with ``color (B, C, h, w)``, ``depth``/``mask``/``face``
        ``(B, 1, h, w)``, ``coords (B, 2, h, w)`` and ``normal`` when render gives one.

    Raises:
        ReliefValueError: a camera inside (or on) the box: no face sees it from outside, and
            the box representation holds no view from within.

    Example:
        >>> import reliefops as ro
        >>> faces = [ReliefTexture(torch.rand(1, 3, 8, 8), torch.full((1, 1, 8, 8), 0.5))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> K = torch.tensor([[40., 0, 31.5], [0, 40., 31.5], [0, 0, 1]])
        >>> cam = Camera.look_at([0., 0., 5.], [0., 0, 0], [0., -1, 0], K, (64, 64))
        >>> out = render_object(obj, cam)
        >>> float(out.depth[0, 0, 32, 32])  # the cube's middle slab, x_local = 0, seen at z 5 - 0
        5.0
    """
    op = "render_object"
    if not isinstance(obj, ReliefObject):
        V.fail(op, "obj", "a ReliefObject", V._describe(obj), kind=V.ReliefTypeError)
    if not isinstance(cam, Camera):
        V.fail(op, "cam", "a reliefops.Camera", V._describe(cam), kind=V.ReliefTypeError)
    V.check_choice(op, "face_select", face_select, ("sampling", "nearest"))
    if kernel_threads() == 1:
        stand_down()  # no pool thread spins beside a one-thread render (_threads.wake)
    elif _kernels_on_cpu(obj, cam, method):
        # the compiled render's torch ops on one thread, its kernels on all of them (see
        # reliefops.engines._threads.kernels_keep_threads); the pool woken for the faces'
        # views (all of the camera's pixels, as if each saw one face)
        height, width = cam.size
        with kernels_keep_threads(obj.center.device, height * width * cam.batch):
            return render_object(obj, cam, method=method, shading=shading, env=env, eye=eye,
                                 lights=lights, margin=margin, backend=backend,
                                 face_select=face_select, samples=samples, **shading_options)
    V.check_choice(op, "method", method, RENDER_METHODS)
    V.check_choice(op, "samples", samples, antialias.SAMPLES)
    V.check_choice(op, "shading", shading, SHADINGS)
    _shading.check_shading_options(op, shading, shading_options)
    if samples > 1:
        # every sub-pixel sample of every view is one more view of the batch (b * S + s)
        batch = V.check_batch(op, {"obj": obj.batch, "cam": cam.batch})
        views = antialias.subpixel_cameras(cam, batch, samples)
        repeated = obj.repeat_interleave(samples)
        out = render_object(repeated, views, method=method,
                            shading=shading, env=env, eye=eye, lights=lights, margin=margin,
                            backend=backend, face_select=face_select, **shading_options)
        resolved = antialias.resolve(out, batch, samples)
        if not _object_needs_grad(obj, cam):
            return resolved
        # The silhouettes' and occlusion boundaries' motion, as render's (docs/gradients.md)
        points = _surface_points(out, repeated)
        texel = _largest_texel(repeated)  # (Bo,): world units per texel
        color_edges, coverage_edges = antialias.edge_gradients(
            out, antialias.project_surface_points(points, out.mask, views), batch, samples,
            continuity=points.detach() / texel.to(points.dtype)[:, None, None, None])
        return dataclasses.replace(resolved, color=resolved.color + color_edges,
                                   coverage=resolved.coverage + coverage_edges)
    # the cameras in the boxes (on the CPU one compiled call, its eyes reused below)
    in_box = _camera_in_box_cpu(obj, cam, V.check_batch(op, {"obj": obj.batch,
                                                             "cam": cam.batch}))
    heights = _camera_heights(obj, cam) if in_box is None else torch.from_numpy(in_box[2])
    seen = _in_front(heights)
    batch = seen.shape[0]
    inside = ~seen.any(dim=1)
    if bool(inside.any()):
        b = int(inside.nonzero()[0, 0])
        local = _camera_local(obj, cam)[b]
        half = V.broadcast_batch(obj.half_extents, batch)[b]
        V.fail(op, "cam", "outside the object's box (the six faces hold the object as seen "
               "from outside)", f"camera {b} at box-local {[round(x, 4) for x in local.tolist()]}"
               f" inside the box of half extents {[round(x, 4) for x in half.tolist()]}",
               "move the camera out or enlarge the box")
    seen = _chosen_faces(obj, cam, method, seen, None if in_box is None else in_box[0])
    pairs = seen.nonzero()  # (N, 2): camera b, face k; row-major so faces stay sorted per camera
    cam_index, face_index = pairs[:, 0], pairs[:, 1]
    # A camera beyond the face's opposite plane is in front of the face's own (inward)
    # frame; every other camera is in front of the face rewritten about its opposite face.
    beyond = heights[cam_index, face_index] > 1
    if _fused_applies(obj, cam, method, shading, eye, margin, backend, shading_options,
                      pairs.shape[0]):
        return _render_fused(obj, cam, method, face_select, cam_index, face_index, beyond,
                             batch)

    color, disp, normal, mask = obj.stacked()
    offset = obj.stacked_offsets()
    if offset is not None and method != "mesh":
        # Only the mesh draws vertices between texel centres: the other methods keep the rim
        # vertices within half a texel of their centre (those extend_rim=True would add)
        # where they are, at the silhouette's depth, and leave out the rest.
        mask = mask & (offset.abs() <= 0.5).all(dim=2, keepdim=True)
        offset = None
    tex_b = cam_index if color.shape[0] > 1 else torch.zeros_like(cam_index)
    off_b = None if offset is None else (cam_index if offset.shape[0] > 1
                                         else torch.zeros_like(cam_index))
    tex = ReliefTexture(color[tex_b, face_index], disp[tex_b, face_index],
                        None if normal is None else normal[tex_b, face_index],
                        mask[tex_b, face_index],
                        None if offset is None else offset[off_b, face_index])
    frames = _frame_tensors(obj)
    fr_b = cam_index if frames[0].shape[0] > 1 else torch.zeros_like(cam_index)
    origin, u_axis, v_axis, height = (x[fr_b, face_index].to(color.dtype) for x in frames)
    frame = ReliefFrame(origin, u_axis, v_axis, height)
    cams = cam.expand(batch)
    sub_cam = Camera(cams.K[cam_index], cams.R[cam_index], cams.t[cam_index], cam.size)
    options = {name: _gather_batch(value, cam_index, batch)
               for name, value in shading_options.items()}
    result = _render_back_faces(tex, frame, sub_cam, beyond, method=method,
                                shading=shading,
                                env=_gather_batch(env, cam_index, batch), eye=eye,
                                lights=_gather_batch(lights, cam_index, batch), margin=margin,
                                backend=backend, **options)
    tolerance, priority = 0.0, None
    if face_select == "sampling":
        # The sampling quality of the texel each pixel sees, fetched like colour at the
        # source coordinates the render reports (NaN -> 0 where empty).
        quality = _cached(obj, "sampling", lambda: face_sampling(obj)).to(color.dtype)
        q_b = cam_index if quality.shape[0] > 1 else torch.zeros_like(cam_index)
        priority = sample_texels(quality[q_b, face_index], result.coords)
        _, S, T = face_axes(obj.half_extents.dtype, obj.half_extents.device)
        h, w = obj.face_size
        texel = torch.maximum(2 * (obj.half_extents[:, None, :] * S).norm(dim=-1) / w,
                              2 * (obj.half_extents[:, None, :] * T).norm(dim=-1) / h)
        tolerance = float(texel.max())
    return _scatter_and_composite(result, cam_index, face_index, batch, priority, tolerance)


def _render_back_faces(tex: ReliefTexture, frame: ReliefFrame, cam: Camera,
                       beyond: torch.Tensor, **kwargs) -> RenderResult:
    """Render face textures (batch ``N``), each drawn from the side of the surface the
    object's outside is on.

    The faces' frames point inward; a camera outside a face's plane, or between it and the
    opposite plane, sees it from behind. Rewriting a face about its opposite face --
    ``origin' = origin + height``, ``height' = -height``, ``d' = 1 - d``, tangent normal z
    negated -- describes the same surface points with the camera in front (``h' > 0``) and
    the object's outward surfaces facing it, which is what :func:`reliefops.render` draws.
    A camera beyond the opposite plane (``beyond``, ``(N,)`` bool) is in front of the face's
    own frame (``h > 1``), but the surfaces it can see there (a torus's inner wall below the
    equator, seen from above through the hole) face away from that frame's viewer side: those
    items are drawn in their own frame with ``cull="front"`` (the triangles facing away), in
    a second batched call.
    """
    parts = []
    for group, own_frame in ((~beyond, False), (beyond, True)):
        index = group.nonzero()[:, 0]
        if index.numel() == 0:
            continue
        sub = ReliefTexture(tex.color[index], tex.displacement[index],
                            None if tex.normal is None else tex.normal[index], tex.mask[index],
                            None if tex.offset is None else tex.offset[index])
        sub_frame = ReliefFrame(frame.origin[index], frame.u_axis[index], frame.v_axis[index],
                                frame.height[index])
        sub_cam = Camera(cam.K[index] if cam.K.shape[0] > 1 else cam.K,
                         cam.R[index] if cam.R.shape[0] > 1 else cam.R,
                         cam.t[index] if cam.t.shape[0] > 1 else cam.t, cam.size)
        options = {name: _gather_batch(value, index, group.numel())
                   for name, value in kwargs.items()}
        if own_frame:
            parts.append((index, render(sub, sub_frame, sub_cam, cull="front", **options)))
            continue
        flipped_normal = None
        if sub.normal is not None:
            flipped_normal = sub.normal * torch.tensor(
                [1.0, 1.0, -1.0], dtype=sub.normal.dtype,
                device=sub.normal.device)[None, :, None, None]
        # the same (u, v) in the opposite face's frame: the lateral offsets carry over
        front_tex = ReliefTexture(sub.color, 1 - sub.displacement, flipped_normal, sub.mask,
                                  sub.offset)
        front_frame = ReliefFrame(sub_frame.origin + sub_frame.height, sub_frame.u_axis,
                                  sub_frame.v_axis, -sub_frame.height)
        parts.append((index, render(front_tex, front_frame, sub_cam, **options)))
    if len(parts) == 1:
        return parts[0][1]
    order = torch.argsort(torch.cat([index for index, _ in parts]))

    def merge(name):
        values = [getattr(result, name) for _, result in parts]
        if any(v is None for v in values):
            return None
        return torch.cat(values)[order]

    return RenderResult(color=merge("color"), depth=merge("depth"), mask=merge("mask"),
                        coords=merge("coords"), normal=merge("normal"))


def _scatter_and_composite(result: RenderResult, cam_index: torch.Tensor,
                           face_index: torch.Tensor, batch: int,
                           priority: torch.Tensor | None, tolerance: float) -> RenderResult:
    """Place the per-(camera, face) renders into ``(B, S, ...)`` slots (``S <= 3``: the faces
    each camera sees, in face order) and composite over the slots (see
    :func:`reliefops.ops.depth.zmin_stack` for ``priority`` and ``tolerance``)."""
    counts = torch.bincount(cam_index, minlength=batch)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(cam_index.numel(), device=cam_index.device) - starts[cam_index]
    slots = int(counts.max())

    def place(x: torch.Tensor | None, fill) -> torch.Tensor | None:
        if x is None:
            return None
        buf = torch.full((batch, slots, *x.shape[1:]), fill, dtype=x.dtype, device=x.device)
        buf[cam_index, slot] = x
        return buf

    size = result.mask.shape[-2:]
    face = torch.full((batch, slots, 1, *size), -1, dtype=torch.int64, device=result.mask.device)
    face[cam_index, slot] = face_index[:, None, None, None].expand(-1, 1, *size)
    return zmin_stack(place(result.color, 0), place(result.depth, math.inf),
                      place(result.mask, False), place(result.coords, math.nan),
                      place(result.normal, 0), face, priority=place(priority, 0),
                      tolerance=tolerance)


# The methods whose compiled kernel draws the faces' batch for the fused path (the
# rasterisers: they write the z-buffers and coords the composite reads).
_FUSED_METHODS = ("mesh", "splat")


def _fused_applies(obj: ReliefObject, cam: Camera, method: str, shading: str, eye: str,
                   margin, backend: str, shading_options: dict, items: int) -> bool:
    """Whether :func:`_render_fused` draws this call: the compiled visibility engine and
    the kernels' colour fetch are the ones :func:`reliefops.engines.select` picks (so
    ``engines.forced("torch")`` runs the torch references), flat colour with
    ``margin="auto"``, nothing asks for a gradient, and the items' views fit the memory
    budget at once.  Everything else (lit shadings, other backends and margins, gradients,
    batches larger than the budget, invalid options, which the reference path reports) runs
    the per-group :func:`reliefops.render` path."""
    if method not in _FUSED_METHODS or shading != "color" or backend != "torch" \
            or shading_options or eye not in EYE_MODES:
        return False
    if not (isinstance(margin, str) and margin == "auto"):
        return False
    color = obj.faces[0].color
    needs_grad = _object_needs_grad(obj, cam) or (
        torch.is_grad_enabled() and any(f.color.requires_grad for f in obj.faces))
    for stage in ("visibility", "color_batch"):
        # the colour too: the per-group path's render fetches it by the kernels' fetch,
        # which the composite's reproduces (engines.forced("torch", stages=("color_batch",))
        # runs the per-group path, with grid_sample's fetch)
        if not engines.select(stage, device=color.device, method=method,
                              needs_grad=needs_grad, margin=margin, batch=max(items, 1),
                              backend=backend).compiled:
            return False
    if not object_cpu.AVAILABLE or items == 0:
        return False
    height, width = obj.face_size
    outputs, working = _budget.render_estimate(items, cam.size, color.shape[1],
                                               color.element_size(), False, height * width)
    return outputs + working <= _budget.current_budget()


def _fused_face_data(obj: ReliefObject) -> dict:
    """The per-object inputs of :func:`_render_fused`, as the per-group path would build
    them on every call, built once per object and cached (:func:`_cached`, whose key also
    holds the faces' colour here):

    - ``disp``: ``(Bf, 12, H, W)`` NumPy, the six displacements and then the six rewritten
      about their opposite face (``1 - d``, computed in the texture's dtype as
      :func:`_render_back_faces` does);
    - ``mask``: ``(Bf, 6, H, W)`` bool NumPy; ``mask_no_offsets`` the same for the methods
      that keep only the rim vertices within half a texel (see :func:`render_object`);
    - ``offset``: ``(Bf, 6, 2, H, W)`` NumPy or None;
    - ``color``: ``(Bf, 6, C, H, W)`` tensor; ``quality``: ``(Bq, 6, 1, H, W)``
      :func:`face_sampling` in the colour's dtype;
    - ``frames``: the faces' ``origin, u_axis, v_axis, height`` ``(Bo, 6, 3)`` NumPy in the
      colour's dtype (the per-group path casts the frames to it before rewriting them);
    - ``tolerance``: the sampling-aware choice's tolerance, the box's largest texel.
    """
    def compute() -> dict:
        color, disp, _, mask = obj.stacked()
        offset = obj.stacked_offsets()
        mask_no_offsets = mask
        if offset is not None:
            mask_no_offsets = mask & (offset.abs() <= 0.5).all(dim=2, keepdim=True)
        disp = disp.detach()
        return {
            "disp": torch.cat([disp[:, :, 0], 1 - disp[:, :, 0]], dim=1).numpy(),
            "mask": mask[:, :, 0].contiguous().numpy(),
            "mask_no_offsets": mask_no_offsets[:, :, 0].contiguous().numpy(),
            "offset": None if offset is None else offset.detach().contiguous().numpy(),
            "color": color.detach().contiguous(),
            "quality": _cached(obj, "sampling", lambda: face_sampling(obj)).to(
                color.dtype).contiguous(),
            "frames": tuple(x.detach().to(color.dtype).numpy() for x in _frame_tensors(obj)),
            "tolerance": float(_largest_texel(obj).max()),
        }

    colors = [face.color for face in obj.faces]
    return _cached(obj, "fused", compute, extra=colors)


def _item_index(index: torch.Tensor, batch: int) -> torch.Tensor:
    """``index`` into a per-object tensor of batch ``batch`` (0 where it broadcasts)."""
    return index if batch > 1 else torch.zeros_like(index)


def _face_images(stacked: torch.Tensor, object_index: np.ndarray, face: np.ndarray
                 ) -> tuple[torch.Tensor, np.ndarray]:
    """The face images ``(M, C, H, W)`` the items read and each item's row in them:
    ``stacked`` ``(Bs, 6, C, H, W)`` seen as ``Bs * 6`` images (no copy) when the object has
    one batch item, else only the images some item reads (a batch of objects need not copy
    all of its faces).  ``object_index``, ``face``: ``(N,)`` the items' object and face."""
    rows = (object_index if stacked.shape[0] > 1 else np.zeros_like(object_index)) * 6 + face
    images = stacked.reshape(-1, *stacked.shape[2:])
    if stacked.shape[0] == 1:
        return images, rows
    used, rows = np.unique(rows, return_inverse=True)
    return images[torch.from_numpy(used)], rows.reshape(-1)


# The lead in estimated sampling quality (in [0, 1]) that settles the choice between faces
# without grid_sample's exact value: ten times the estimate's worst rounding error
# (reliefops.engines.object_cpu.choose_winners).
_CLEAR_LEAD = 1e-3
# Up to this many face images, :func:`_sample_packed` samples each in a call of its own
# where the padded grid would hold more than _SAMPLE_PADDED_MAX points.
_SAMPLE_CALLS_MAX = 6
_SAMPLE_PADDED_MAX = 4096


def _sample_packed(images: torch.Tensor, packed: np.ndarray, count: np.ndarray,
                   padding: str) -> torch.Tensor:
    """``grid_sample`` (bilinear, ``align_corners=False``) of ``images`` ``(M, C, H, W)`` at
    :func:`reliefops.engines.object_cpu.pack_by_item`'s grid ``packed`` ``(M, 1, L, 2)``:
    ``(M, C, 1, L)``, defined at the first ``count[m]`` slots of each row.

    One image's points often outnumber another's tenfold (the face that sees the surface
    squarely wins most pixels), so one call over the padded grid samples several times the
    points there are: up to ``_SAMPLE_CALLS_MAX`` images (one object's six faces), each is
    sampled at its own points in a call of its own; a batch of objects' many faces, or a
    few points (the padded grid up to ``_SAMPLE_PADDED_MAX``: a call costs more than
    that), in one padded call."""
    grid = torch.from_numpy(packed)
    if images.shape[0] > _SAMPLE_CALLS_MAX or packed.shape[0] * packed.shape[2] \
            <= _SAMPLE_PADDED_MAX:
        return torch.nn.functional.grid_sample(images, grid, mode="bilinear",
                                               padding_mode=padding, align_corners=False)
    values = torch.empty((images.shape[0], images.shape[1], 1, packed.shape[2]),
                         dtype=images.dtype)
    for row in np.flatnonzero(count).tolist():
        values[row:row + 1, :, :, :count[row]] = torch.nn.functional.grid_sample(
            images[row:row + 1], grid[row:row + 1, :, :count[row]], mode="bilinear",
            padding_mode=padding, align_corners=False)
    return values


# Per object, the items' textures of this many sets of items are kept (a camera moving
# around an object draws a few sets of faces over and over).
_ITEM_SETS_KEPT = 8
_ITEM_SETS_LOCK = threading.Lock()


def _item_textures(data: dict, method: str, tex_b: np.ndarray, face: np.ndarray,
                   own: np.ndarray, cam_index: np.ndarray) -> tuple[np.ndarray, ...]:
    """The items' ``(N, H, W)`` displacement as drawn (the face's own where ``own``, else
    rewritten about its opposite face), ``(N, H, W)`` mask and ``(N, 2, H, W)`` lateral
    offsets (None without, or for a method other than the mesh), gathered from
    :func:`_fused_face_data`'s ``data``; the last ``_ITEM_SETS_KEPT`` sets of items are kept
    in ``data`` (the gather copies a few hundred kB a call)."""
    offset_b = None
    if data["offset"] is not None and method == "mesh":
        offset_b = cam_index if data["offset"].shape[0] > 1 else np.zeros_like(cam_index)
    key = (method, tex_b.tobytes(), face.tobytes(), own.tobytes(),
           None if offset_b is None else offset_b.tobytes())
    with _ITEM_SETS_LOCK:  # threads rendering one object share its kept sets
        hit = data.setdefault("items", {}).get(key)
    if hit is not None:
        return hit
    disp = data["disp"][tex_b, face + 6 * (~own)]
    mask = data["mask" if method == "mesh" else "mask_no_offsets"][tex_b, face]
    offset = None if offset_b is None else data["offset"][offset_b, face]
    with _ITEM_SETS_LOCK:
        kept = data["items"]
        while len(kept) >= _ITEM_SETS_KEPT:
            kept.pop(next(iter(kept)))
        kept[key] = (disp, mask, offset)
    return disp, mask, offset


def _render_fused(obj: ReliefObject, cam: Camera, method: str, face_select: str,
                  cam_index: torch.Tensor, face_index: torch.Tensor, beyond: torch.Tensor,
                  batch: int) -> RenderResult:
    """:func:`render_object`'s faces drawn in ONE compiled kernel call and composited by
    :mod:`reliefops.engines.object_cpu`: the result of the per-group path to the bit.

    One item per (camera, face) pair (``cam_index``, ``face_index``, ``(N,)``, sorted by
    camera): a face the camera is behind is drawn rewritten about its opposite face with the
    back faces culled, one seen from beyond its opposite plane (``beyond``) in its own frame
    with the front faces culled, both in the same batch (the kernel culls per item).  The
    composite fetches each drawn pixel's colour once, from its winning face, and the
    sampling quality only where two or more faces are candidates (``grid_sample`` at those
    points gives the values the full-view fetch gives there).

    Args:
        obj, cam, method, face_select: as :func:`render_object`.
        cam_index, face_index: ``(N,)`` int64 the items.
        beyond: ``(N,)`` bool, the camera beyond the face's opposite plane.
        batch: the number of cameras ``B``.

    Returns:
        :class:`RenderResult` ``color (B, C, h, w)``, ``depth``/``mask``/``face``
        ``(B, 1, h, w)``, ``coords (B, 2, h, w)``.
    """
    data = _fused_face_data(obj)
    color = data["color"]
    dtype = color.dtype
    items = cam_index.numel()
    height, width = obj.face_size
    cam_np, face_np = cam_index.numpy(), face_index.numpy()
    own = beyond.numpy()
    tex_b = _item_index(cam_index, color.shape[0]).numpy()
    disp, mask, offset = _item_textures(data, method, tex_b, face_np, own, cam_np)
    origin, u_axis, v_axis, height_axis = data["frames"]
    # the box may be batched where the faces are not (one set of faces, several boxes)
    fr_b = cam_np if origin.shape[0] > 1 else np.zeros_like(cam_np)
    origin, u_axis, v_axis, height_axis = (x[fr_b, face_np] for x in
                                           (origin, u_axis, v_axis, height_axis))
    # origin' = origin + height, height' = -height (in the colour's dtype, as the per-group
    # path rewrites its frames) where the face is drawn about its opposite face
    flip = ~own[:, None]
    origin = np.where(flip, origin + height_axis, origin)
    height_axis = np.where(flip, -height_axis, height_axis)
    K, R, t = (np.broadcast_to(x.detach().numpy(), (batch, *x.shape[1:]))[cam_np].astype(
        np.float64) for x in (cam.K, cam.R, cam.t))
    # cull "back" (+1) for the rewritten faces, "front" (-1) for those seen from beyond
    cull = np.where(own, -1.0, 1.0)
    view = compiled_projection(origin, u_axis, v_axis, height_axis, K, R, t, (height, width),
                               1, cull, batch=items)
    out_dtype = np.float64 if dtype == torch.float64 else np.float32
    threads = kernel_threads()
    scratch = object_cpu.scratch_views(items, cam.size, out_dtype)
    # each item's box of drawn pixels: outside it the scratch views are neither written by
    # the kernel nor read by the composite
    boxes = np.zeros((items, 4), dtype=np.int64)
    if method == "mesh":
        out, _, drawn = mesh_cpu.render_mesh(disp, mask, view.coeffs, view.front, cam.size,
                                             view.near, out_dtype, threads=threads,
                                             offset=offset, outputs=scratch, touched=boxes)
    else:
        boxes[:] = (0, cam.size[0], 0, cam.size[1])
        depth_coeffs = np.concatenate([view.depth_rate, view.height[:, None]], 1)
        out, _, drawn = splat_cpu.render_splat(disp, mask, view.coeffs, depth_coeffs,
                                               view.in_front, cam.size, view.near, out_dtype,
                                               threads=threads, outputs=scratch)
    starts = np.zeros(batch + 1, dtype=np.int64)
    np.cumsum(np.bincount(cam_np, minlength=batch), out=starts[1:])
    sampling = face_select == "sampling"
    tolerance = np.array([data["tolerance"] if sampling else 0.0], dtype=out_dtype)
    # The candidates' sampling quality, as sample_texels fetches it at the source texel the
    # render reports (grid = coords * (2 / W, 2 / H) - 1, border): first estimated, and
    # fetched exactly only where two candidates come close.
    quality, quality_rows = _face_images(data["quality"], cam_np, face_np)
    scale = np.array([2.0 / width, 2.0 / height], out_dtype)
    shift = np.ones(1, out_dtype)
    winner, union, pair_pixel, pair_item = object_cpu.choose_winners(
        out, drawn, boxes, starts, tolerance, sampling, quality[:, 0].numpy(), quality_rows,
        scale, shift, _CLEAR_LEAD)
    if pair_pixel.size:
        points = object_cpu.candidate_points(out, pair_pixel, pair_item, scale, shift)
        pair_rows = quality_rows[pair_item]
        packed, slot, count = object_cpu.pack_by_item(pair_rows, points, quality.shape[0],
                                                      0.0)
        exact = _sample_packed(quality, packed, count, "border")
        object_cpu.prefer_sampled(winner, pair_pixel, pair_item, exact.numpy(), pair_rows,
                                  slot)
    h, w = cam.size
    depth = np.empty((batch, 1, h, w), dtype=out_dtype)
    coords = np.empty((batch, 2, h, w), dtype=out_dtype)
    covered = np.empty((batch, 1, h, w), dtype=np.bool_)
    face = np.empty((batch, 1, h, w), dtype=np.int64)
    # Each drawn pixel's colour from its winning face, as the kernels fetch it (the
    # per-group path's render fetches it there so)
    images, rows = _face_images(color, cam_np, face_np)
    image = np.empty((batch, color.shape[2], h, w), dtype=out_dtype)
    object_cpu.write_winners(out, winner, union, face_np.astype(np.int64), images.numpy(),
                             rows, depth, coords, covered, face, image)
    return RenderResult(color=torch.from_numpy(image), depth=torch.from_numpy(depth),
                        mask=torch.from_numpy(covered), coords=torch.from_numpy(coords),
                        face=torch.from_numpy(face))
