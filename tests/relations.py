"""Exact symmetries of the world, for metamorphic tests: each maps a scene (texture, frame,
camera, lights) to another that shows the same surface, and maps a render of the first to
what a render of the second must be.  No ground truth is needed: a renderer that breaks a
relation is wrong on one of the two inputs.

Convention:
    Images ``(B, C, H, W)``; texel ``(row i, col j)`` at ``(u, v) = (j + 0.5, i + 0.5)``; the
    frame places texel ``(u, v, d)`` at ``origin + (u / W) u_axis + (v / H) v_axis
    + d height``; cameras follow OpenCV (``x_cam = R X + t``, pixel centres at integers).

The relations (``World`` is a texture, a frame, a camera and optional directional lights):

- :func:`swap_uv`: ``u_axis`` and ``v_axis`` exchanged, the texture transposed (normal maps:
  x and y exchanged).  Same surface; the frame's handedness flips.  A render's ``coords``
  exchange their channels.
- :func:`reverse_u` / :func:`reverse_v`: one axis negated, the origin moved to the other
  end, the texture's columns (rows) flipped (normal maps: that component negated).  Same
  surface; handedness flips; ``u -> W - u`` (``v -> H - v``).
- :func:`rigid_motion`: the frame, camera and lights moved by one rotation and translation.
  The image is unchanged; world normals rotate.
- :func:`uniform_scale`: the world scaled by ``s > 0`` about the origin.  The image is
  unchanged; depth scales by ``s``.
- :func:`mirror`: the world reflected in the plane ``x = 0``, the camera's image x flipped
  and its principal point mirrored (``cx -> w - 1 - cx``; needs zero skew).  The image is
  the original flipped left to right; handedness flips; world normals reflect.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from reliefops.types import Camera, DirectionalLight, ReliefFrame, ReliefTexture, RenderResult

__all__ = [
    "World",
    "swap_uv",
    "reverse_u",
    "reverse_v",
    "rigid_motion",
    "uniform_scale",
    "mirror",
    "RELATIONS",
    "agreement",
    "relation_world",
    "to_dtype",
]


@dataclass
class World:
    """One scene and how to map its render to the render of a related scene.

    Attributes:
        tex, frame, cam: the scene.
        lights: directional lights (a list, possibly empty).
        expect: maps a render of the *original* scene to the render this scene must give.
    """

    tex: ReliefTexture
    frame: ReliefFrame
    cam: Camera
    lights: list
    expect: object = None


def _result(result: RenderResult, **changes) -> RenderResult:
    return replace(result, **changes)


def _flip_last(x, dim):
    return None if x is None else torch.flip(x, dims=(dim,))


def swap_uv(world: World) -> World:
    """Exchange ``u_axis`` and ``v_axis``; transpose the texture (see module docstring)."""
    tex, frame = world.tex, world.frame

    def transpose(x):
        return None if x is None else x.transpose(-1, -2).contiguous()

    normal = None if tex.normal is None else transpose(tex.normal[:, [1, 0, 2]])
    new_tex = ReliefTexture(transpose(tex.color), transpose(tex.displacement), normal,
                            transpose(tex.mask))
    new_frame = ReliefFrame(frame.origin, frame.v_axis, frame.u_axis, frame.height)

    def expect(result: RenderResult) -> RenderResult:
        return _result(result, coords=result.coords[:, [1, 0]])

    return World(new_tex, new_frame, world.cam, world.lights, expect)


def _reverse(world: World, axis: str) -> World:
    tex, frame = world.tex, world.frame
    height, width = tex.size
    dim, channel, extent = (-1, 0, width) if axis == "u" else (-2, 1, height)
    normal = None
    if tex.normal is not None:
        sign = torch.ones(3, dtype=tex.normal.dtype)
        sign[channel] = -1
        normal = _flip_last(tex.normal * sign[None, :, None, None], dim).contiguous()
    new_tex = ReliefTexture(_flip_last(tex.color, dim).contiguous(),
                            _flip_last(tex.displacement, dim).contiguous(), normal,
                            None if tex.mask is None else _flip_last(tex.mask, dim).contiguous())
    if axis == "u":
        new_frame = ReliefFrame(frame.origin + frame.u_axis, -frame.u_axis, frame.v_axis,
                                frame.height)
    else:
        new_frame = ReliefFrame(frame.origin + frame.v_axis, frame.u_axis, -frame.v_axis,
                                frame.height)

    def expect(result: RenderResult) -> RenderResult:
        coords = result.coords.clone()
        coords[:, channel] = extent - coords[:, channel]
        return _result(result, coords=coords)

    return World(new_tex, new_frame, world.cam, world.lights, expect)


def reverse_u(world: World) -> World:
    """Negate ``u_axis`` (origin moved to the far end), flip the texture's columns."""
    return _reverse(world, "u")


def reverse_v(world: World) -> World:
    """Negate ``v_axis`` (origin moved to the far end), flip the texture's rows."""
    return _reverse(world, "v")


def _rotate_normals(result: RenderResult, matrix: torch.Tensor) -> torch.Tensor | None:
    if result.normal is None:
        return None
    return torch.einsum("ij,bjhw->bihw", matrix.to(result.normal.dtype), result.normal)


def _lights(lights, matrix):
    return [DirectionalLight(light.direction @ matrix.T.to(light.direction.dtype), light.color)
            for light in lights]


def rigid_motion(world: World, rotation: torch.Tensor, translation: torch.Tensor) -> World:
    """``X -> Q X + s`` for the frame, camera and lights: ``R' = R Q^T``,
    ``t' = t - R Q^T s``; the image is unchanged, world normals rotate by ``Q``."""
    frame, cam = world.frame, world.cam
    q = rotation.to(frame.origin.dtype)
    s = translation.to(frame.origin.dtype)
    new_frame = ReliefFrame(frame.origin @ q.T + s, frame.u_axis @ q.T, frame.v_axis @ q.T,
                            frame.height @ q.T)
    r_new = cam.R @ q.T.to(cam.R.dtype)
    t_new = cam.t - (r_new @ s.to(cam.t.dtype)[:, None])[..., 0]
    new_cam = Camera(cam.K, r_new, t_new, cam.size)

    def expect(result: RenderResult) -> RenderResult:
        return _result(result, normal=_rotate_normals(result, q))

    return World(world.tex, new_frame, new_cam, _lights(world.lights, q), expect)


def uniform_scale(world: World, scale: float) -> World:
    """The world scaled by ``scale`` about the origin; depth scales with it."""
    frame, cam = world.frame, world.cam
    new_frame = ReliefFrame(frame.origin * scale, frame.u_axis * scale, frame.v_axis * scale,
                            frame.height * scale)
    new_cam = Camera(cam.K, cam.R, cam.t * scale, cam.size)

    def expect(result: RenderResult) -> RenderResult:
        return _result(result, depth=result.depth * scale)

    return World(world.tex, new_frame, new_cam, world.lights, expect)


def mirror(world: World) -> World:
    """The world reflected in ``x = 0`` and the image flipped left to right."""
    frame, cam = world.frame, world.cam
    if bool((cam.K[:, 0, 1] != 0).any()):
        raise ValueError("mirror: needs a camera without skew")
    world_m = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=frame.origin.dtype))
    new_frame = ReliefFrame(frame.origin @ world_m, frame.u_axis @ world_m,
                            frame.v_axis @ world_m, frame.height @ world_m)
    image_m = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=cam.R.dtype))
    r_new = image_m @ cam.R @ world_m.to(cam.R.dtype)
    t_new = cam.t @ image_m
    k_new = cam.K.clone()
    k_new[:, 0, 2] = cam.size[1] - 1 - cam.K[:, 0, 2]
    new_cam = Camera(k_new, r_new, t_new, cam.size)

    def expect(result: RenderResult) -> RenderResult:
        def flip(x):
            return None if x is None else torch.flip(x, dims=(-1,))

        return RenderResult(color=flip(result.color), depth=flip(result.depth),
                            mask=flip(result.mask), coords=flip(result.coords),
                            normal=flip(_rotate_normals(result, world_m)), face=flip(result.face))

    return World(world.tex, new_frame, new_cam, _lights(world.lights, world_m), expect)


def _fixed_motion(world: World) -> World:
    rotation = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.7, 0.3], [0.7, 0.0, -1.1],
                                                     [-0.3, 1.1, 0.0]], dtype=torch.float64))
    return rigid_motion(world, rotation, torch.tensor([0.4, -1.3, 2.1], dtype=torch.float64))


#: name -> a function of a World; the relations the metamorphic tests run.
RELATIONS = {
    "swap_uv": swap_uv,
    "reverse_u": reverse_u,
    "reverse_v": reverse_v,
    "rigid_motion": _fixed_motion,
    "uniform_scale": lambda world: uniform_scale(world, 3.7),
    "mirror": mirror,
}


def agreement(a: RenderResult, b: RenderResult) -> dict[str, float]:
    """How far two renders of one view are apart: ``mask`` (pixels whose coverage differs,
    as a fraction of the union), then over the pixels both cover: ``color`` (largest
    absolute difference), ``color_p99``, ``coords`` (largest difference, texels),
    ``coords_p99``, ``depth`` (largest relative difference), ``normal`` (largest absolute
    difference, when both have normals)."""
    both = a.mask & b.mask
    union = (a.mask | b.mask).sum().item()
    out = {"mask": (a.mask ^ b.mask).sum().item() / max(union, 1), "common": both.sum().item()}
    if not bool(both.any()):
        return {**out, "color": 0.0, "color_p99": 0.0, "coords": 0.0, "coords_p99": 0.0,
                "depth": 0.0, "normal": 0.0}

    def spread(x, y):
        diff = (x.double() - y.double()).abs().amax(1, keepdim=True)[both]
        return float(diff.max()), float(torch.quantile(diff, 0.99))

    out["color"], out["color_p99"] = spread(a.color, b.color)
    out["coords"], out["coords_p99"] = spread(a.coords, b.coords)
    rel = ((a.depth.double() - b.depth.double()).abs() / b.depth.double().abs())[both]
    out["depth"] = float(rel.max())
    if a.normal is not None and b.normal is not None:
        out["normal"] = spread(a.normal, b.normal)[0]
    return out


def relation_world(dtype=torch.float64, side: str = "front", mask: bool = False,
                   normal_map: bool = False, size: tuple[int, int] = (20, 28),
                   views: tuple[tuple[float, float, float], ...] = ((35, 45, 2.2), (200, 22, 2.4),
                                                                    (300, 70, 1.3)),
                   seed: int = 3) -> World:
    """The scene the metamorphic tests transform: a non-square texture (so a swap of ``u``
    and ``v`` cannot pass by accident) of smooth bumps, a sharp block and a displacement
    that does not fade at the border, on a frame off every world axis, seen by a batch of
    views ``(azimuth, elevation, distance)`` (oblique, grazing, steep and close), with two
    directional lights.

    ``side="back"`` negates the frame's ``height``: the relief then rises away from the
    cameras, which see it from below (as the faces of an object are seen).
    """
    from tests.scenes import _union_cameras, color_texture, orbit_camera, rotation

    height, width = size
    gen = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                          torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    disp = (0.15 + 0.1 * torch.sin(u / 2.3) * torch.cos(v / 3.1)
            + 0.55 * torch.exp(-((u - 0.3 * width) ** 2 + (v - 0.6 * height) ** 2)
                               / (0.04 * width * height))
            + 0.4 * ((u > 0.62 * width) & (u < 0.8 * width) & (v > 0.15 * height)
                     & (v < 0.45 * height)).double()
            + 0.05 * torch.rand(height, width, generator=gen, dtype=torch.float64))
    disp = disp.clamp(0, 1)[None, None]
    color = color_texture(height, width, seed=seed, grid=5)
    normal = None
    if normal_map:
        raw = torch.randn(1, 3, height, width, generator=gen, dtype=torch.float64) * 0.3
        raw[:, 2] += 1.0
        normal = raw / raw.norm(dim=1, keepdim=True)
    tex_mask = None
    if mask:
        tex_mask = ((u - 0.45 * width) ** 2 / width ** 2 + (v - 0.5 * height) ** 2 / height ** 2
                    < 0.16)[None, None]
    tex = ReliefTexture(color, disp, normal, tex_mask)
    frame = ReliefFrame.from_quad(torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64),
                                  (1.4, 1.0), height_scale=0.3,
                                  rotation=rotation([0.4, -1.0, 0.7], 50.0))
    cams = [orbit_camera(frame, (height, width), az, el, dist, magnification=2.0)
            for az, el, dist in views]
    cam = _union_cameras(cams)
    if side == "back":
        frame = ReliefFrame(frame.origin, frame.u_axis, frame.v_axis, -frame.height)
    lights = [DirectionalLight(torch.tensor([[0.3, -0.5, -0.8]], dtype=torch.float64),
                               torch.tensor([[0.9, 0.8, 0.7]], dtype=torch.float64)),
              DirectionalLight(torch.tensor([[-0.6, 0.2, -0.4]], dtype=torch.float64),
                               torch.tensor([[0.2, 0.3, 0.4]], dtype=torch.float64))]
    world = World(tex, frame, cam, lights)
    return world if dtype == torch.float64 else to_dtype(world, dtype)


def to_dtype(world: World, dtype) -> World:
    """The same world in another floating dtype."""
    lights = [DirectionalLight(light.direction.to(dtype), light.color.to(dtype))
              for light in world.lights]
    return World(world.tex.to(dtype), world.frame.to(dtype), world.cam.to(dtype), lights,
                 world.expect)


def orbit_world(size: tuple[int, int], azimuth: float, elevation: float, distance: float,
                magnification: float, right_handed: bool, back: bool, roll: float = 0.0,
                max_size: int = 160) -> tuple[World, Camera, str]:
    """:func:`relation_world` of ``size`` (its ``u`` and ``v`` swapped with
    ``right_handed``, seen from below with ``back``) and a
    :func:`tests.scenes.orbit_camera` on it: ``(world, camera, side)``, for the tests that
    draw random views.  Raises ``ValueError`` where the relief box is not wholly in front
    of that camera (no framing; a hypothesis test rejects the example)."""
    from tests.scenes import orbit_camera

    world = relation_world(size=size, side="back" if back else "front")
    if right_handed:
        world = swap_uv(world)
    frame = world.frame
    if back:  # orbit_camera frames the relief above the quad: frame it from the other side
        frame = ReliefFrame(frame.origin, frame.u_axis, frame.v_axis, -frame.height)
    cam = orbit_camera(frame, size, azimuth, elevation, distance,
                       magnification=magnification, roll=roll, max_size=max_size)
    return world, cam, "back" if back else "front"
