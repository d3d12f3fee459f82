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


def test_zmin_stack_priority_picks_the_best_candidate_and_the_lowest_index_on_ties():
    """Within the depth tolerance the highest priority wins, then the lowest index (the
    running comparison that replaced argmax must keep argmax's first-maximum rule)."""
    from reliefops.ops.depth import _first_argmax, zmin_stack

    torch.manual_seed(0)
    scores = torch.randint(0, 3, (2, 5, 4, 6)).double()
    assert torch.equal(_first_argmax(scores), scores.argmax(-1))
    # three renders of one pixel row: depths 1.0, 1.05, 3.0; priorities 0, 2, 9
    depth = torch.tensor([1.0, 1.05, 3.0]).reshape(1, 3, 1, 1, 1).expand(1, 3, 1, 1, 2)
    color = torch.arange(3.0).reshape(1, 3, 1, 1, 1).expand(1, 3, 3, 1, 2)
    mask = torch.ones(1, 3, 1, 1, 2, dtype=torch.bool)
    coords = torch.zeros(1, 3, 2, 1, 2)
    priority = torch.tensor([0.0, 2.0, 9.0]).reshape(1, 3, 1, 1, 1).expand(1, 3, 1, 1, 2)
    plain = zmin_stack(color, depth, mask, coords)
    assert bool((plain.color == 0).all())  # the nearest
    picked = zmin_stack(color, depth, mask, coords, priority=priority, tolerance=0.1)
    assert bool((picked.color == 1).all())  # best priority within 0.1 of the nearest
    tied = zmin_stack(color, depth, mask, coords, priority=torch.zeros_like(priority),
                      tolerance=0.1)
    assert bool((tied.color == 0).all())  # equal priority: the lowest index
