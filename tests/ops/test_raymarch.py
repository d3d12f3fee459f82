"""``method="raymarch"`` (:mod:`reliefops.ops.raymarch`): the relief has no side walls.

A ray that enters the relief's box through one of the quad's sides below the surface (or
passes under the surface of an empty texel) is inside the relief volume; it must not hit
there, only where it later comes down through the height field.  The designed scenes of
``tests/scenes.py`` hide a wall drawn there because their displacement fades to zero at the
border; these tests use reliefs that stand tall at the border and low cameras looking at a
side, against two oracles: the analytic plate of a constant displacement and the
independent ray-tracer of ``tests/groundtruth.py`` (and ``method="mesh"``, which draws no
side walls either).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import reliefops as ro
from reliefops.ops.raymarch import raymarch_surface
from reliefops.types import Camera, ReliefFrame, ReliefTexture
from tests.groundtruth import raymarch as ray_traced_truth
from tests.scenes import color_texture, iou, orbit_camera, rotation


def _frame(swap_axes: bool, tilt_seed: int | None = None, height_scale: float = 0.3
           ) -> ReliefFrame:
    """A unit quad (tilted off the world axes for ``tilt_seed``); ``swap_axes`` exchanges
    ``u_axis`` and ``v_axis``, which reverses the frame's handedness."""
    rot = None
    if tilt_seed is not None:
        gen = torch.Generator().manual_seed(tilt_seed)
        axis = torch.rand(3, generator=gen, dtype=torch.float64) - 0.5
        rot = rotation(axis, float(torch.rand((), generator=gen, dtype=torch.float64)) * 360)
    frame = ReliefFrame.from_quad(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64),
                                  (1.0, 1.0), height_scale=height_scale, rotation=rot)
    if swap_axes:
        frame = ReliefFrame(frame.origin, frame.v_axis, frame.u_axis, frame.height)
    return frame


def _side_camera(frame: ReliefFrame, tex_size: tuple[int, int], azimuth: float,
                 elevation: float, side: str) -> Camera:
    """A low camera looking at one side of the relief box, from its front or its back."""
    sign = 1.0 if side == "front" else -1.0
    return orbit_camera(frame, tex_size, azimuth, sign * elevation, 2.4, magnification=2.0)


def _plate_hits(frame: ReliefFrame, tex_size: tuple[int, int], cam: Camera, level: float,
                side: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The analytic plate ``d = level`` over the quad, seen from ``side``: per pixel, the ray
    parameter where the ray comes through it from the viewer's side (``+inf`` where it does
    not) and the source ``(u, v)`` there, ``(P,)`` and ``(2, P)``."""
    height, width = tex_size
    basis = torch.stack([frame.u_axis[0] / width, frame.v_axis[0] / height,
                         frame.height[0]], -1).double()
    h_img, w_img = cam.size
    ys, xs = torch.meshgrid(torch.arange(h_img, dtype=torch.float64),
                            torch.arange(w_img, dtype=torch.float64), indexing="ij")
    pixels = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)
    world_dirs = pixels @ torch.linalg.inv(cam.K[0].double()).T @ cam.R[0].double()
    eye = torch.linalg.solve(basis, cam.center[0].double() - frame.origin[0].double())
    delta = torch.linalg.solve(basis, world_dirs.T).T
    s = (level - eye[2]) / delta[:, 2]
    u, v = eye[0] + s * delta[:, 0], eye[1] + s * delta[:, 1]
    towards = -delta[:, 2] if side == "front" else delta[:, 2]
    seen = (s > 0) & (towards > 0) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    return torch.where(seen, s, math.inf), torch.stack([u, v])


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("swap_axes", [False, True])
def test_constant_displacement_is_a_plate_without_side_walls(side, swap_axes):
    """d = 0.5 everywhere is a flat plate at half height: seen from low all around,
    raymarch draws exactly the plate's top (its bottom, from the back), never the side walls
    below it that the rays pass through (the old code drew wall pixels wherever rounding put
    a ray's entry point a hair outside the quad: in each of these views, and on 16
    texels at 12 degrees elevation its IoU against the plate fell to 0.60-0.81)."""
    size, level = (12, 12), 0.5
    frame = _frame(swap_axes)
    tex = ReliefTexture(color_texture(*size), torch.full((1, 1, *size), level,
                                                         dtype=torch.float64))
    for azimuth in range(52, 360, 90):  # diagonal views: every side seen twice
        cam = _side_camera(frame, size, float(azimuth), 12.0, side)
        s, uv = _plate_hits(frame, size, cam, level, side)
        expected = torch.isfinite(s)
        # Rays through the plate's edge are ties no method must break like this oracle.
        to_edge = torch.stack([uv[0], size[1] - uv[0], uv[1], size[0] - uv[1]]).amin(0)
        near_edge = to_edge.abs() < 1e-3
        got = raymarch_surface(tex, frame, cam, side=side)
        drawn = got["mask"].reshape(-1)
        wrong = (drawn != expected) & ~near_edge
        assert int(expected.sum()) > 100
        assert int(wrong.sum()) == 0, (azimuth, int((drawn & ~expected).sum()))
        torch.testing.assert_close(got["depth"].reshape(-1)[drawn & expected],
                                   s[drawn & expected], rtol=1e-5, atol=0)
        torch.testing.assert_close(got["coords"].reshape(2, -1)[:, drawn & expected],
                                   uv[:, drawn & expected], rtol=0, atol=1e-3)


def _tall_border_relief(seed: int, size: tuple[int, int]) -> torch.Tensor:
    """Smooth random displacement ``(1, 1, H, W)`` in ``[0.25, 1]``, far from zero at the
    border (bicubic noise from a 4 x 4 grid)."""
    gen = torch.Generator().manual_seed(seed)
    coarse = 0.25 + 0.75 * torch.rand(1, 1, 4, 4, generator=gen, dtype=torch.float64)
    return F.interpolate(coarse, size=size, mode="bicubic", align_corners=True).clamp(0, 1)


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("swap_axes", [False, True])
def test_random_relief_standing_at_the_border_matches_the_truth(side, swap_axes):
    """Random smooth reliefs standing tall at the quad's border, tilted frames, low cameras
    looking at a side: no pixel is drawn whose ray was below the surface (entered through a
    side wall) where the ray-traced truth sees nothing, and the masks agree with the truth
    and with ``mesh`` (IoU >= 0.99; the old code drew walls: IoU down to 0.85)."""
    for seed in range(3):
        size = (10 + 3 * seed, 14 - 2 * seed)
        disp = _tall_border_relief(seed, size)
        if swap_axes:  # the same world surface, read through swapped axes
            disp = disp.transpose(-1, -2).contiguous()
            size = size[::-1]
        tex = ReliefTexture(color_texture(*size, seed=seed), disp)
        frame = _frame(swap_axes, tilt_seed=seed)
        cam = _side_camera(frame, size, 40.0 + 110.0 * seed, 10.0 + 4.0 * seed, side)
        truth = ray_traced_truth(tex, frame, cam, side=side)
        got = raymarch_surface(tex, frame, cam, side=side)
        mesh = ro.render(tex, frame, cam, method="mesh", side=side)
        assert bool(truth.below.any())  # some rays do pass under the surface
        assert int((got["mask"] & ~truth.mask & truth.below).sum()) == 0
        assert float(iou(got["mask"], truth.mask)[0]) >= 0.99
        assert float(iou(got["mask"], mesh.mask)[0]) >= 0.99


def test_no_walls_at_the_edges_of_empty_texels():
    """Rays passing under the surface of an empty texel come out below the surface of the
    valid texels beyond: no wall there either (the old code drew one: IoU 0.73-0.86)."""
    size = (16, 16)
    disp = _tall_border_relief(5, size)
    mask = torch.ones(1, 1, *size, dtype=torch.bool)
    mask[..., 4:10, 5:12] = False
    mask[..., 12:, :4] = False
    tex = ReliefTexture(color_texture(*size), disp, mask=mask)
    frame = _frame(False)
    for azimuth in (20.0, 200.0):
        cam = _side_camera(frame, size, azimuth, 20.0, "front")
        truth = ray_traced_truth(tex, frame, cam)
        got = raymarch_surface(tex, frame, cam)
        assert float(iou(got["mask"], truth.mask)[0]) >= 0.995
        # Nothing drawn over an empty texel.
        u, v = got["coords"][:, 0][got["mask"][:, 0]], got["coords"][:, 1][got["mask"][:, 0]]
        texel = v.floor().clamp(0, 15).long() * 16 + u.floor().clamp(0, 15).long()
        assert bool(mask.reshape(-1)[texel].all())
