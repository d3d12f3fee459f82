"""ro.render (shading="color") against closed forms.

- A flat relief is plain perspective texture mapping of the quad: compared with
  ``cv2.warpPerspective`` of the colour texture under the plane homography (matching pixel
  centre conventions), its mask with the analytic quad, its depth with the plane's depth.
- On relief, every covered pixel sees a point of the surface on its own ray (reprojection),
  at the camera depth ``z(X) = z(P) (h - d) / h`` with ``P`` the ray's base-plane point.
- Batching, backends, float64, gradients.
"""

from __future__ import annotations

import importlib.util
import math

import cv2
import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.ops.fetch import BACKENDS
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)

ALL_METHODS = ["mesh"] + [pytest.param(m, marks=pytest.mark.skipif(
    importlib.util.find_spec(f"reliefops.ops._{m}") is None,
    reason=f"reliefops/ops/_{m}.py not written yet")) for m in ("two_pass", "splat")] + [
    "raymarch"]


def rotation(rvec):
    return torch.tensor(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0])


def smooth_color(channels, height, width, seed=0):
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, channels, height // 4 + 2, width // 4 + 2, generator=gen,
                        dtype=torch.float64)
    return torch.nn.functional.interpolate(coarse, size=(height, width), mode="bicubic",
                                           align_corners=True).clamp(0, 1)


def tilted_scene(dtype=torch.float64, tex_size=(40, 48), view=(56, 64)):
    """A quad rotated off every axis, seen by a rolled, oblique camera that frames it."""
    frame = ro.ReliefFrame.from_quad(torch.tensor([0.1, 0.0, 0.2], dtype=torch.float64),
                                     (1.2, 1.0), 0.3, rotation=rotation([0.3, -0.2, 0.5]))
    height, width = view
    K = torch.tensor([[95.0, 0.0, (width - 1) / 2 + 1.3], [0.0, 92.0, (height - 1) / 2 - 0.7],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    eye = (frame.origin + 0.5 * frame.u_axis + 0.5 * frame.v_axis)[0] + 2.3 * (
        frame.normal[0] * 0.9 + 0.25 * frame.u_axis[0] - 0.2 * frame.v_axis[0])
    target = (frame.origin + 0.5 * frame.u_axis + 0.5 * frame.v_axis)[0]
    cam = ro.Camera.look_at(eye, target, torch.tensor([0.3, -1.0, 0.2], dtype=torch.float64),
                            K, view)
    return frame.to(dtype=dtype), cam.to(dtype=dtype), tex_size


def plane_homography(frame, cam, tex_size):
    """3x3 map from texel-image pixel coordinates (x = u - 0.5, y = v - 0.5) to view pixels."""
    height, width = tex_size
    R, t, K = cam.R[0].double(), cam.t[0].double(), cam.K[0].double()
    a, b = frame.u_axis[0].double() / width, frame.v_axis[0].double() / height
    o = frame.origin[0].double()
    H = K @ torch.stack([R @ a, R @ b, R @ o + t], 1)
    half = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]], dtype=torch.float64)
    return (H @ half).numpy(), H.numpy()


def view_texel_coords(H_uv, view):
    height, width = view
    ys, xs = np.mgrid[0:height, 0:width]
    pix = np.stack([xs, ys, np.ones_like(xs)], 0).reshape(3, -1).astype(np.float64)
    uvw = np.linalg.inv(H_uv) @ pix
    return (uvw[0] / uvw[2]).reshape(height, width), (uvw[1] / uvw[2]).reshape(height, width)


def psnr(a, b):
    mse = float(((a - b) ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(1.0 / mse)


@pytest.mark.parametrize("method", ALL_METHODS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_flat_relief_is_perspective_texture_mapping(method, backend):
    frame, cam, tex_size = tilted_scene(torch.float32)
    color = smooth_color(3, *tex_size).float()
    tex = ro.ReliefTexture(color, torch.zeros(1, 1, *tex_size))
    out = ro.render(tex, frame, cam, method=method, backend=backend)
    H_img, H_uv = plane_homography(frame, cam, tex_size)
    img = color[0].permute(1, 2, 0).numpy()
    warped = cv2.warpPerspective(img, np.linalg.inv(H_img), (cam.size[1], cam.size[0]),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REPLICATE)
    u, v = view_texel_coords(H_uv, cam.size)
    interior = torch.from_numpy((u > 1) & (u < tex_size[1] - 1) & (v > 1) & (v < tex_size[0] - 1))
    assert int(interior.sum()) > 0.3 * interior.numel()
    ours = out.color[0].permute(1, 2, 0)[interior]
    ref = torch.from_numpy(warped)[interior]
    assert psnr(ours, ref) > 40.0
    # The mask is the analytic quad (pixels within 0.02 texel of its outline may go either way).
    quad = (u >= 0) & (u <= tex_size[1]) & (v >= 0) & (v <= tex_size[0])
    edge = ((np.abs(u) < 0.02) | (np.abs(u - tex_size[1]) < 0.02) | (np.abs(v) < 0.02)
            | (np.abs(v - tex_size[0]) < 0.02))
    mismatch = (out.mask[0, 0].numpy() != quad) & ~edge
    assert int(mismatch.sum()) == 0
    # Coords are the plane's texel coordinates.
    m = out.mask[0, 0]
    assert float((out.coords[0, 0][m].double() - torch.from_numpy(u)[m]).abs().max()) < 2e-3
    assert float((out.coords[0, 1][m].double() - torch.from_numpy(v)[m]).abs().max()) < 2e-3


@pytest.mark.parametrize("method", ALL_METHODS)
def test_flat_relief_depth_is_the_plane_depth(method):
    frame, cam, tex_size = tilted_scene(torch.float64)
    tex = ro.ReliefTexture(smooth_color(3, *tex_size), torch.zeros(1, 1, *tex_size,
                                                                   dtype=torch.float64))
    out = ro.render(tex, frame, cam, method=method)
    R, K = cam.R[0], cam.K[0]
    C = cam.center[0]
    ys, xs = torch.meshgrid(torch.arange(cam.size[0], dtype=torch.float64),
                            torch.arange(cam.size[1], dtype=torch.float64), indexing="ij")
    rays = torch.einsum("ij,jhw->ihw", R.T @ torch.linalg.inv(K),
                        torch.stack([xs, ys, torch.ones_like(xs)]))
    n = torch.cross(frame.u_axis[0], frame.v_axis[0], dim=0)
    z = (n @ (frame.origin[0] - C)) / torch.einsum("i,ihw->hw", n, rays)
    m = out.mask[0, 0]
    rel = ((out.depth[0, 0][m] - z[m]) / z[m]).abs()
    assert float(rel.max()) < 1e-9
    assert bool(torch.isposinf(out.depth[0, 0][~m]).all())


def relief_scene(dtype=torch.float64):
    frame, cam, tex_size = tilted_scene(dtype, tex_size=(24, 28), view=(48, 56))
    height, width = tex_size
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                            torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    disp = 0.7 * torch.exp(-((xs - 10) ** 2 + (ys - 12) ** 2) / 20)
    disp[3:9, 17:23] = 0.9  # block with walls
    disp[15:17, 20:22] = 1.0  # thin pillar
    tex = ro.ReliefTexture(smooth_color(3, height, width, seed=3).to(dtype),
                           disp[None, None].to(dtype))
    return tex, frame, cam


@pytest.mark.parametrize("method", ALL_METHODS)
def test_relief_pixels_see_points_on_their_own_rays_at_the_exact_depth(method):
    """X(coords, d) projects onto the pixel, its camera z is the depth, and
    z(X) = z(P) (h - d) / h with P where the pixel's ray meets the base plane (computed
    here from scratch)."""
    tex, frame, cam = relief_scene()
    surf = ro.visible_surface(tex, frame, cam, method=method)
    m = surf["mask"][0, 0]
    assert float(m.double().mean()) > 0.25
    height, width = tex.size
    c, d = surf["coords"][0], surf["displacement"][0, 0]
    X = (frame.origin[0, :, None, None] + c[0] / width * frame.u_axis[0, :, None, None]
         + c[1] / height * frame.v_axis[0, :, None, None] + d * frame.height[0, :, None, None])
    x_cam = torch.einsum("ij,jhw->ihw", cam.R[0], X) + cam.t[0, :, None, None]
    pix = torch.einsum("ij,jhw->ihw", cam.K[0], x_cam)
    px, py = pix[0] / pix[2], pix[1] / pix[2]
    ys, xs = torch.meshgrid(torch.arange(cam.size[0], dtype=torch.float64),
                            torch.arange(cam.size[1], dtype=torch.float64), indexing="ij")
    reproj = torch.hypot(px - xs, py - ys)[m]
    depth = surf["depth"][0, 0]
    if method == "mesh":  # exact surface point of the reconstructed mesh
        assert float(reproj.max()) < 1e-6
        assert float(((x_cam[2] - depth) / depth)[m].abs().max()) < 1e-9
    # z(X) = z(P) (h - d) / h, all methods.
    C = cam.center[0]
    M = torch.stack([frame.u_axis[0] / width, frame.v_axis[0] / height, frame.height[0]], 1)
    ue, ve, h = torch.linalg.solve(M, C - frame.origin[0]).tolist()
    rays = torch.einsum("ij,jhw->ihw", cam.R[0].T @ torch.linalg.inv(cam.K[0]),
                        torch.stack([xs, ys, torch.ones_like(xs)]))
    n = torch.cross(frame.u_axis[0], frame.v_axis[0], dim=0)
    z_plane = (n @ (frame.origin[0] - C)) / torch.einsum("i,ihw->hw", n, rays)
    expect = z_plane * (h - d) / h
    assert float(((depth - expect) / expect)[m].abs().max()) < 1e-9


@pytest.mark.parametrize("method", ALL_METHODS)
def test_backends_agree_within_1e_4(method):
    tex, frame, cam = relief_scene(torch.float32)
    a = ro.render(tex, frame, cam, method=method, backend="torch")
    b = ro.render(tex, frame, cam, method=method, backend="opencv")
    assert torch.equal(a.mask, b.mask)
    assert float((a.color - b.color).abs().max()) < 1e-4
    torch.testing.assert_close(a.depth, b.depth)


def batch_of_views(dtype):
    tex, frame, cam = relief_scene(dtype)
    eyes = cam.center + torch.tensor([[0.0, 0, 0], [0.4, -0.3, 0.2], [-0.5, 0.2, 0.1]],
                                     dtype=dtype)
    target = (frame.origin + 0.5 * frame.u_axis + 0.5 * frame.v_axis)[0]
    cams = ro.Camera.look_at(eyes, target, torch.tensor([0.3, -1.0, 0.2], dtype=dtype),
                             cam.K[0], cam.size)
    return tex, frame, cams


def single(cam, i):
    return ro.Camera(cam.K[i:i + 1] if cam.K.shape[0] > 1 else cam.K, cam.R[i:i + 1],
                     cam.t[i:i + 1], cam.size)


def assert_same_result(a, b, method):
    """Masks identical; values bit-identical for "mesh" (per-item rasterisation), within
    float rounding for the texture-space methods, whose ``margin="auto"`` domain is the
    union over the batch (cell positions are then computed from another origin)."""
    assert torch.equal(a.mask, b.mask)
    atol = 0.0 if method == "mesh" else {torch.float32: 2e-6, torch.float64: 1e-12}[a.color.dtype]
    torch.testing.assert_close(a.color, b.color, atol=atol, rtol=0)
    torch.testing.assert_close(a.depth, b.depth, atol=atol, rtol=atol)
    torch.testing.assert_close(a.coords, b.coords, atol=atol * 10, rtol=0, equal_nan=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("method", ALL_METHODS)
def test_one_texture_broadcast_over_n_cameras_is_exactly_per_item(dtype, method):
    tex, frame, cams = batch_of_views(dtype)
    out = ro.render(tex, frame, cams, method=method)
    assert out.color.shape[0] == 3 and out.color.dtype == dtype
    for i in range(3):
        one = ro.render(tex, frame, single(cams, i), method=method)
        assert_same_result(ro.RenderResult(out.color[i:i + 1], out.depth[i:i + 1],
                                           out.mask[i:i + 1], out.coords[i:i + 1]), one, method)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("method", ALL_METHODS)
def test_b_textures_with_b_cameras_are_exactly_per_item(dtype, method):
    tex, frame, cams = batch_of_views(dtype)
    colors = torch.cat([tex.color, tex.color.flip(-1), 1 - tex.color])
    disps = torch.cat([tex.displacement, tex.displacement.flip(-2), 0.5 * tex.displacement])
    texs = ro.ReliefTexture(colors, disps)
    out = ro.render(texs, frame, cams, method=method)
    for i in range(3):
        one = ro.render(ro.ReliefTexture(colors[i:i + 1], disps[i:i + 1]), frame,
                        single(cams, i), method=method)
        assert_same_result(ro.RenderResult(out.color[i:i + 1], out.depth[i:i + 1],
                                           out.mask[i:i + 1], out.coords[i:i + 1]), one, method)


def test_float64_and_float32_agree():
    tex, frame, cam = relief_scene(torch.float64)
    a = ro.render(tex, frame, cam)
    b = ro.render(tex.to(torch.float32), frame.to(torch.float32), cam.to(torch.float32))
    assert a.color.dtype == torch.float64 and b.color.dtype == torch.float32
    same = a.mask & b.mask
    assert float((a.mask != b.mask).double().mean()) < 0.002  # silhouette rounding only
    assert float((a.color - b.color.double()).abs()[same.expand_as(a.color)].max()) < 1e-3
    assert float(((a.depth - b.depth.double()) / a.depth)[same].abs().max()) < 1e-5


def test_masked_texels_are_never_seen():
    tex, frame, cam = relief_scene()
    mask = torch.ones(1, 1, *tex.size, dtype=torch.bool)
    mask[..., 2:10, 15:25] = False  # remove the block and its surroundings
    masked = ro.ReliefTexture(tex.color, tex.displacement, mask=mask)
    out = ro.render(masked, frame, cam)
    c = out.coords[0]
    m = out.mask[0, 0]
    # Nothing drawn from inside the hole (beyond its half-texel bilinear rim).
    inside = (c[0] > 15.5 + 1e-6) & (c[0] < 24.5 - 1e-6) & (c[1] > 2.5 + 1e-6) & (
        c[1] < 9.5 - 1e-6)
    assert not bool(inside[m].any())
    assert bool(m.any())
    # Pixels that see the ground elsewhere are unchanged.
    full = ro.render(tex, frame, cam)
    far = m & full.mask[0, 0] & ((full.coords[0, 0] < 12) | (full.coords[0, 1] > 13))
    torch.testing.assert_close(out.color[0][:, far], full.color[0][:, far])


def test_margin_zero_clips_to_the_quad_and_auto_does_not():
    tex, frame, cam = relief_scene()
    auto = ro.render(tex, frame, cam, margin="auto")
    zero = ro.render(tex, frame, cam, margin=0)
    assert bool((zero.mask <= auto.mask).all())
    # Relief leaning over the quad's outline is seen with "auto" only.
    assert int((auto.mask & ~zero.mask).sum()) > 0
    both = zero.mask
    torch.testing.assert_close(zero.color[:, :, both[0, 0]], auto.color[:, :, both[0, 0]])


def test_viewer_behind_or_in_the_base_plane_gives_an_empty_result():
    tex, frame, cam = relief_scene()
    target = (frame.origin + 0.5 * frame.u_axis + 0.5 * frame.v_axis)[0]
    up = torch.tensor([0.3, -1.0, 0.2], dtype=torch.float64)
    for eye in (target - 2.0 * frame.normal[0],  # behind
                target + 0.8 * frame.u_axis[0]):  # in the plane
        back = ro.Camera.look_at(eye, target, up, cam.K, cam.size)
        for method in ("mesh", "two_pass", "splat", "raymarch"):
            out = ro.render(tex, frame, back, method=method)
            assert not bool(out.mask.any())
            assert bool((out.color == 0).all())
            assert bool(torch.isposinf(out.depth).all())
            assert bool(torch.isnan(out.coords).all())


def test_viewer_inside_the_relief_volume_mesh_renders():
    tex, frame, cam = relief_scene()
    # Eye above the ground at 0.3 of the height, below the block top (0.9) and pillar (1.0).
    M = torch.stack([frame.u_axis[0] / 28, frame.v_axis[0] / 24, frame.height[0]], 1)
    eye = frame.origin[0] + M @ torch.tensor([2.0, 20.0, 0.3], dtype=torch.float64)
    target = frame.origin[0] + M @ torch.tensor([20.0, 6.0, 0.5], dtype=torch.float64)
    inside = ro.Camera.look_at(eye, target, frame.height[0], cam.K, cam.size)
    out = ro.render(tex, frame, inside)
    assert float(out.mask.double().mean()) > 0.2
    assert not bool(torch.isnan(out.color).any())
    assert bool(torch.isfinite(out.depth[out.mask]).all())
    assert bool((out.depth[out.mask] > 0).all())


@pytest.mark.parametrize("method", ALL_METHODS)
def test_gradcheck_colour_wrt_the_colour_texture(method):
    disp = torch.zeros(1, 1, 6, 6, dtype=torch.float64)
    disp[..., 2:4, 2:4] = 0.5
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (1.0, 1.0), 0.2)
    K = torch.tensor([[9.0, 0, 3.5], [0, 9.0, 3.5], [0, 0, 1]], dtype=torch.float64)
    cam = ro.Camera.look_at(torch.tensor([0.2, -0.3, -1.5], dtype=torch.float64),
                            torch.zeros(3, dtype=torch.float64),
                            torch.tensor([0.0, -1, 0], dtype=torch.float64), K, (8, 8))
    color = torch.rand(1, 3, 6, 6, dtype=torch.float64, requires_grad=True)

    def colour_of(c):
        return ro.render(ro.ReliefTexture(c, disp), frame, cam, method=method).color

    assert bool(ro.render(ro.ReliefTexture(color.detach(), disp), frame, cam,
                          method=method).mask.any())
    assert torch.autograd.gradcheck(colour_of, (color,), eps=1e-6, atol=1e-6, fast_mode=True)
