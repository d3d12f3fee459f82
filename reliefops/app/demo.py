"""The built-in scene of ``reliefops demo``: a procedural relief texture, a procedural object
and a procedural cube-map environment, all generated in code (no downloads).

Convention:
    The world is OpenCV-like with ``-y`` up (a camera built with ``up = (0, -1, 0)`` sees
    ``-y`` at the top of its image).  The relief lies in the ``z = 0`` plane, ``1 x 1`` world
    units, rising toward ``-z`` (``ReliefFrame.from_quad``); the cameras sit on the ``-z``
    side.  The environment's sky is toward ``-y``, its ground toward ``+y``.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from tqdm import tqdm

from reliefops import budget as _budget
from reliefops.io import save_cubemap, save_object, save_relief, save_render, write_image
from reliefops.objects import ReliefObject, object_from_sdf, render_object
from reliefops.ops.cubemap import face_directions
from reliefops.render import render
from reliefops.types import Camera, CubeMap, DirectionalLight, ReliefFrame, ReliefTexture

__all__ = ["demo_texture", "demo_frame", "demo_environment", "demo_object", "demo_lights",
           "orbit_cameras", "intrinsics", "environment_background", "sky", "run_demo", "UP",
           "check_demo_budget"]

UP = (0.0, -1.0, 0.0)


def _smoothstep(edge0: float, edge1: float, x: torch.Tensor) -> torch.Tensor:
    t = ((x - edge0) / (edge1 - edge0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def demo_texture(size: int = 128, dtype: torch.dtype = torch.float32) -> ReliefTexture:
    """A ``size x size`` relief: a 4 x 4 grid of rounded studs (domes on square plinths) and
    a raised ring in the middle, with a tiled colour pattern and its analytic normal map.

    The displacement is a smooth function of ``(u, v)``; the normal map is its exact
    gradient in tangent space for the demo frame's aspect (``1 x 1`` quad, height 0.15), so
    lighting and reflections follow the same surface the pre-warp draws.
    """
    coords = (torch.arange(size, dtype=torch.float64) + 0.5) / size  # texel centres in [0, 1]
    y, x = torch.meshgrid(coords, coords, indexing="ij")
    cell_x, cell_y = (x * 4) % 1 - 0.5, (y * 4) % 1 - 0.5  # position inside a stud cell
    radius = torch.sqrt(cell_x**2 + cell_y**2)
    plinth = _smoothstep(0.46, 0.40, torch.maximum(cell_x.abs(), cell_y.abs())) * 0.25
    dome = torch.sqrt((0.30**2 - radius**2).clamp_min(0)) / 0.30 * 0.55
    ring_r = torch.sqrt((x - 0.5) ** 2 + (y - 0.5) ** 2)
    ring = torch.exp(-(((ring_r - 0.30) / 0.035) ** 2)) * 0.9
    displacement = torch.maximum(plinth + dome, ring).clamp(0, 1)

    tile = ((x * 4).floor() + (y * 4).floor()) % 2
    hue = 2 * math.pi * (0.15 * (x * 4).floor() + 0.11 * (y * 4).floor())
    base = torch.stack([0.55 + 0.35 * torch.cos(hue), 0.55 + 0.35 * torch.cos(hue - 2.1),
                        0.55 + 0.35 * torch.cos(hue + 2.1)])
    grout = torch.tensor([0.35, 0.33, 0.30], dtype=torch.float64)[:, None, None]
    color = torch.where(plinth[None] > 0.01, base * (0.85 + 0.15 * tile), grout)
    gold = torch.tensor([0.95, 0.75, 0.3], dtype=torch.float64)[:, None, None]
    color = torch.where(ring[None] > displacement[None] - 1e-9, gold * (0.6 + 0.4 * ring),
                        color)

    # Tangent-space normal of the height field X = (u/W) u_axis + (v/H) v_axis + d height with
    # |u_axis| = |v_axis| = 1 and |height| = 0.15: n ~ (-0.15 dd/dx, -0.15 dd/dy, 1).
    ddy, ddx = torch.gradient(displacement, spacing=(1.0 / size, 1.0 / size))
    normal = torch.stack([-0.15 * ddx, -0.15 * ddy, torch.ones_like(ddx)])
    normal = normal / normal.norm(dim=0, keepdim=True)
    return ReliefTexture(color[None].to(dtype), displacement[None, None].to(dtype),
                         normal[None].to(dtype))


def demo_frame(dtype: torch.dtype = torch.float32) -> ReliefFrame:
    """The relief's frame: a ``1 x 1`` quad centred at the origin, relief height 0.15."""
    return ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0), height_scale=0.15)


def sky(directions: torch.Tensor) -> torch.Tensor:
    """The demo environment's colour along ``(..., 3, ...)`` world directions (dim -3 is
    xyz; any length): a blue sky toward ``-y`` with a sun, a bright horizon, and a
    checkered ground toward ``+y`` (so reflections show structure)."""
    d = directions / directions.norm(dim=-3, keepdim=True).clamp_min(1e-12)
    x, up, z = d.select(-3, 0), -d.select(-3, 1), d.select(-3, 2)
    sky_col = torch.stack([0.25 + 0.45 * (1 - up), 0.45 + 0.35 * (1 - up), 0.95 + 0 * up], -3)
    sun_dir = torch.tensor([0.5, 0.6, -0.62], dtype=d.dtype, device=d.device)
    sun_dir = sun_dir / sun_dir.norm()
    cos_sun = x * sun_dir[0] + up * sun_dir[1] + z * sun_dir[2]
    sun = torch.exp((cos_sun - 1) * 400)[..., None, :, :] if d.ndim >= 3 else 0
    sky_col = sky_col + 2.0 * sun * torch.tensor([1.0, 0.9, 0.7], dtype=d.dtype,
                                                 device=d.device).view(3, 1, 1)
    # Ground: project onto the plane 1 unit below and checker it, softly and fading toward
    # the horizon, so the cube map does not alias the pattern.
    depth = (-up).clamp_min(1e-3)
    gx, gz = x / depth, z / depth
    checker = 0.5 + 0.5 * torch.tanh(3 * torch.sin(math.pi * gx) * torch.sin(math.pi * gz))
    checker = 0.5 + (checker - 0.5) * _smoothstep(0.05, 0.35, -up)
    ground = torch.stack([0.25 + 0.35 * checker, 0.22 + 0.25 * checker,
                          0.18 + 0.1 * checker], -3)
    horizon = torch.exp(-(up / 0.08) ** 2)[..., None, :, :]
    blend = _smoothstep(-0.02, 0.02, up)[..., None, :, :]
    color = blend * sky_col + (1 - blend) * ground
    return color + 0.35 * horizon


def demo_environment(face_size: int = 64, dtype: torch.dtype = torch.float32) -> CubeMap:
    """The procedural environment as a ``(1, 6, 3, S, S)`` cube map (sampled at the face
    texel centres)."""
    directions = face_directions(face_size, dtype=torch.float64)  # (6, 3, S, S)
    return CubeMap(sky(directions)[None].to(dtype))


def demo_object(resolution: int = 48, dtype: torch.dtype = torch.float32) -> ReliefObject:
    """A procedural object as six relief textures on a box: a bumpy rounded superellipsoid,
    striped by height (built with :func:`reliefops.objects.object_from_sdf`)."""
    def sdf(points: torch.Tensor) -> torch.Tensor:
        # A rounded superellipsoid (|x|^4 + |y|^4 + |z|^4 = r^4) with gentle bumps.
        p = points.abs()
        blob = (p[:, 0] ** 4 + p[:, 1] ** 4 + p[:, 2] ** 4) ** 0.25 - 0.6
        bumps = 0.035 * torch.sin(9 * points[:, 0]) * torch.sin(9 * points[:, 1]) * torch.sin(
            9 * points[:, 2])
        return blob + bumps

    def color(points: torch.Tensor) -> torch.Tensor:
        stripes = 0.5 + 0.5 * torch.cos(points[:, 1] * 18)
        return torch.stack([0.85 - 0.4 * stripes, 0.35 + 0.4 * points[:, 0].abs(),
                            0.3 + 0.55 * stripes], dim=1).clamp(0, 1)

    return object_from_sdf(sdf, center=torch.zeros(3), half_extents=torch.tensor(
        [0.68, 0.68, 0.68]), resolution=resolution, color_fn=color, normals=True, dtype=dtype)


def intrinsics(size: tuple[int, int], fov_deg: float = 40.0,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A ``(3, 3)`` pinhole ``K`` with the principal point at the image centre (OpenCV:
    ``((w - 1) / 2, (h - 1) / 2)``) and the given horizontal field of view."""
    h, w = size
    f = 0.5 * w / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]],
                        dtype=dtype)


def orbit_cameras(views: int, radius: float, elevation_deg: float, size: tuple[int, int],
                  fov_deg: float = 40.0, target=(0.0, 0.0, 0.0), axis: str = "-z",
                  start_deg: float = 0.0, sweep_deg: float = 360.0,
                  dtype: torch.dtype = torch.float32) -> Camera:
    """``views`` cameras on a circle around ``target``, batched into one :class:`Camera`.

    ``axis="-z"``: the circle is tilted ``elevation_deg`` away from the ``-z`` axis (views of
    a relief facing ``-z``, all on its front side); ``axis="y"``: the classic turntable about
    the vertical (``-y`` up) axis at ``elevation_deg`` above the horizon (objects).  Azimuths
    run from ``start_deg`` over ``sweep_deg`` in equal steps.
    """
    step = sweep_deg / views if sweep_deg % 360 == 0 else sweep_deg / max(views - 1, 1)
    az = torch.tensor([math.radians(start_deg + i * step) for i in range(views)],
                      dtype=torch.float64)
    el = math.radians(elevation_deg)
    if axis == "-z":
        eye = torch.stack([math.sin(el) * torch.cos(az), math.sin(el) * torch.sin(az),
                           torch.full_like(az, -math.cos(el))], dim=1)
    elif axis == "y":
        eye = torch.stack([math.cos(el) * torch.sin(az), torch.full_like(az, -math.sin(el)),
                           -math.cos(el) * torch.cos(az)], dim=1)
    else:
        raise ValueError(f"orbit_cameras: `axis` must be '-z' or 'y', but got {axis!r}")
    target_t = torch.as_tensor(target, dtype=torch.float64)
    eye = target_t + radius * eye
    K = intrinsics(size, fov_deg, torch.float64)
    cam = Camera.look_at(eye, target_t.expand(views, 3), torch.tensor(UP, dtype=torch.float64),
                         K.expand(views, 3, 3), size)
    return cam.to(dtype)


def demo_lights(dtype: torch.dtype = torch.float32) -> list[DirectionalLight]:
    """A warm key light from the upper right and a dim cool fill (toward the camera side)."""
    return [DirectionalLight(torch.tensor([0.5, -0.6, -0.62], dtype=dtype),
                             torch.tensor([1.0, 0.95, 0.85], dtype=dtype)),
            DirectionalLight(torch.tensor([-0.6, 0.2, -0.77], dtype=dtype),
                             torch.tensor([0.25, 0.3, 0.4], dtype=dtype))]


def environment_background(env: CubeMap, cam: Camera) -> torch.Tensor:
    """The environment seen through every pixel of ``cam``: ``(B, C, h, w)``, the backdrop
    the demo composites its renders onto (rays ``d = R^T K^-1 (x, y, 1)``)."""
    h, w = cam.size
    dtype = env.faces.dtype
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype),
                            indexing="ij")
    pixels = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)
    cam_b = cam.to(dtype)
    rays = cam_b.R.transpose(-1, -2) @ torch.linalg.inv(cam_b.K) @ pixels  # (B, 3, h*w)
    return env.sample(rays.reshape(-1, 3, h, w))


def check_demo_budget(views: int, size: int, texture_size: int = 128,
                      with_object: bool = True) -> None:
    """Refuse a demo whose peak memory is past the budget (:mod:`reliefops.budget`), before
    anything is built or written: one render call of two lit views, the backdrop and the
    composite of them, and the contact strip of every view (``views x 3 x size^2``)."""
    outputs, working = _budget.render_estimate(2, (size, size), 3, 4, lit=True,
                                               prewarp_texels=texture_size**2)
    strip = 2.0 * views * 3 * size * size * 4  # the strip's images and their concatenation
    backdrop = 2.0 * 2 * 3 * size * size * 4
    estimate = outputs + working + strip + backdrop
    if with_object:
        estimate += 6.0 * 48**2 * _budget.OBJECT_TEXEL_BYTES
    _budget.check_memory("demo", estimate, f"{views} view(s) of {size}x{size}")


def run_demo(out_dir, views: int = 6, size: int = 256, texture_size: int = 128,
             with_object: bool = True, progress: bool = True, device="cpu") -> list:
    """Render the built-in scene and write its files; returns the paths written.

    The relief texture is rendered from ``views`` cameras on a cone around its normal, the
    object from ``views`` cameras on a turntable, both with cube-map reflection mapping
    (``shading="reflect"``, ``reflectivity=0.35`` over Lambert-lit albedo, per-pixel eye) in
    the procedural environment.  Per view: ``demo_relief_###.png`` (over the environment),
    ``demo_relief_###.exr`` (colour, A = mask, Z = camera depth, coords); the same for
    ``demo_object_###``; plus contact strips ``demo_relief_strip.png`` /
    ``demo_object_strip.png``, the relief texture itself (``demo_relief_texture.exr``, a
    relief EXR with its frame), the object (``demo_object.exr``) and the environment
    (``demo_environment.png``, a horizontal cross): inputs for your own scene files.
    """
    check_demo_budget(views, size, texture_size, with_object)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tex = demo_texture(texture_size).to(device)
    frame = demo_frame().to(device=device)
    env = demo_environment(64).to(device)
    lights = [DirectionalLight(li.direction.to(device), li.color.to(device))
              for li in demo_lights()]
    shading = dict(shading="reflect", env=env, lights=lights, reflectivity=0.35)
    written = [save_relief(out / "demo_relief_texture.exr", tex.to("cpu"), frame.to(device="cpu"))]
    written += save_cubemap(out / "demo_environment.png", env.to("cpu"))
    jobs = [("relief", orbit_cameras(views, 2.2, 35.0, (size, size)))]
    obj = None
    if with_object:
        jobs.append(("object", orbit_cameras(views, 3.3, 20.0, (size, size), axis="y")))
    total = sum(c.batch for _, c in jobs)
    chunk = 2
    with tqdm(total=total, desc="reliefops demo", unit="view", disable=not progress) as bar:
        for kind, cams in jobs:
            cams = cams.to(device=device)
            if kind == "object" and obj is None:
                bar.set_postfix_str("building the object's six faces")
                obj = demo_object().to(device=device)
                written.append(save_object(out / "demo_object.exr", obj.to(device="cpu")))
            strip = []
            for start in range(0, cams.batch, chunk):  # batched: one render call per chunk
                stop = min(start + chunk, cams.batch)
                cam = Camera(cams.K[start:stop], cams.R[start:stop], cams.t[start:stop],
                             cams.size)
                bar.set_postfix_str(f"{kind} views {start}-{stop - 1}")
                if kind == "relief":
                    result = render(tex, frame, cam, **shading)
                else:
                    result = render_object(obj, cam, **shading)
                backdrop = environment_background(env, cam)
                composed = torch.where(result.mask, result.color, backdrop).clamp(0, 1)
                for k in range(stop - start):
                    stem = out / f"demo_{kind}_{start + k:03d}"
                    written.append(write_image(stem.with_suffix(".png"), composed[k]))
                    view = type(result)(*(None if x is None else x[k:k + 1] for x in (
                        result.color, result.depth, result.mask, result.coords, result.normal,
                        result.face)))
                    written.append(save_render(stem.with_suffix(".exr"), view))
                    strip.append(composed[k])
                    bar.update(1)
            written.append(write_image(out / f"demo_{kind}_strip.png",
                                           torch.cat(strip, dim=-1)))
    return written
