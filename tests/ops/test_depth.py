"""Window / NDC depth against an explicit OpenGL projection matrix, and their inverses."""

from __future__ import annotations

import pytest
import torch

from reliefops._validation import ReliefTypeError, ReliefValueError
from reliefops.ops.depth import (
    camera_depth_from_ndc,
    camera_depth_from_window,
    ndc_depth,
    window_depth,
)


def gl_window_depth(z: torch.Tensor, near: float, far: float) -> torch.Tensor:
    """glFrustum's projection applied to the eye-space point (0, 0, -z, 1), then the
    perspective divide and glDepthRange(0, 1)."""
    proj = torch.zeros(4, 4, dtype=torch.float64)
    proj[0, 0] = proj[1, 1] = 1.0
    proj[2, 2] = -(far + near) / (far - near)
    proj[2, 3] = -2 * far * near / (far - near)
    proj[3, 2] = -1.0
    eye = torch.stack([torch.zeros_like(z), torch.zeros_like(z), -z, torch.ones_like(z)], -1)
    clip = eye @ proj.T
    return (clip[..., 2] / clip[..., 3] + 1) / 2


def test_window_depth_matches_the_opengl_projection():
    z = torch.linspace(0.1, 100.0, 1001, dtype=torch.float64)
    torch.testing.assert_close(window_depth(z, 0.1, 100.0), gl_window_depth(z, 0.1, 100.0))
    torch.testing.assert_close(ndc_depth(z, 0.1, 100.0), 2 * gl_window_depth(z, 0.1, 100.0) - 1)
    ends = window_depth(torch.tensor([0.1, 100.0], dtype=torch.float64), 0.1, 100.0)
    torch.testing.assert_close(ends, torch.tensor([0.0, 1.0], dtype=torch.float64))


def test_round_trip_and_empty_pixels():
    z = torch.rand(2, 1, 8, 8, dtype=torch.float64) * 9.0 + 0.5  # in [0.5, 9.5) within far
    z[0, 0, 0, 0] = float("inf")
    w = window_depth(z, 0.5, 10.0)
    assert float(w[0, 0, 0, 0]) == 1.0  # empty -> the cleared buffer
    back = camera_depth_from_window(w, 0.5, 10.0)
    assert bool(torch.isposinf(back[0, 0, 0, 0]))
    finite = torch.isfinite(z)
    torch.testing.assert_close(back[finite], z[finite], rtol=1e-12, atol=0)
    torch.testing.assert_close(camera_depth_from_ndc(ndc_depth(z, 0.5, 10.0), 0.5, 10.0)[finite],
                               z[finite], rtol=1e-12, atol=0)
    # far_is_empty=False keeps the far plane as geometry.
    at_far = camera_depth_from_window(torch.ones(1), 0.5, 10.0, far_is_empty=False)
    torch.testing.assert_close(at_far, torch.tensor([10.0]))
    # float32 in, float32 out; per-item planes broadcast over (B, 1, h, w).
    w32 = window_depth(z.float(), torch.tensor([0.5, 1.0]), torch.tensor([10.0, 20.0]))
    assert w32.dtype == torch.float32
    torch.testing.assert_close(w32[1], window_depth(z[1].float(), 1.0, 20.0))


def test_bad_planes_and_types():
    z = torch.ones(1, 1, 2, 2)
    with pytest.raises(ReliefValueError, match=r"window_depth: `near` must be finite and > 0"):
        window_depth(z, 0.0, 1.0)
    with pytest.raises(ReliefValueError, match=r"`far` must be greater than `near`"):
        window_depth(z, 2.0, 1.0)
    with pytest.raises(ReliefTypeError, match="float32 or float64"):
        camera_depth_from_window(torch.ones(2, dtype=torch.int32), 1.0, 2.0)
    with pytest.raises(ReliefTypeError, match="torch.Tensor"):
        window_depth([1.0], 1.0, 2.0)
    with pytest.raises(ReliefValueError, match=r"`near` must be a float, a 0-d tensor or a"):
        window_depth(z, torch.ones(2, 2), 3.0)
