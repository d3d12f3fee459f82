"""The relief texture mapping pipeline: fragments -> fetch -> shade.

``render`` = the fragment stage (:mod:`reliefops.fragments`: pre-warp / rasterisation, which
source texel every pixel sees, by the engine :func:`reliefops.engines.select` picks) + one
offset-texture fetch per attribute through the fragments' fetch plan + per-pixel shading
(:mod:`reliefops.ops.shading`).  It only composes; it holds no maths of its own.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from reliefops import _validation as V
from reliefops import budget as _budget
from reliefops import engines
from reliefops.engines import shade_cpu
from reliefops.engines._threads import (
    kernel_threads,
    kernels_keep_threads,
    one_torch_thread,
    stand_down,
)
from reliefops.fragments import (
    RENDER_METHODS,
    _numpy,
    check_inputs,
    choose,
    fragments,
    geometry_needs_grad,
    make_call,
    run_compiled,
    visible_surface,
)
from reliefops.ops import antialias
from reliefops.ops import fetch as _fetch
from reliefops.ops import shading as _shading
from reliefops.ops.cubemap import cube_atlas
from reliefops.types import (
    Camera,
    CubeMap,
    ReliefFrame,
    ReliefTexture,
    RenderResult,
    _trusted,
)

__all__ = ["render", "SHADINGS", "EYE_MODES", "RENDER_METHODS", "visible_surface"]

# "color" plus the lighting models of reliefops.ops.shading (one table)
SHADINGS = ("color", *_shading.SHADINGS)
EYE_MODES = _shading.EYE_MODES


def _repeat_option(value, samples: int):
    """A batched tensor option (``(B, ...)``) repeated for the sub-pixel views."""
    if isinstance(value, torch.Tensor) and value.ndim > 0:
        return V.repeat_batch(value, samples)
    return value


def _repeat_env(env, samples: int):
    return env.repeat_interleave(samples) if isinstance(env, CubeMap) else env


def _repeat_lights(lights, samples: int):
    if lights is None:
        return None
    many = isinstance(lights, (list, tuple))
    repeated = [type(light)(*(_repeat_option(getattr(light, f.name), samples)
                              for f in dataclasses.fields(light)))
                for light in (lights if many else [lights])]
    return repeated if many else repeated[0]


def _take_views(value, start: int, stop: int, batch: int):
    """Views ``start:stop`` of a batched render input: tensors (``ndim >= 2``, leading dim
    ``batch``), the batched tensors of a type (texture, frame, camera, cube map, light), and
    lists of them; anything of batch 1 (it broadcasts) or unbatched stays as it is."""
    if isinstance(value, (list, tuple)):
        return type(value)(_take_views(v, start, stop, batch) for v in value)
    if isinstance(value, dict):
        return {k: _take_views(v, start, stop, batch) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        parts = [getattr(value, f.name) for f in dataclasses.fields(value)]
        return _trusted(type(value), *(
            p[start:stop] if isinstance(p, torch.Tensor) and p.ndim >= 1
            and p.shape[0] == batch else p for p in parts))
    if isinstance(value, torch.Tensor) and value.ndim >= 2 and value.shape[0] == batch:
        return value[start:stop]
    return value


def _render_budget(tex: ReliefTexture, cam: Camera, batch: int, method: str, margin,
                   shading: str, samples: int) -> int:
    """Views per render call that fit the memory budget (:mod:`reliefops.budget`): the
    whole batch when it fits; raises when not even one view (with its sub-pixel samples)
    fits next to the outputs."""
    height, width = tex.size
    if method == "raymarch":
        texels = 0  # no pre-warp: the ray marcher reads the texture in place
    elif isinstance(margin, int) and not isinstance(margin, bool) and margin > 0:
        texels = (height + 2 * margin) * (width + 2 * margin)
    else:
        texels = height * width  # "auto" and 0: the texture's own grid (at least)
    h, w = cam.size
    return _budget.chunk_for_budget(
        "render", batch, (h * samples, w), tex.color.shape[1], tex.color.element_size(),
        lit=shading != "color", prewarp_texels=texels * samples)


def _render_in_chunks(chunk: int, batch: int, args: tuple, options: dict) -> RenderResult:
    """``render`` of a batch too large for the budget at once, ``chunk`` views per call,
    concatenated (every view is independent of the others, so the result is the same)."""
    parts = []
    for start in range(0, batch, chunk):
        stop = min(start + chunk, batch)
        parts.append(render(*_take_views(args, start, stop, batch),
                            **_take_views(options, start, stop, batch)))
    return RenderResult(*(None if getattr(parts[0], f.name) is None else torch.cat(
        [getattr(p, f.name) for p in parts]) for f in dataclasses.fields(RenderResult)))


def _reflect_kernel_options(tex, env, lights, shading_options) -> dict | None:
    """The options of the compiled CPU reflection (:mod:`reliefops.engines.shade_cpu`) when
    the call's options are ones it implements, else None: a mirror or a blend with the
    albedo (no lights), float reflectivity and Fresnel, an environment on the CPU in the
    texture's dtype."""
    if not (lights is None and isinstance(env, CubeMap) and env.faces.dtype == tex.dtype
            and env.faces.device.type == "cpu"
            and set(shading_options) <= {"reflectivity", "fresnel", "env_filter",
                                         "roughness", "env_lod_bias"}):
        return None
    reflectivity = shading_options.get("reflectivity", 1.0)
    fresnel = shading_options.get("fresnel")
    filtered = {k: shading_options.get(k, default) for k, default in
                (("env_filter", "mip"), ("roughness", 0.0), ("env_lod_bias", 0.0))}
    if any(isinstance(v, torch.Tensor) for v in (reflectivity, fresnel, *filtered.values())):
        return None
    # the torch path's own checks (and errors) on the values
    V.check_unit_float("shade", "reflectivity", reflectivity)
    if fresnel is not None:
        V.check_unit_float("shade", "fresnel", fresnel)
    filtered["roughness"], filtered["env_lod_bias"] = _shading.check_lookup_options(
        "shade", filtered["env_filter"], filtered["roughness"], filtered["env_lod_bias"])
    blend = fresnel is not None or float(reflectivity) != 1.0
    if blend and env.faces.shape[2] != tex.color.shape[1]:
        return None  # the torch path raises the channel mismatch
    return {"reflectivity": float(reflectivity),
            "fresnel": None if fresnel is None else float(fresnel), "blend": blend,
            **filtered}


def _reflect_choice(call, env, lights, backend, shading, shading_options
                    ) -> tuple[engines.Choice, dict | None]:
    """The engine of ``shading="reflect"`` (:func:`reliefops.engines.select`) and the
    kernel's options where it is the compiled one."""
    tex = call.tex
    options = None
    if shading == "reflect":
        options = _reflect_kernel_options(tex, env, lights, shading_options)
    sources = (tex.color, env.faces if isinstance(env, CubeMap) else None, tex.normal)
    needs_grad = call.needs_grad or (torch.is_grad_enabled() and any(
        x is not None and x.requires_grad for x in sources))
    choice = engines.select("reflect", device=tex.device, method=call.method,
                            needs_grad=needs_grad, margin=call.margin, batch=call.batch,
                            shading=shading, backend=backend,
                            kernel_options=options is not None)
    return choice, options


def _reflect_cpu(call, env, eye, reflectivity, fresnel, blend, env_filter, roughness,
                 env_lod_bias):
    """``shading="reflect"`` by the compiled CPU kernels: the mesh or splat kernel fetches
    the world normals (and the albedo where it is blended) as it writes each pixel, as it
    fetches colour, and :func:`reliefops.engines.shade_cpu.reflect_fetched` shades them.  A
    filtered (``"mip"``) or glossy lookup needs every pixel's reflected direction before
    any is looked up (its footprint comes from the neighbours'): the kernel hands them over
    and the torch lookup of :func:`reliefops.ops.shading.shade` follows."""
    tex, frame, cam, batch = call.tex, call.frame, call.cam, call.batch
    dtype = tex.dtype
    # (a NumPy view of each tensor, through detach only where one asks for a gradient:
    # right after a render each distinct torch op costs tens of microseconds)
    normals = _shading.texel_normals(
        tex, frame if frame.origin.dtype == dtype else frame.to(dtype=dtype))
    texture = normals
    if blend:
        # one fetch of albedo and normals (C + 3 channels)
        both = max(tex.color.shape[0], normals.shape[0])
        texture = torch.cat([tex.color.detach().expand(both, -1, -1, -1),
                             normals.detach().expand(both, -1, -1, -1)], dim=1)
    V.check_batch("shade", {"surface": batch, "env": env.batch})
    drawn = run_compiled(call, color=texture)
    depth, mask, fetched = drawn.depth, drawn.mask, drawn.color
    # the kernel's own lookup is the plain point lookup; anything else is deferred
    defer = env_filter == "mip" or roughness > 0
    faces = env.faces
    normal_at = tex.color.shape[1] if blend else 0
    fetched_array = fetched.numpy()
    outputs = shade_cpu.reflect_fetched(
        fetched_array, normal_at, mask.numpy(), _numpy(cube_atlas(faces)), faces.shape[-1],
        _numpy(cam.K), _numpy(cam.R), eye == "per_pixel", reflectivity, fresnel, blend, defer)
    normal = torch.from_numpy(fetched_array[:, normal_at:normal_at + 3])
    if not defer:
        color = torch.from_numpy(outputs)
    else:
        reflected, weight = (torch.from_numpy(x) for x in outputs)
        env_color = _shading.environment_lookup(faces, reflected, mask, env_filter,
                                                roughness, env_lod_bias)
        if blend:
            base = fetched[:, :normal_at]
            color = base + weight * (env_color - base)
        else:
            color = env_color * weight
        color = color * mask.to(color.dtype)
    return RenderResult(color=color, depth=depth, mask=mask, coords=drawn.coords,
                        normal=normal)


def _call_pixels(tex: ReliefTexture, frame: ReliefFrame, cam: Camera) -> int:
    """The pixels a render call draws, all its views' (``_kernels_on_cpu`` checked the
    types)."""
    height, width = cam.size
    return height * width * max(tex.batch, frame.batch, cam.batch)


def _kernels_on_cpu(tex, frame, cam, method) -> bool:
    """Whether a call would run a compiled kernel on several threads
    (:func:`reliefops.engines.compiled_on_threads` of its tensors)."""
    if not (isinstance(tex, ReliefTexture) and isinstance(frame, ReliefFrame)
            and isinstance(cam, Camera)):
        return False  # the checks below name the wrong argument
    return engines.compiled_on_threads(
        tex.device, method, (tex.color, tex.displacement, tex.offset, frame.origin,
                             frame.u_axis, frame.v_axis, frame.height, cam.K, cam.R, cam.t))


def render(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, method: str = "mesh",
           shading: str = "color", env: CubeMap | None = None, eye: str = "per_pixel",
           lights=None, margin: int | str = "auto", backend: str = "torch",
           side: str = "front", cull: str = "back", samples: int = 1,
           **shading_options) -> RenderResult:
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
        samples: 1 (default: one sample at each pixel centre), 4 or 16 sub-pixel samples
            per pixel on a fixed rotated-grid pattern (antialiasing,
            :mod:`reliefops.ops.antialias`): ``color`` is then premultiplied by the coverage
            (the mean over the samples), ``alpha`` the coverage, ``mask`` where any sample
            drew, ``depth`` the nearest sample's, ``coords``/``normal`` those of the drawn
            sample nearest the pixel centre.  Costs about ``samples`` renders.  Where the
            displacement, frame or camera asks for a gradient, ``color`` and ``alpha`` also
            carry the silhouettes' motion (zero-valued edge terms,
            :func:`reliefops.ops.antialias.edge_gradients`); with 1 sample they carry none.
        **shading_options: passed to :func:`reliefops.ops.shading.shade` (``reflectivity``,
            ``fresnel``, ``ambient``, ``specular``, ``shininess``, ``shadows``...).

    Gradients (docs/gradients.md): w.r.t. the colour, displacement, frame and camera, by
    the torch engines (a call that needs them never runs a compiled kernel).  A pixel's
    gradient is that of the surface point its centre sees: at an occlusion boundary the
    front surface's alone, and visibility (which surface, whether any: ``mask``, ``alpha``
    with ``samples=1``) carries none; ``samples > 1`` adds the silhouettes' motion.

    Returns:
        :class:`RenderResult` with ``color (B, C, h, w)`` (0 where empty), ``depth
        (B, 1, h, w)`` (camera z, +inf where empty), ``mask (B, 1, h, w)`` and ``coords
        (B, 2, h, w)`` (NaN where empty); ``normal`` (world, 0 where empty) for lit shadings;
        ``alpha (B, 1, h, w)``: the coverage with ``samples > 1``, else the mask as a float.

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
    if (isinstance(method, str) and method == "two_pass" and torch.get_num_threads() > 1
            and isinstance(tex, ReliefTexture)):
        # The whole call (its checks and fetch too) on one torch thread: see
        # reliefops.engines._threads.one_torch_thread for why that is faster, and it gives
        # the one-thread result bit for bit.
        with one_torch_thread(tex.device):
            return render(tex, frame, cam, method=method, shading=shading, env=env, eye=eye,
                          lights=lights, margin=margin, backend=backend, side=side, cull=cull,
                          samples=samples, **shading_options)
    if kernel_threads() == 1:
        stand_down()  # no pool thread spins beside a one-thread render (_threads.wake)
    elif _kernels_on_cpu(tex, frame, cam, method):
        # A compiled render's torch ops on one thread, its kernels on all of them: see
        # reliefops.engines._threads.kernels_keep_threads (torch's spinning OpenMP workers
        # would take the core the kernel's second thread needs).
        with kernels_keep_threads(tex.device, _call_pixels(tex, frame, cam)):
            return render(tex, frame, cam, method=method, shading=shading, env=env, eye=eye,
                          lights=lights, margin=margin, backend=backend, side=side, cull=cull,
                          samples=samples, **shading_options)
    op = "render"
    batch = check_inputs(op, tex, frame, cam)
    V.check_choice(op, "samples", samples, antialias.SAMPLES)
    V.check_choice(op, "method", method, RENDER_METHODS)
    V.check_choice(op, "shading", shading, SHADINGS)
    # before any work: an unknown option would otherwise surface as shade()'s TypeError
    _shading.check_shading_options(op, shading, shading_options)
    chunk = _render_budget(tex, cam, batch, method, margin, shading, samples)
    if chunk < batch:
        return _render_in_chunks(chunk, batch, (tex, frame, cam), dict(
            method=method, shading=shading, env=env, eye=eye, lights=lights, margin=margin,
            backend=backend, side=side, cull=cull, samples=samples, **shading_options))
    if samples > 1:
        # every sub-pixel sample of every view is one more view of the batch (b * S + s)
        options = {k: _repeat_option(v, samples) for k, v in shading_options.items()}
        if shading == "reflect" and options.get("env_filter", "mip") == "mip":
            # each sample covers 1/S of the pixel's area: its footprint is 1/sqrt(S) of
            # the pixel's across, so its filtered lookup is log2(S)/2 levels sharper
            bias = V.check_finite_float(op, "env_lod_bias", options.get("env_lod_bias", 0.0))
            options["env_lod_bias"] = bias - 0.5 * math.log2(samples)
        out = render(tex.repeat_interleave(samples), frame.repeat_interleave(samples),
                     antialias.subpixel_cameras(cam, batch, samples), method=method,
                     shading=shading, env=_repeat_env(env, samples), eye=eye,
                     lights=_repeat_lights(lights, samples), margin=margin, backend=backend,
                     side=side, cull=cull, **options)
        resolved = antialias.resolve(out, batch, samples)
        if not geometry_needs_grad(tex, frame, cam):
            return resolved
        # The silhouettes' and occlusion boundaries' motion: a zero-valued term with their
        # gradient (docs/gradients.md); the forward value stays the resolve's.
        pixels = antialias.surface_pixels(out, tex.repeat_interleave(samples),
                                          frame.repeat_interleave(samples),
                                          antialias.subpixel_cameras(cam, batch, samples))
        color_edges, coverage_edges = antialias.edge_gradients(out, pixels, batch, samples)
        return dataclasses.replace(resolved, color=resolved.color + color_edges,
                                   coverage=resolved.coverage + coverage_edges)
    V.check_choice(op, "shading", shading, SHADINGS)
    V.check_choice(op, "eye", eye, EYE_MODES)
    V.check_choice(op, "backend", backend, _fetch.BACKENDS)
    call = make_call(op, tex, frame, cam, method, margin, side, cull, batch=batch)
    if shading == "color":
        needs_grad = call.needs_grad or (torch.is_grad_enabled() and tex.color.requires_grad)
        if engines.select("color_batch", device=tex.device, method=method,
                          needs_grad=needs_grad, margin=margin, batch=batch,
                          backend=backend).compiled:
            # Each view's colour is fetched (the same grid_sample, view by view) by the
            # kernel thread that drew it, right after; see mesh_cpu.render_mesh for why one
            # grid_sample of the whole batch afterwards is slower.
            drawn = run_compiled(call, color=tex.color)
            return RenderResult(color=drawn.color, depth=drawn.depth, mask=drawn.mask,
                                coords=drawn.coords)
        found = fragments(call)
        albedo = found.plan.fetch(tex.color, backend, batch)
        return RenderResult(color=albedo, depth=found.depth, mask=found.mask,
                            coords=found.coords)

    choice, reflect_options = _reflect_choice(call, env, lights, backend, shading,
                                              shading_options)
    if choice.compiled and choose(call).compiled:
        # (the reflect stage's choice implies margin "auto" and a mesh or splat call)
        return _reflect_cpu(call, env, eye, **reflect_options)
    found = fragments(call)
    rays = _fetch.pixel_rays(cam.expand(batch), tex.dtype, tex.device)
    coords, mask = found.coords, found.mask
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
        fetched = found.plan.fetch(torch.cat([tex.color, normals_tex], dim=1), backend, batch)
        albedo, normal = fetched[:, :channels], fetched[:, channels:]
    else:
        albedo = found.plan.fetch(tex.color, backend, batch)
        normal = found.plan.fetch(normals_tex, backend, batch)
    # The fetches are already 0 where empty.  Products with the 0/1 mask instead of
    # torch.where (several times slower on CPU); a sum of squares rather than Tensor.norm
    # (over dim 1 it is ~100x slower); the clamp keeps zero normals (empty pixels) at 0 with
    # a finite gradient.
    keep = mask.to(dtype)
    inverse = torch.rsqrt((normal * normal).sum(1, keepdim=True).clamp_min(1e-24))
    normal = normal * (inverse * keep)
    depth = torch.where(mask, found.depth, torch.zeros_like(found.depth))
    position = (cam_b.center[:, :, None, None] + depth * rays) * keep
    sample = _shading.SurfaceSample(
        albedo=albedo, normal=normal, position=position, mask=mask, coords=coords,
        camera_center=cam_b.center, view_axis=cam_b.forward,
        displacement=V.broadcast_batch(tex.displacement, batch), frame=frame_b)
    color = _shading.shade(shading, sample, lights=lights, env=env, eye=eye, **shading_options)
    color = color * keep  # shade already returns 0 where empty; kept as the contract
    return RenderResult(color=color, depth=found.depth, mask=mask, coords=coords,
                        normal=normal)
