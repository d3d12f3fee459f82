"""The dataclasses: conventions checked against OpenCV and kornia objects, conversions,
broadcasting and dtype/device handling."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.ops.fetch import project_points
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)


def K_matrix(fx=50.0, fy=48.0, cx=15.5, cy=11.5, dtype=torch.float64):
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]], dtype=dtype)


def test_texture_properties_and_to():
    tex = ro.ReliefTexture(torch.rand(2, 5, 6, 7), torch.rand(1, 1, 6, 7),
                           mask=torch.ones(2, 1, 6, 7, dtype=torch.bool))
    assert tex.size == (6, 7) and tex.batch == 2 and tex.dtype == torch.float32
    as64 = tex.to(torch.float64)
    assert as64.color.dtype == as64.displacement.dtype == torch.float64
    assert as64.mask.dtype == torch.bool
    assert ro.ReliefTexture(torch.rand(0, 3, 4, 4), torch.rand(1, 1, 4, 4)).batch == 0


def test_frame_broadcasts_vectors_and_accepts_sequences():
    frame = ro.ReliefFrame([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [0.0, 0, -0.2])
    assert frame.origin.shape == (1, 3) and frame.origin.is_floating_point()
    frame = ro.ReliefFrame(torch.zeros(4, 3), torch.tensor([1.0, 0, 0]),
                           torch.tensor([0.0, 1, 0]), torch.tensor([0.0, 0, -0.2]))
    assert frame.batch == 4
    assert frame.expand(4).u_axis.shape == (4, 3)


def test_frame_normal_points_along_height():
    frame = ro.ReliefFrame(torch.zeros(3), torch.tensor([2.0, 0, 0]), torch.tensor([0.0, 3, 0]),
                           torch.tensor([0.1, 0.0, -0.5]))  # oblique height toward -z
    torch.testing.assert_close(frame.normal, torch.tensor([[0.0, 0.0, -1.0]]))


def test_from_quad_places_the_corners_and_the_relief():
    rot = torch.tensor(cv2.Rodrigues(np.array([0.2, 0.5, -0.3]))[0], dtype=torch.float64)
    center = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    frame = ro.ReliefFrame.from_quad(center, (2.0, 1.0), height_scale=0.3, rotation=rot)
    # X(u, v, d) with (u/W, v/H) = (0.5, 0.5) is the centre; corners are +-size/2 along the
    # rotated x and y; the relief rises along the rotated -z by height_scale.
    mid = frame.origin + 0.5 * frame.u_axis + 0.5 * frame.v_axis
    torch.testing.assert_close(mid[0], center)
    torch.testing.assert_close(frame.u_axis[0], rot @ torch.tensor([2.0, 0, 0],
                                                                   dtype=torch.float64))
    torch.testing.assert_close(frame.v_axis[0], rot @ torch.tensor([0.0, 1.0, 0],
                                                                   dtype=torch.float64))
    torch.testing.assert_close(frame.height[0], rot @ torch.tensor([0.0, 0, -0.3],
                                                                   dtype=torch.float64))


def test_camera_projection_matches_cv2_project_points():
    rvec = np.array([0.3, -0.4, 0.2])
    tvec = np.array([0.1, 0.2, 4.0])
    K = K_matrix()
    cam = ro.Camera.from_opencv(K, rvec, tvec, (24, 32))
    points = np.random.default_rng(0).normal(size=(50, 3))
    expect, _ = cv2.projectPoints(points, rvec, tvec, K.numpy(), None)
    pix, z = project_points(torch.from_numpy(points).T[None], cam)
    np.testing.assert_allclose(pix[0].T.numpy(), expect[:, 0], rtol=1e-10, atol=1e-9)
    R = cv2.Rodrigues(rvec)[0]
    np.testing.assert_allclose(z[0, 0].numpy(), (points @ R.T + tvec)[:, 2], rtol=1e-12)
    # Centre C = -R^T t projects nowhere (depth 0); forward is R's third row.
    torch.testing.assert_close(cam.center[0], torch.from_numpy(-R.T @ tvec))
    torch.testing.assert_close(cam.forward[0], torch.from_numpy(R[2]))


def test_opencv_round_trip_batched():
    rvecs = np.array([[0.1, 0.2, 0.3], [-0.5, 0.1, 0.0]])
    tvecs = np.array([[0.0, 0.0, 2.0], [1.0, -1.0, 3.0]])
    cam = ro.Camera.from_opencv(K_matrix(), rvecs, tvecs, (10, 12))
    assert cam.batch == 2
    K, r, t = cam.to_opencv()
    np.testing.assert_allclose(r, rvecs, atol=1e-12)
    np.testing.assert_allclose(t, tvecs, atol=1e-12)
    assert K.shape == (1, 3, 3)


def test_look_at_centres_the_target_and_keeps_up_up():
    K = K_matrix(cx=15.5, cy=11.5)
    eye = torch.tensor([1.0, 2.0, -3.0], dtype=torch.float64)
    target = torch.tensor([0.2, -0.1, 0.4], dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    cam = ro.Camera.look_at(eye, target, up, K, (24, 32))
    torch.testing.assert_close(cam.center[0], eye)
    pix, z = project_points(target.reshape(1, 3, 1), cam)
    torch.testing.assert_close(pix[0, :, 0], torch.tensor([15.5, 11.5], dtype=torch.float64))
    assert float(z) > 0
    # A point above the target (along `up`) appears higher in the image (smaller y).
    pix_up, _ = project_points((target + 0.1 * up).reshape(1, 3, 1), cam)
    assert float(pix_up[0, 1, 0]) < 11.5
    R = cam.R[0]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64))
    assert float(torch.linalg.det(R)) > 0


def test_kornia_round_trip_and_projection():
    from kornia.geometry.camera import PinholeCamera

    cam = ro.Camera.from_opencv(K_matrix(), np.array([0.2, 0.1, -0.3]), np.array([0.0, 0.5, 3.0]),
                                (24, 32))
    kcam = cam.to_kornia()
    assert isinstance(kcam, PinholeCamera)
    points = torch.randn(1, 7, 3, dtype=torch.float64)
    ours, _ = project_points(points.transpose(1, 2), cam)
    theirs = kcam.project(points)
    torch.testing.assert_close(ours.transpose(1, 2), theirs)
    back = ro.Camera.from_kornia(kcam)
    assert back.size == (24, 32)
    torch.testing.assert_close(back.R, cam.R)
    torch.testing.assert_close(back.t, cam.t)


def test_camera_broadcasts_a_shared_K_and_supports_empty_batches():
    R = torch.eye(3).expand(5, 3, 3)
    cam = ro.Camera(K_matrix(dtype=torch.float32), R, torch.zeros(5, 3), (4, 4))
    assert cam.batch == 5 and cam.expand(5).K.shape == (5, 3, 3)
    empty = ro.Camera(K_matrix(dtype=torch.float32), torch.eye(3).expand(0, 3, 3),
                      torch.zeros(0, 3), (4, 4))
    assert empty.batch == 0 and empty.center.shape == (0, 3)


def test_with_size_and_to():
    cam = ro.Camera(K_matrix(), torch.eye(3, dtype=torch.float64),
                    torch.zeros(3, dtype=torch.float64), (4, 5))
    assert cam.with_size((8, 9)).size == (8, 9)
    assert cam.to(torch.float32).K.dtype == torch.float32


def test_render_result_alpha():
    mask = torch.tensor([[[[True, False]]]])
    res = ro.RenderResult(torch.zeros(1, 3, 1, 2, dtype=torch.float64),
                          torch.full((1, 1, 1, 2), float("inf")), mask,
                          torch.full((1, 2, 1, 2), float("nan")))
    assert res.alpha.dtype == torch.float64
    assert res.alpha.flatten().tolist() == [1.0, 0.0]


@pytest.mark.parametrize("cls, args", [
    (ro.DirectionalLight, ([0.0, 0, -1], [1.0, 1, 1])),
    (ro.PointLight, ([0.0, 0, -1], [1.0, 1, 1])),
])
def test_lights_accept_sequences(cls, args):
    light = cls(*args)
    assert all(getattr(light, f).shape == (1, 3) for f in ("color",))
