"""Triangles of the mesh that cross the camera's near plane.

A camera inside the relief volume, or low over the quad, has texel vertices behind it; the
triangles between those and the vertices in front are the ones nearest the camera and can
cover most of the image.  They are rasterised homogeneously (their part in front of the
camera is drawn), in the fused kernel, the generic compiled kernel and the torch engine
alike; only triangles entirely behind the camera are dropped.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops import engines
from reliefops.engines import mesh_cpu
from reliefops.ops.raster import rasterize_grid_mesh

_needs_numba = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    union = int((a | b).sum())
    return 1.0 if union == 0 else int((a & b).sum()) / union


def _smooth(height: int, width: int, seed: int) -> torch.Tensor:
    """A smooth relief in [0.1, 0.9]: two low-frequency waves of random phase."""
    gen = np.random.default_rng(seed)
    v, u = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width,
                       indexing="ij")
    pu, pv = gen.uniform(0, 2 * math.pi, 2)
    disp = 0.5 + 0.2 * np.sin(2 * math.pi * u + pu) + 0.2 * np.cos(2 * math.pi * v + pv)
    return torch.from_numpy(disp)[None, None]


def _repro():
    """The property test's counterexample: a flat 1x1 texture seen from just above it."""
    tex = ro.ReliefTexture(torch.full((1, 3, 1, 1), 0.5, dtype=torch.float64),
                           torch.zeros(1, 1, 1, 1, dtype=torch.float64))
    frame = ro.ReliefFrame(torch.zeros(3, dtype=torch.float64),
                           torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
                           torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64),
                           torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64))
    eye = torch.tensor([0.5844, -0.0919, 0.0523], dtype=torch.float64)
    # a point of the quad 0.3 away horizontally (the eye is 0.05 above the quad)
    target = torch.tensor([0.5844, 0.2081, 0.0], dtype=torch.float64)
    K = torch.tensor([[1.0, 0.0, 8.5], [0.0, 1.0, 5.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam = ro.Camera.look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), K,
                            (12, 18))
    return tex, frame, cam


def _sweep_scene(seed: int, transposed: bool):
    """A camera over the quad of a smooth 1x1..32x32 relief, low over it or inside the
    relief volume (below its tallest texel, above the surface under the eye), looking
    ahead; ``transposed`` exchanges u_axis and v_axis and transposes the texture (the other
    handedness of the same surface)."""
    gen = np.random.default_rng(seed)
    size = int(gen.choice([1, 2, 3, 5, 8, 16, 32]))
    height, width = size, int(max(1, size // int(gen.choice([1, 2]))))
    disp = _smooth(height, width, seed) if size > 1 else torch.full((1, 1, 1, 1), 0.3,
                                                                     dtype=torch.float64)
    relief = float(gen.uniform(0.1, 0.4))
    # the surface height under the eye: a bilinear read of the texture at (eu, ev)
    eu, ev = gen.uniform(0.2, 0.8, 2)
    ground = float(torch.nn.functional.grid_sample(
        disp, torch.tensor([[[[2 * eu - 1, 2 * ev - 1]]]], dtype=torch.float64),
        align_corners=False, padding_mode="border"))
    top = float(disp.max())
    if size > 1 and seed % 2:  # inside the relief volume: below its tallest texel
        lift = ground + (top - ground) * gen.uniform(0.3, 0.8)
    else:  # low over the quad
        lift = ground + gen.uniform(0.02, 0.15)
    azimuth = gen.uniform(0, 2 * math.pi)
    elevation = math.radians(gen.uniform(3, 25))
    u_axis = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    v_axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    normal = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # u x v = +z: height is -z
    eye = eu * u_axis + ev * v_axis + lift * relief * normal
    ahead = math.cos(azimuth) * u_axis + math.sin(azimuth) * v_axis
    target = eye + 0.3 * ahead - 0.3 * math.tan(elevation) * normal
    if transposed:  # the same surface in the world, parametrised the other way round
        u_axis, v_axis = v_axis, u_axis
        disp = disp.transpose(2, 3).contiguous()
    color = torch.rand(1, 3, *disp.shape[2:], dtype=torch.float64,
                       generator=torch.Generator().manual_seed(seed))
    tex = ro.ReliefTexture(color, disp)
    frame = ro.ReliefFrame(torch.zeros(3, dtype=torch.float64), u_axis, v_axis,
                           relief * normal)
    view_h, view_w = int(gen.integers(16, 48)), int(gen.integers(16, 48))
    focal = 0.5 * max(view_h, view_w) / math.tan(math.radians(gen.uniform(30, 50)))
    K = torch.tensor([[focal, 0.0, (view_w - 1) / 2], [0.0, focal, (view_h - 1) / 2],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam = ro.Camera.look_at(eye, target, normal, K, (view_h, view_w))
    return tex, frame, cam


_SWEEP = [(seed, transposed) for seed in range(10) for transposed in (False, True)]


def test_repro_low_camera_over_a_flat_quad_draws_what_raymarch_draws():
    """The counterexample: raymarch drew 101 pixels and mesh none (every triangle touched a
    vertex behind the camera); now they agree up to a one-pixel outline."""
    tex, frame, cam = _repro()
    ray = ro.render(tex, frame, cam, method="raymarch")
    mesh = ro.render(tex, frame, cam, method="mesh")
    union = int((mesh.mask | ray.mask).sum())
    differ = int((mesh.mask ^ ray.mask).sum())
    assert int(ray.mask.sum()) > 50
    assert differ <= 2 * math.sqrt(union), (differ, union, int(mesh.mask.sum()))
    both = mesh.mask & ray.mask
    rel = ((mesh.depth - ray.depth).abs() / ray.depth)[both]
    assert float(rel.median()) <= 1e-3


@pytest.mark.parametrize(("seed", "transposed"), _SWEEP)
def test_camera_inside_or_low_over_the_relief_matches_raymarch(seed, transposed):
    """IoU >= 0.98 with raymarch, and the same depth where both draw (median relative
    difference <= 1e-3: the triangulation and the bilinear surface differ a little)."""
    tex, frame, cam = _sweep_scene(seed, transposed)
    ray = ro.render(tex, frame, cam, method="raymarch")
    mesh = ro.render(tex, frame, cam, method="mesh")
    assert int(ray.mask.sum()) > 0
    assert _iou(mesh.mask, ray.mask) >= 0.98, _iou(mesh.mask, ray.mask)
    both = mesh.mask & ray.mask
    rel = ((mesh.depth - ray.depth).abs() / ray.depth)[both]
    assert float(rel.median()) <= 1e-3, float(rel.median())


@_needs_numba
@pytest.mark.parametrize(("seed", "transposed"), [*_SWEEP[::3], (-1, False)])
def test_fused_kernel_equals_torch_engine_across_the_near_plane(seed, transposed):
    """The compiled fused kernel and the torch engine: the same pixels (up to ties on an
    edge) and the same coordinates and depth to 1e-9 on 99 % of them."""
    tex, frame, cam = _repro() if seed < 0 else _sweep_scene(seed, transposed)
    kernel = ro.render(tex, frame, cam, method="mesh")
    with engines.forced("torch"):
        reference = ro.render(tex, frame, cam, method="mesh")
    union = int((kernel.mask | reference.mask).sum())
    differ = int((kernel.mask ^ reference.mask).sum())
    assert differ <= max(2, 0.002 * union), (differ, union)
    both = kernel.mask & reference.mask
    assert bool(both.any())
    coords = (kernel.coords - reference.coords).abs().amax(1, keepdim=True)[both]
    assert float(torch.quantile(coords, 0.99)) < 1e-9, float(coords.max())
    depth = ((kernel.depth - reference.depth).abs() / reference.depth)[both]
    assert float(torch.quantile(depth, 0.99)) < 1e-9, float(depth.max())


def _grid_across_the_camera():
    """A flat 6x6 vertex grid on the plane z = 0.5 - 0.4 x (camera coordinates; the camera
    at the origin, 0.5 in front of it): its columns x > 1.25 are behind the camera.
    Returns rasterize_grid_mesh's inputs with homogeneous pixels."""
    ys, xs = torch.meshgrid(torch.arange(6.0, dtype=torch.float64),
                            torch.arange(6.0, dtype=torch.float64), indexing="ij")
    world = torch.stack([xs - 2.5, ys - 2.5, 1.5 - 0.4 * xs])[None]  # (1, 3, 6, 6)
    K = torch.tensor([[4.0, 0.0, 8.0], [0.0, 4.0, 8.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    homogeneous = torch.einsum("ij,bjhw->bihw", K, world)
    z = homogeneous[:, 2:3]
    near = 1e-6
    front = z > near
    safe = torch.where(front, z, torch.ones_like(z))
    positions = torch.where(front, homogeneous[:, :2] / safe, torch.zeros_like(safe))
    weight = torch.where(front, 1.0 / safe, -1.0 / torch.clamp(z, max=-near))
    valid = torch.ones_like(z, dtype=torch.bool)
    attributes = torch.cat([world, torch.ones_like(z)], 1)
    return positions, weight, valid, attributes, homogeneous, near


@_needs_numba
def test_generic_kernels_draw_the_part_in_front_of_the_camera():
    """rasterize_grid_mesh with homogeneous pixels: both engines draw the triangles that
    cross the near plane where they are in front, with the attributes of the surface there
    (the world point, so camera z is 1 / weight), and agree."""
    positions, weight, valid, attributes, homogeneous, near = _grid_across_the_camera()
    results = []
    for engine in ("numba", "torch"):
        results.append(rasterize_grid_mesh(positions, weight, valid, attributes, (17, 17),
                                           torch.ones(1, dtype=torch.float64), engine=engine,
                                           homogeneous=homogeneous, near=near))
    (attr_n, w_n, mask_n), (attr_t, w_t, mask_t) = results
    # the grid's left edge (x = -2.5, z = 1.5) is at column 1.3; to its right the plane is
    # in front of the camera up to its horizon, column 8 + 4 / 0.4 = 18, out of the image
    assert int(mask_n.sum()) > 0.8 * 17 * 17
    assert int((mask_n ^ mask_t).sum()) <= 2
    both = mask_n & mask_t
    assert torch.allclose(attr_n[both.expand_as(attr_n)], attr_t[both.expand_as(attr_t)],
                          atol=1e-9)
    # the interpolated world point is on the plane and in front, at the pixel's ray
    x, y, z = attr_n[0, 0][mask_n[0, 0]], attr_n[0, 1][mask_n[0, 0]], attr_n[0, 2][mask_n[0, 0]]
    assert torch.allclose(z, 0.5 - 0.4 * x, atol=1e-9)
    assert bool((z > 0).all())
    assert torch.allclose(1.0 / w_n[mask_n], z, rtol=1e-9)
    rows, cols = torch.nonzero(mask_n[0, 0], as_tuple=True)
    assert torch.allclose(4.0 * x / z + 8.0, cols.double(), atol=1e-6)
    assert torch.allclose(4.0 * y / z + 8.0, rows.double(), atol=1e-6)
    # without homogeneous pixels the crossing triangles are dropped, as before
    _, _, dropped = rasterize_grid_mesh(positions, weight, valid & (homogeneous[:, 2:3] > near),
                                        attributes, (17, 17), torch.ones(1, dtype=torch.float64))
    assert int(dropped.sum()) < int(mask_n.sum())
