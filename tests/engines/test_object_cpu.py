"""The compiled camera-to-box transform of :func:`reliefops.objects.render_object`
(:func:`reliefops.engines.object_cpu.camera_in_box`) against the NumPy float64 formulas it
replaced: random cameras and boxes, each batch 1 (broadcast) or ``B``, float32 and float64
inputs; and the faces in front it decides, against the boxes' own rule (a camera outside
the face's plane)."""

from __future__ import annotations

import numpy as np
import pytest

from reliefops.engines import object_cpu
from reliefops.engines._numba import AVAILABLE

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")


def _rotations(rng, count):
    q, _ = np.linalg.qr(rng.normal(size=(count, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_camera_in_box_matches_the_numpy_formulas(seed, dtype):
    rng = np.random.default_rng(seed)
    batch = 4
    cams, boxes = (1, batch) if seed % 2 else (batch, 1)
    R = _rotations(rng, cams).astype(dtype)
    t = (rng.normal(size=(cams, 3)) * 3).astype(dtype)
    center = rng.normal(size=(boxes, 3)).astype(dtype)
    rotation = _rotations(rng, boxes).astype(dtype)
    half = rng.uniform(0.2, 2.0, size=(boxes, 3)).astype(dtype)
    eyes, local, heights = object_cpu.camera_in_box(R, t, center, rotation, half, batch)
    R64, t64, c64, rot64, half64 = (x.astype(np.float64) for x in (R, t, center, rotation, half))
    want_eyes = -(np.swapaxes(R64, -1, -2) @ t64[..., None])[..., 0]
    want_local = np.broadcast_to(
        (np.swapaxes(rot64, -1, -2) @ (want_eyes - c64)[..., None])[..., 0], (batch, 3))
    axis = [k // 2 for k in range(6)]
    sign = np.array([1 - 2 * (k % 2) for k in range(6)], dtype=np.float64)
    want_heights = (half64[:, axis] - sign * want_local[:, axis]) / (2 * half64[:, axis])
    assert eyes.shape == (cams, 3) and local.shape == (batch, 3) and heights.shape == (batch, 6)
    for got, want in ((eyes, want_eyes), (local, want_local), (heights, want_heights)):
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(np.abs(want).max(), 1))
    # in front of face k exactly when the camera is beyond its plane: sign * local > half
    beyond = sign * want_local[:, axis] > half64[:, axis]
    assert np.array_equal(heights < 0, beyond)


def test_an_empty_batch():
    eyes, local, heights = object_cpu.camera_in_box(
        np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((1, 3)), np.eye(3)[None],
        np.ones((1, 3)), 0)
    assert eyes.shape == (0, 3) and local.shape == (0, 3) and heights.shape == (0, 6)
