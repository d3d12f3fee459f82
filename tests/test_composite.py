"""Z-compositing relief renders with polygon scenes and with each other, against truth.

A plane cutting through a relief texture and through a relief object: the composite's depth
must equal the nearer of the two true surfaces (ray-marched relief / analytic sphere and
analytic plane). Plus the z-test rules, the OpenCV / NumPy and OpenGL-depth-buffer recipes
of the docs, composite_results, and bad input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops._validation import ReliefTypeError, ReliefValueError
from reliefops.objects import object_from_sdf, render_object
from reliefops.ops.depth import (
    camera_depth_from_window,
    composite,
    composite_results,
    window_depth,
)
from reliefops.types import Camera, ReliefFrame, ReliefTexture, RenderResult
from tests.analytic import (
    compare,
    pixel_rays,
    ring_cameras,
    sphere_sdf,
    trace_plane,
    trace_spheres,
)
from tests.groundtruth import raymarch


def result(depth, color=None, coords_value=0.0):
    depth = torch.as_tensor(depth, dtype=torch.float32)
    mask = torch.isfinite(depth)
    color = torch.ones(depth.shape[0], 3, *depth.shape[-2:]) if color is None else color
    coords = torch.full((depth.shape[0], 2, *depth.shape[-2:]), coords_value)
    coords = torch.where(mask, coords, torch.full_like(coords, float("nan")))
    face = torch.where(mask, torch.zeros_like(depth, dtype=torch.int64), -1)
    return RenderResult(torch.where(mask, color, 0 * color), depth, mask, coords, face=face)


def test_z_test_rules():
    inf = float("inf")
    relief = result([[[[1.0, 2.0, inf, 3.0]]]])
    scene_z = torch.tensor([[[[2.0, 1.0, 5.0, 3.0]]]])
    scene_c = torch.full((1, 3, 1, 4), 0.5)
    out = composite(relief, scene_c, scene_z)
    torch.testing.assert_close(out.depth[0, 0, 0], torch.tensor([1.0, 1.0, 5.0, 3.0]))
    # relief wins where strictly nearer; the scene wins ties (GL_LESS) and where relief empty
    torch.testing.assert_close(out.color[0, 0, 0], torch.tensor([1.0, 0.5, 0.5, 0.5]))
    assert out.face[0, 0, 0].tolist() == [0, -1, -1, -1]
    assert torch.isnan(out.coords[0, 0, 0]).tolist() == [False, True, True, True]
    assert out.mask.all()
    # empty scene (+inf or NaN) and empty relief -> empty pixel
    out = composite(result([[[[inf, inf]]]]), torch.ones(1, 3, 1, 2),
                    torch.tensor([[[[inf, float("nan")]]]]))
    assert not out.mask.any() and bool((out.color == 0).all())
    assert bool(torch.isposinf(out.depth).all())


def test_batch_broadcast():
    relief = result(torch.full((1, 1, 2, 2), 2.0))
    scene = torch.tensor([1.0, 3.0]).reshape(2, 1, 1, 1).expand(2, 1, 2, 2)
    out = composite(relief, torch.zeros(2, 3, 2, 2), scene)
    assert out.color.shape == (2, 3, 2, 2)
    assert bool((out.color[0] == 0).all()) and bool((out.color[1] == 1).all())


def test_bad_input():
    relief = result(torch.ones(1, 1, 4, 4))
    with pytest.raises(ReliefValueError, match=r"`scene_color` must be with 3 channels"):
        composite(relief, torch.zeros(1, 4, 4, 4), torch.ones(1, 1, 4, 4))
    with pytest.raises(ReliefValueError, match=r"`scene_depth` must be of image size \(4, 4\)"):
        composite(relief, torch.zeros(1, 3, 4, 4), torch.ones(1, 1, 4, 5))
    with pytest.raises(ReliefValueError, match=r"`scene_depth` must be of shape \(B, 1, H, W\)"):
        composite(relief, torch.zeros(1, 3, 4, 4), torch.ones(1, 2, 4, 4))
    with pytest.raises(ReliefTypeError, match="`result` must be a reliefops.RenderResult"):
        composite(torch.ones(1), torch.zeros(1, 3, 4, 4), torch.ones(1, 1, 4, 4))
    with pytest.raises(ReliefValueError, match="batch sizes"):
        composite(result(torch.ones(2, 1, 4, 4)), torch.zeros(3, 3, 4, 4), torch.ones(3, 1, 4, 4))
    with pytest.raises(ReliefTypeError, match="non-empty list of RenderResult"):
        composite_results([])
    with pytest.raises(ReliefValueError, match=r"results\[1\].color"):
        composite_results([relief, result(torch.ones(1, 1, 4, 5))])


def bump_texture(n=48):
    v, u = torch.meshgrid((torch.arange(n, dtype=torch.float64) + 0.5) / n,
                          (torch.arange(n, dtype=torch.float64) + 0.5) / n, indexing="ij")
    disp = 0.9 * torch.exp(-((u - 0.5) ** 2 + (v - 0.45) ** 2) / 0.06)
    color = torch.stack([u, v, 0.5 + 0.4 * torch.sin(6 * u)])[None]
    return ReliefTexture(color, disp[None, None])


def test_plane_cutting_a_relief_texture():
    """A tilted plane through the middle of a relief bump: composite depth = the nearer of
    the two true surfaces (ray-marched relief, analytic plane) on >= 99 % of pixels."""
    tex = bump_texture()
    frame = ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (1.0, 1.0),
                                  height_scale=0.4)
    K = torch.tensor([[70.0, 0, 39.5], [0, 70.0, 39.5], [0, 0, 1]], dtype=torch.float64)
    eyes = torch.tensor([[0.4, -0.5, -2.0], [-0.6, 0.3, -1.8], [0.0, 0.9, -1.6]],
                        dtype=torch.float64)
    cam = Camera.look_at(eyes, torch.zeros(3, 3, dtype=torch.float64),
                         torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64).expand(3, 3), K,
                         (80, 80))
    out = ro.render(tex, frame, cam)
    truth = raymarch(tex, frame, cam)
    plane = trace_plane(cam, [0.0, 0.0, -0.15], [0.3, 0.2, 1.0])  # cuts the bump (top z=-0.36)
    scene_color = torch.zeros(3, 3, 80, 80, dtype=torch.float64)
    comp = composite(out, scene_color, plane.depth)
    nearer = torch.minimum(truth.depth, plane.depth)
    rel = ((comp.depth - nearer) / nearer).abs()
    covered = torch.isfinite(nearer)
    within = ((rel <= 0.002) & covered).sum((1, 2, 3)) / covered.sum((1, 2, 3))
    assert float(within.min()) >= 0.99, within
    # The cut is real: in every view both the relief and the plane win somewhere.
    relief_won = torch.isfinite(comp.coords[:, :1])
    assert bool(relief_won.flatten(1).any(1).all())
    assert bool((~relief_won & comp.mask).flatten(1).any(1).all())


def test_plane_cutting_a_relief_object_via_numpy_and_window_depth():
    """A sphere object cut by a plane from three sides; the scene arrives as an OpenCV-style
    uint16 millimetre depth map (0 = no data) and as an OpenGL window-depth buffer."""
    obj = object_from_sdf(sphere_sdf([0, 0, 0], 0.8), [0, 0, 0], [0.85] * 3, resolution=48)
    cam = ring_cameras([0, 0, 0], 3.5, (72, 72), 72.0, elevations=(-30.0, 30.0), azimuths=3)
    out = render_object(obj, cam)
    plane = trace_plane(cam, [0.0, 0.1, 0.0], [0.2, 1.0, 0.3])
    sphere = trace_spheres(cam, [[0.0, 0.0, 0.0]], [0.8])
    nearer = torch.minimum(sphere.depth, plane.depth)
    scene_color = torch.full((cam.batch, 3, 72, 72), 0.25)
    # OpenCV / NumPy: uint16 millimetres, 0 where no data (here: the plane beyond 60 m).
    z = plane.depth.clone()
    z[z > 60.0] = float("inf")
    z_mm = np.where(np.isfinite(z.numpy()), np.round(z.numpy() * 1000), 0).astype(np.uint16)
    scene_z = torch.from_numpy(z_mm.astype(np.float32)) / 1000
    scene_z = torch.where(scene_z > 0, scene_z, torch.full_like(scene_z, float("inf")))
    comp = composite(out, scene_color, scene_z)
    covered = torch.isfinite(nearer) & (nearer < 60.0)
    rel = ((comp.depth.double() - nearer) / nearer).abs()
    within = ((rel <= 0.005) & covered).sum((1, 2, 3)) / covered.sum((1, 2, 3))
    assert float(within.min()) >= 0.99, within
    # OpenGL depth buffer: bottom-up window depth with near/far -> the same composite.
    near, far = 0.5, 60.0
    buffer = torch.flip(window_depth(plane.depth.float(), near, far), [-2])
    z_gl = camera_depth_from_window(torch.flip(buffer, [-2]), near, far)
    comp_gl = composite(out, scene_color, z_gl)
    agree = (comp_gl.depth - comp.depth).abs() <= 2e-3 * comp.depth.clamp_max(60)
    assert float((agree | ~covered).double().mean()) >= 0.999


def test_composite_results_of_two_objects_is_their_union():
    """Two sphere objects rendered apart, z-min composited: the analytic union's truth."""
    centers, radii = [[-0.35, 0.0, 0.0], [0.35, 0.1, 0.0]], [0.55, 0.5]
    objs = [object_from_sdf(sphere_sdf(c, r), c, [r + 0.05] * 3, resolution=48,
                            color_fn=lambda p: torch.sigmoid(p * 2))
            for c, r in zip(centers, radii, strict=True)]
    cam = ring_cameras([0, 0.05, 0], 3.5, (72, 72), 72.0, elevations=(-20.0, 40.0), azimuths=3)
    parts = [render_object(o, cam) for o in objs]
    comp = composite_results(parts)
    truth = trace_spheres(cam, centers, radii)
    m = compare(comp, truth)
    assert float(m["iou"].min()) >= 0.98
    assert float(m["depth_within_interior"].min()) >= 0.995
    # Which part won is recorded only through per-part fields; the union's face ids survive.
    assert comp.face is not None and bool(((comp.face >= 0) == comp.mask).all())
    first = torch.isfinite(parts[0].depth) & (parts[0].depth < parts[1].depth)
    torch.testing.assert_close(comp.color[first.expand(-1, 3, -1, -1)],
                               parts[0].color[first.expand(-1, 3, -1, -1)])


def test_pixel_rays_reproduce_camera_depth():
    """The tests' ray convention: the ray parameter is camera z (sanity of the truth)."""
    cam = ring_cameras([0, 0, 0], 3.0, (8, 8), 8.0, elevations=(10.0,), azimuths=2)
    eye, rays = pixel_rays(cam)
    z = torch.einsum("bij,bjhw->bihw", cam.expand(2).R.double(), rays)[:, 2]
    torch.testing.assert_close(z, torch.ones_like(z))
    assert math.isclose(float(eye.norm(dim=-1)[0]), 3.0, rel_tol=1e-6)
