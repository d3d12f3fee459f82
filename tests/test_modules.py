"""nn.Module wrappers next to kornia, and camera / array interop against real kornia and
OpenCV projections."""

from __future__ import annotations

import cv2
import kornia
import numpy as np
import pytest
import torch
from torch import nn

import reliefops as ro
from reliefops.modules import (
    CubeMapSampler,
    NormalMapDecoder,
    OffsetFetch,
    OffsetMapper,
    Prewarp,
    PrewarpConstants,
    ReliefRenderer,
    ReliefView,
    TexelSampler,
    WindowDepth,
    from_numpy_image,
    to_numpy_image,
)
from reliefops.ops import depth as depth_ops
from reliefops.ops import fetch, prewarp


def _scene(size=24, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size),
                          indexing="ij")
    tex = ro.ReliefTexture(torch.rand(1, 3, size, size, generator=g, dtype=dtype),
                           (0.6 * torch.exp(-(x**2 + y**2) * 3))[None, None].to(dtype))
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0), 0.2)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]], dtype=dtype)
    eyes = torch.tensor([[0.3, -0.2, -2.0], [-0.4, 0.1, -1.8]], dtype=dtype)
    cam = ro.Camera.look_at(eyes, torch.zeros(2, 3, dtype=dtype),
                            torch.tensor([0.0, -1.0, 0.0], dtype=dtype), K.expand(2, 3, 3),
                            (32, 32))
    return tex, frame, cam


def test_relief_renderer_is_one_render_call():
    tex, frame, cam = _scene()
    env = ro.CubeMap(torch.rand(1, 6, 3, 8, 8, generator=torch.Generator().manual_seed(1)))
    module = ReliefRenderer(shading="reflect", env=env, reflectivity=0.7)
    got = module(tex, frame, cam)
    expected = ro.render(tex, frame, cam, shading="reflect", env=env, reflectivity=0.7)
    assert torch.equal(got.color, expected.color) and torch.equal(got.depth, expected.depth)
    assert "env_faces" in dict(module.named_buffers())
    assert module.double().env_faces.dtype == torch.float64  # buffers follow .to()


def test_relief_view_in_sequential_with_kornia_and_gradients():
    tex, frame, cam = _scene()
    blur = kornia.filters.GaussianBlur2d((3, 3), (0.8, 0.8))
    pipeline = nn.Sequential(kornia.enhance.AdjustBrightness(0.1),
                             ReliefView(tex.displacement, frame, cam), blur,
                             kornia.color.RgbToGrayscale())
    color = tex.color.clone().requires_grad_(True)
    out = pipeline(color)
    assert out.shape == (2, 1, 32, 32)
    manual = ro.render(ro.ReliefTexture(kornia.enhance.adjust_brightness(color, 0.1),
                                        tex.displacement), frame, cam).color
    torch.testing.assert_close(out, kornia.color.rgb_to_grayscale(blur(manual)))
    out.sum().backward()
    assert color.grad is not None and float(color.grad.abs().sum()) > 0


def test_op_wrappers_match_functional_ops():
    tex, frame, cam = _scene()
    centre = cam.center[:1]
    consts = PrewarpConstants()(frame, centre, tex.size)
    torch.testing.assert_close(consts, prewarp.prewarp_constants(frame, centre, tex.size))
    torch.testing.assert_close(Prewarp()(tex.displacement, consts),
                               prewarp.prewarp_coordinates(tex.displacement, consts))
    omap = OffsetMapper(margin=0)(tex, frame, centre)
    ref = prewarp.offset_map(tex, frame, centre, margin=0)
    assert torch.equal(omap.offsets, ref.offsets) and torch.equal(omap.mask, ref.mask)
    torch_fetch = OffsetFetch(omap)(tex.color)
    cv_fetch = OffsetFetch(omap, backend="opencv")(tex.color)
    torch.testing.assert_close(torch_fetch, fetch.fetch_offset(tex.color, ref))
    assert float((torch_fetch - cv_fetch).abs().max()) < 1e-4
    result = ro.render(tex, frame, cam)
    resampled = TexelSampler(result.coords)(tex.color)
    torch.testing.assert_close(torch.where(result.mask, resampled, 0), result.color)
    z = torch.tensor([[[[1.0, 5.0, 10.0]]]])
    torch.testing.assert_close(WindowDepth(1.0, 10.0)(z), depth_ops.window_depth(z, 1.0, 10.0))
    rgb = torch.tensor([0.5, 0.5, 1.0]).view(1, 3, 1, 1)
    assert NormalMapDecoder()(rgb).flatten().tolist() == [0.0, 0.0, 1.0]


def test_learnable_cubemap_gradcheck():
    g = torch.Generator().manual_seed(2)
    faces = torch.rand(1, 6, 1, 3, 3, generator=g, dtype=torch.float64)
    module = CubeMapSampler(faces, learnable=True)
    assert isinstance(module.faces, nn.Parameter)
    directions = torch.randn(1, 3, 2, 2, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda f: ro.ops.cubemap.sample_cubemap(f, directions), (module.faces,))
    with pytest.raises(ValueError, match=r"CubeMapSampler"):
        CubeMapSampler(torch.rand(1, 5, 3, 4, 4))


def _points(cam, n=20):
    """World points in front of the camera."""
    g = torch.Generator().manual_seed(3)
    local = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [1.0, 1.0, 2.0], dtype=torch.float64) + torch.tensor([-0.5, -0.5, 1.0],
                                                              dtype=torch.float64)
    R, t = cam.R[0], cam.t[0]
    return (local - t) @ R  # X = R^T (x_cam - t)


def _project(cam, X):
    x_cam = X @ cam.R[0].T + cam.t[0]
    uv = x_cam @ cam.K[0].T
    return uv[:, :2] / uv[:, 2:]


def test_camera_to_kornia_projects_like_reliefops():
    _, _, cam = _scene(dtype=torch.float64)
    cam = ro.Camera(cam.K[:1], cam.R[:1], cam.t[:1], cam.size)
    X = _points(cam)
    kcam = cam.to_kornia()
    assert isinstance(kcam, kornia.geometry.camera.PinholeCamera)
    kuv = kcam.project(X[None])[0]
    torch.testing.assert_close(kuv, _project(cam, X), atol=1e-9, rtol=0)
    back = ro.Camera.from_kornia(kcam)
    torch.testing.assert_close(back.R, cam.R)
    torch.testing.assert_close(back.t, cam.t)
    assert back.size == cam.size
    # A camera made by kornia renders like the same camera made by reliefops.
    tex, frame, _ = _scene(dtype=torch.float64)
    torch.testing.assert_close(ro.render(tex, frame, back).color, ro.render(tex, frame,
                                                                            cam).color)


def test_camera_to_opencv_projects_like_cv2():
    _, _, cam = _scene(dtype=torch.float64)
    cam = ro.Camera(cam.K[1:], cam.R[1:], cam.t[1:], cam.size)
    X = _points(cam)
    K, rvec, tvec = cam.to_opencv()
    uv, _ = cv2.projectPoints(X.numpy(), rvec[0], tvec[0], K[0], None)
    np.testing.assert_allclose(uv[:, 0], _project(cam, X).numpy(), atol=1e-9)
    back = ro.Camera.from_opencv(K[0], rvec[0], tvec[0], cam.size)
    torch.testing.assert_close(back.R, cam.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(back.t, cam.t)


def test_opencv_arrays_through_a_renderer():
    tex, frame, cam = _scene()
    bgr = (to_numpy_image(tex.color, np.uint8, bgr=True))  # an OpenCV-style texture
    assert bgr.shape == (24, 24, 3) and bgr.dtype == np.uint8
    color = from_numpy_image(bgr, bgr=True)
    assert float((color - tex.color).abs().max()) <= 0.5 / 255 + 1e-7
    views = ReliefView(tex.displacement, frame, cam)(color)
    images = to_numpy_image(views, np.uint8, bgr=True)
    assert images.shape == (2, 32, 32, 3)
    gray = cv2.cvtColor(images[0], cv2.COLOR_BGR2GRAY)  # real OpenCV consumes it
    assert gray.shape == (32, 32)
