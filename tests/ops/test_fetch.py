"""Texel fetches, the offset-texture fetch and view rays, against direct OpenCV calls and
independent NumPy oracles."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.ops import fetch as F
from reliefops.ops import prewarp as P
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)


def bilinear_oracle(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Border-clamped bilinear lookup of ``image`` (C, H, W) at texel coords (texel centres at
    j + 0.5), written out by hand in float64."""
    _, height, width = image.shape
    x = np.clip(u - 0.5, 0, width - 1)
    y = np.clip(v - 0.5, 0, height - 1)
    j0 = np.clip(np.floor(x), 0, max(width - 2, 0)).astype(int)
    i0 = np.clip(np.floor(y), 0, max(height - 2, 0)).astype(int)
    j1, i1 = np.minimum(j0 + 1, width - 1), np.minimum(i0 + 1, height - 1)
    fx, fy = x - j0, y - i0
    top = image[:, i0, j0] * (1 - fx) + image[:, i0, j1] * fx
    bottom = image[:, i1, j0] * (1 - fx) + image[:, i1, j1] * fx
    return top * (1 - fy) + bottom * fy


def random_coords(batch, shape, extent, seed, dtype=torch.float32):
    """Uniform texel coordinates over ``extent`` plus 2 texels of out-of-range on each side."""
    gen = torch.Generator().manual_seed(seed)
    c = torch.rand(batch, 2, *shape, generator=gen, dtype=torch.float64)
    scale = torch.tensor([extent[1] + 4.0, extent[0] + 4.0], dtype=torch.float64)
    return (c * scale[:, None, None] - 2.0).to(dtype)


@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("backend", F.BACKENDS)
def test_sample_texels_matches_the_bilinear_oracle(channels, backend):
    gen = torch.Generator().manual_seed(channels)
    image = torch.rand(2, channels, 7, 10, generator=gen)
    coords = random_coords(2, (9, 11), (7, 10), seed=1)
    out = F.sample_texels(image, coords, backend)
    for b in range(2):
        ref = bilinear_oracle(image[b].double().numpy(), coords[b, 0].double().numpy(),
                              coords[b, 1].double().numpy())
        np.testing.assert_allclose(out[b].numpy(), ref, atol=2e-6)


@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("shapes", [((1, 2), (3, 2)), ((3, 2), (1, 2)), ((2, 2), (2, 2))],
                         ids=["image1_coordsN", "imageN_coords1", "B_B"])
def test_sample_texels_backends_agree_float32(channels, shapes):
    (bi, _), (bc, _) = shapes
    gen = torch.Generator().manual_seed(7)
    image = torch.rand(bi, channels, 13, 9, generator=gen)
    coords = random_coords(bc, (17, 15), (13, 9), seed=3)
    a = F.sample_texels(image, coords, "torch")
    b = F.sample_texels(image, coords, "opencv")
    assert a.shape == b.shape == (max(bi, bc), channels, 17, 15)
    assert float((a - b).abs().max()) < 1e-4


@pytest.mark.parametrize("channels", [2, 5, 6, 7])
def test_sample_texels_backends_agree_many_channels(channels):
    """Including 2 and 6 channels: OpenCV remaps a 2-channel float image with 1/32
    fixed-point weights, so groups of 2 are split (1e-2 errors otherwise)."""
    image = torch.rand(1, channels, 9, 9, generator=torch.Generator().manual_seed(0))
    coords = random_coords(1, (12, 12), (9, 9), seed=2)
    a, b = F.sample_texels(image, coords, "torch"), F.sample_texels(image, coords, "opencv")
    assert float((a - b).abs().max()) < 1e-4


@pytest.mark.parametrize("channels", [1, 3])
def test_sample_texels_backends_agree_float64(channels):
    image = torch.rand(1, channels, 9, 9, generator=torch.Generator().manual_seed(0),
                       dtype=torch.float64)
    coords = random_coords(1, (12, 12), (9, 9), seed=2, dtype=torch.float64)
    a, b = F.sample_texels(image, coords, "torch"), F.sample_texels(image, coords, "opencv")
    assert b.dtype == torch.float64
    assert float((a - b).abs().max()) < 1e-6


def test_sample_texels_float64_torch_is_exact():
    image = torch.rand(2, 3, 6, 8, generator=torch.Generator().manual_seed(1),
                       dtype=torch.float64)
    coords = random_coords(2, (5, 7), (6, 8), seed=4, dtype=torch.float64)
    out = F.sample_texels(image, coords)
    assert out.dtype == torch.float64
    for b in range(2):
        ref = bilinear_oracle(image[b].numpy(), coords[b, 0].numpy(), coords[b, 1].numpy())
        np.testing.assert_allclose(out[b].numpy(), ref, atol=1e-12)


def test_opencv_backend_large_batch_precision():
    image = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    coords = random_coords(100, (64, 64), (64, 64), seed=5)
    a, b = F.sample_texels(image, coords, "torch"), F.sample_texels(image, coords, "opencv")
    assert float((a - b).abs().max()) < 1e-4


def test_opencv_backend_batch_beyond_shrt_max_rows():
    image = torch.rand(1, 1, 4, 4)
    coords = random_coords(110, (300, 4), (4, 4), seed=6)
    F.sample_texels(image, coords, "opencv")


@pytest.mark.parametrize("backend", F.BACKENDS)
def test_sample_texels_nan_coordinates_fetch_zero(backend):
    image = torch.rand(1, 3, 4, 4) + 1.0
    coords = torch.full((1, 2, 2, 3), 1.5)
    coords[0, 0, 0, 0] = float("nan")
    coords[0, 1, 1, 2] = float("nan")
    out = F.sample_texels(image, coords, backend)
    assert bool((out[0, :, 0, 0] == 0).all()) and bool((out[0, :, 1, 2] == 0).all())
    assert bool((out[0, :, 0, 1] > 0).all())


def test_sample_texels_is_differentiable_in_the_image():
    image = torch.rand(1, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    coords = random_coords(1, (3, 4), (4, 5), seed=8, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda im: F.sample_texels(im, coords), (image,))


# ----------------------------------------------------------------------------------------
# The offset-texture fetch.

def relief_offset_map(margin, dtype=torch.float64):
    size = (10, 12)
    ys, xs = torch.meshgrid(torch.arange(10.0) + 0.5, torch.arange(12.0) + 0.5, indexing="ij")
    disp = (0.6 * torch.exp(-((xs - 6) ** 2 + (ys - 5) ** 2) / 6))[None, None]
    disp[..., 2:4, 8:11] = 0.8
    tex = ro.ReliefTexture(torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(2),
                                      dtype=torch.float64).to(dtype), disp.to(dtype))
    frame = ro.ReliefFrame(torch.zeros(3, dtype=dtype), torch.tensor([12.0, 0, 0], dtype=dtype),
                           torch.tensor([0, 10.0, 0], dtype=dtype),
                           torch.tensor([0, 0, -8.0], dtype=dtype))
    center = torch.tensor([-20.0, 30, -16.0], dtype=dtype)  # (u_e, v_e, h) = (-20, 30, 2)
    return tex, P.offset_map(tex, frame, center, margin=margin)


@pytest.mark.parametrize("backend", F.BACKENDS)
@pytest.mark.parametrize("margin", [0, 3])
def test_fetch_offset_equals_cv2_remap_with_relative_offsets(backend, margin):
    """DESIGN.md: the offsets are OpenCV's relative map (in texels, shifted by the map's
    origin when there is a margin): cv2.remap(img, off_u + u0, off_v + v0, INTER_LINEAR |
    WARP_RELATIVE_MAP)."""
    tex, om = relief_offset_map(margin, torch.float32)
    u0, v0 = om.origin
    assert (u0, v0) == (-margin, -margin)
    assert bool(om.mask.any()) and bool((om.offsets.abs() > 0.5).any())
    img = tex.color[0].permute(1, 2, 0).numpy()
    expect = cv2.remap(img, om.offsets[0, 0].numpy() + u0, om.offsets[0, 1].numpy() + v0,
                       cv2.INTER_LINEAR | cv2.WARP_RELATIVE_MAP,
                       borderMode=cv2.BORDER_REPLICATE)
    out = F.fetch_offset(tex.color, om, backend)[0].permute(1, 2, 0).numpy()
    m = om.mask[0, 0].numpy()
    assert np.abs(out[m] - expect[m]).max() < 1e-5
    assert (out[~m] == 0).all()


def test_fetch_offset_backends_agree_and_broadcast():
    tex, om = relief_offset_map(2, torch.float32)
    images = torch.cat([tex.color, 1 - tex.color, tex.color ** 2])
    a = F.fetch_offset(images, om, "torch")
    b = F.fetch_offset(images, om, "opencv")
    assert a.shape == (3, 3, *om.size)
    assert float((a - b).abs().max()) < 1e-4
    for i in range(3):
        torch.testing.assert_close(a[i:i + 1], F.fetch_offset(images[i:i + 1], om))


def test_sample_offset_map_at_cell_centres_is_the_map():
    _, om = relief_offset_map(2)
    src, disp, mask = F.sample_offset_map(om, om.positions())
    assert torch.equal(mask, om.mask)
    torch.testing.assert_close(src, om.source(), equal_nan=True, atol=1e-12, rtol=0)
    torch.testing.assert_close(disp, om.displacement, atol=1e-12, rtol=0)


def hand_offset_map(sources):
    """An OffsetMap (1, 2, 1, W) built by hand from absolute source u's (v = 0.5)."""
    width = len(sources)
    src = torch.tensor(sources, dtype=torch.float64)
    pos = torch.arange(width, dtype=torch.float64) + 0.5
    offsets = torch.stack([src - pos, torch.zeros(width, dtype=torch.float64)])[None, :, None]
    return P.OffsetMap(offsets, torch.ones(1, 1, 1, width, dtype=torch.bool),
                       (src / 10)[None, None, None], (0, 0))


def test_sample_offset_map_interpolates_continuous_surfaces_linearly():
    om = hand_offset_map([0.5, 1.3, 2.1, 2.9])  # smooth: sources 0.8 apart
    u = torch.tensor([0.5, 0.9, 1.5, 2.25, 3.5], dtype=torch.float64)
    pos = torch.stack([u, torch.full_like(u, 0.5)])[None, :, None]
    src, disp, mask = F.sample_offset_map(om, pos)
    assert bool(mask.all())
    expect = np.interp(u.numpy(), [0.5, 1.5, 2.5, 3.5], [0.5, 1.3, 2.1, 2.9])
    np.testing.assert_allclose(src[0, 0, 0].numpy(), expect, atol=1e-12)
    np.testing.assert_allclose(disp[0, 0, 0].numpy(), expect / 10, atol=1e-12)


def test_sample_offset_map_never_blends_across_an_occlusion_edge():
    om = hand_offset_map([0.5, 1.5, 9.0, 10.0])  # a 7.5-texel jump between cells 1 and 2
    u = torch.tensor([1.7, 1.95, 2.05, 2.3], dtype=torch.float64)
    pos = torch.stack([u, torch.full_like(u, 0.5)])[None, :, None]
    src, _, mask = F.sample_offset_map(om, pos)
    assert bool(mask.all())
    s = src[0, 0, 0]
    # Each side continues its own surface: left of the boundary (nearest cell 1) the offset
    # of cells 0-1 (0), right of it that of cells 2-3 (+6.5).  A blend across the edge would
    # give sources in between (the hidden texels 2..8).
    torch.testing.assert_close(s[:2], u[:2], atol=1e-12, rtol=0)
    torch.testing.assert_close(s[2:], u[2:] + 6.5, atol=1e-12, rtol=0)


def test_sample_offset_map_outside_or_empty_is_nan():
    om = hand_offset_map([0.5, 1.5, 2.5])
    om.mask[0, 0, 0, 2] = False
    u = torch.tensor([-0.6, 2.7, 3.6, 1.0], dtype=torch.float64)
    pos = torch.stack([u, torch.full_like(u, 0.5)])[None, :, None]
    src, disp, mask = F.sample_offset_map(om, pos)
    assert mask[0, 0, 0].tolist() == [False, False, False, True]
    assert bool(torch.isnan(src[0, :, 0, :3]).all())
    assert bool((disp[0, 0, 0, :3] == 0).all())


# ----------------------------------------------------------------------------------------
# View rays.

def camera_and_frame(dtype=torch.float64):
    rvec = np.array([0.3, -0.5, 0.2])
    R = torch.tensor(cv2.Rodrigues(rvec)[0], dtype=dtype)
    K = torch.tensor([[30.0, 0.0, 11.5], [0.0, 28.0, 9.5], [0.0, 0.0, 1.0]], dtype=dtype)
    t = torch.tensor([0.1, -0.2, 3.0], dtype=dtype)
    cam = ro.Camera(K, R, t, (20, 24))
    frame = ro.ReliefFrame.from_quad(torch.tensor([0.0, 0.1, 0.3], dtype=dtype), (2.0, 1.5), 0.3,
                                     rotation=R.T)
    return cam, frame


def test_plane_intersections_match_ray_plane_algebra():
    cam, frame = camera_and_frame()
    tex_size = (10, 16)
    P_uv, z, hit = F.plane_intersections(frame, cam, tex_size)
    K, R, t = cam.K[0].numpy(), cam.R[0].numpy(), cam.t[0].numpy()
    C = -R.T @ t
    ys, xs = np.mgrid[0:20, 0:24]
    pix = np.stack([xs, ys, np.ones_like(xs)], 0).reshape(3, -1).astype(np.float64)
    rays = R.T @ np.linalg.inv(K) @ pix  # unit camera depth
    o, a, b = (frame.origin[0].numpy(), frame.u_axis[0].numpy() / 16,
               frame.v_axis[0].numpy() / 10)
    n = np.cross(a, b)
    s = (n @ (o - C)) / (n @ rays)
    X = C[:, None] + s * rays
    uv = np.linalg.solve(np.stack([a, b, n], 1), X - o[:, None])
    front = s > 0
    assert front.sum() > 100
    np.testing.assert_array_equal(hit[0, 0].numpy().reshape(-1), front)
    np.testing.assert_allclose(P_uv[0, 0].numpy().reshape(-1)[front], uv[0][front], atol=1e-9)
    np.testing.assert_allclose(P_uv[0, 1].numpy().reshape(-1)[front], uv[1][front], atol=1e-9)
    np.testing.assert_allclose(z[0, 0].numpy().reshape(-1)[front], s[front], rtol=1e-12)
    # Camera depth of the intersection is its camera-space z.
    cam_z = (R @ X + t[:, None])[2]
    np.testing.assert_allclose(cam_z[front], s[front], rtol=1e-10)


def test_plane_intersections_behind_or_parallel_do_not_hit():
    K = torch.tensor([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]], dtype=torch.float64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (1.0, 1.0), 0.2)
    # Looking away from the plane (z = 0) from z = -1: every ray meets it behind the camera.
    away = ro.Camera.look_at(torch.tensor([0.0, 0, -1], dtype=torch.float64),
                             torch.tensor([0.0, 0, -2], dtype=torch.float64),
                             torch.tensor([0.0, -1, 0], dtype=torch.float64), K, (10, 10))
    P_uv, z, hit = F.plane_intersections(frame, away, (8, 8))
    assert not bool(hit.any()) and bool(torch.isposinf(z).all())
    assert not bool(torch.isnan(P_uv).any())
    # In the plane, looking along it: the centre row is parallel (no hit, no NaN).
    level = ro.Camera.look_at(torch.tensor([0.0, -3, 0], dtype=torch.float64),
                              torch.tensor([0.0, 0, 0], dtype=torch.float64),
                              torch.tensor([0.0, 0, -1], dtype=torch.float64), K, (10, 10))
    P_uv, z, hit = F.plane_intersections(frame, level, (8, 8))
    assert not bool(torch.isnan(P_uv).any()) and not bool(torch.isnan(z).any())
    assert not bool(hit.any())


def test_project_points_inverts_pixel_rays():
    cam, _ = camera_and_frame()
    rays = F.pixel_rays(cam)
    depth = torch.linspace(0.5, 4.0, 24, dtype=torch.float64)[None, None, None]
    points = cam.center[:, :, None, None] + depth * rays
    pix, z = F.project_points(points, cam)
    ys, xs = torch.meshgrid(torch.arange(20.0), torch.arange(24.0), indexing="ij")
    torch.testing.assert_close(pix[0, 0], xs.double(), atol=1e-9, rtol=0)
    torch.testing.assert_close(pix[0, 1], ys.double(), atol=1e-9, rtol=0)
    torch.testing.assert_close(z[0, 0], depth[0, 0].expand(20, 24), atol=1e-12, rtol=0)
    # Points behind the camera get pixel 0 and z <= 0.
    behind = cam.center[:, :, None, None] - rays
    pix, z = F.project_points(behind, cam)
    assert bool((z < 0).all()) and bool((pix == 0).all())


@pytest.mark.parametrize("channels", [1, 3, 6])
def test_remap_on_grid_matches_grid_sample_and_sees_in_place_edits(channels):
    """The OpenCV fetch render uses on the CPU mesh kernel's grid: grid_sample's values with
    zeros padding (empty pixels point far outside), any channel count (groups of <= 4), and
    a texture edited in place is converted again (its cached layout is keyed by version)."""
    from reliefops.ops.fetch import remap_on_grid

    torch.manual_seed(1)
    image = torch.rand(1, channels, 12, 17)
    grid = torch.rand(2, 9, 11, 2) * 2 - 1
    # clamp to the texel centres, as the kernel's grid is, and mark a few pixels empty
    half = torch.tensor([1.0 / 17, 1.0 / 12])
    grid = torch.maximum(torch.minimum(grid, 1 - half), -1 + half)
    grid[0, :3, :4] = -3.0
    expected = torch.nn.functional.grid_sample(image.expand(2, -1, -1, -1), grid, mode="bilinear",
                             padding_mode="zeros", align_corners=False)
    got = remap_on_grid(image, grid)
    assert got.shape == (2, channels, 9, 11) and got.dtype == torch.float32
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
    assert bool((got[0, :, :3, :4] == 0).all())
    image.mul_(0.5)  # in place: a new version, so a new conversion
    torch.testing.assert_close(remap_on_grid(image, grid), 0.5 * expected, atol=1e-5, rtol=0)


def test_sample_offset_map_cuts_a_raised_border_where_the_source_crosses_it():
    """A constant plateau (d = 0.5) over the whole quad: its edge at u = 0 and u = W pre-warps
    to P = E + (X - E) h / (h - d) about the epipole E.  Given tex_size the read-back covers
    that span to within a cell times the map's stretch |1 - (h - d) / h| (0.05 texel here:
    the nearest covered cell's offset is carried to the edge) instead of half a cell, and
    every source lies in [0, W] x [0, H]."""
    H = W = 16
    dtype = torch.float64
    tex = ro.ReliefTexture(torch.rand(1, 3, H, W, dtype=dtype),
                           torch.full((1, 1, H, W), 0.5, dtype=dtype))
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0), height_scale=0.2)
    center = torch.tensor([[0.3, 0.2, -1.5]], dtype=dtype)
    om = P.offset_map(tex, frame, center, method="mesh", margin="auto")
    u_e, v_e, h = P.frame_coordinates(frame, center, (H, W))[0].tolist()
    scale = h / (h - 0.5)
    lo, hi = u_e + (0.0 - u_e) * scale, u_e + (W - u_e) * scale
    u = torch.linspace(-2.0, W + 2.0, 2001, dtype=dtype)
    positions = torch.stack([u, torch.full_like(u, H / 2)])[None, :, None, :]
    source, _, mask = F.sample_offset_map(om, positions, (H, W))
    covered = u[mask[0, 0, 0]]
    stretch = abs(1 - 1 / scale) + 0.01  # + the sampling step of the line
    assert abs(float(covered.min()) - lo) < stretch and abs(float(covered.max()) - hi) < stretch
    seen = source[0, 0, 0][mask[0, 0, 0]]
    assert float(seen.min()) >= 0.0 and float(seen.max()) <= W
    # Without tex_size: the half-cell rule of the map's resolution (what the fix replaced).
    _, _, coarse = F.sample_offset_map(om, positions)
    assert abs(float(u[coarse[0, 0, 0]].max()) - hi) > 0.1
