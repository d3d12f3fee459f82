"""The compiled view set-up (:func:`reliefops.engines.projection_cpu.relief_view`, called
through :func:`reliefops.ops.projection.compiled_projection`) against the reference it
restates, :func:`reliefops.ops.projection.relief_projection`, evaluated on float64 torch
tensors (the torch engines' own call).

Drawn at random: frames of either handedness (``(a x b) . f`` of either sign), cameras on
either side and in the base plane, either ``side`` and ``cull``, a ``cull`` per view, inputs
of batch 1 (the frame's or the camera's) broadcast against others of batch ``B``, and K
with skew.  Every value agrees to a few ulps of its scale; the decisions (``in_front``,
``front``) and the near plane exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from reliefops.engines import projection_cpu
from reliefops.engines._numba import AVAILABLE
from reliefops.ops.projection import compiled_projection as relief_view
from reliefops.ops.projection import relief_projection

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")

_SETTINGS = settings(deadline=None, max_examples=60,
                     suppress_health_check=[HealthCheck.too_slow])


def _rotation(rng, count):
    q, _ = np.linalg.qr(rng.normal(size=(count, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def _scene(seed, batch, broadcast):
    """Frames and cameras of ``batch`` views; ``broadcast`` (2 bools): whether the frame
    (origin, u_axis, v_axis, height) and the camera (K, R, t) have batch 1."""
    rng = np.random.default_rng(seed)

    def count(k):
        return 1 if broadcast[0 if k < 4 else 1] else batch

    origin = rng.normal(size=(count(0), 3))
    u_axis = rng.normal(size=(count(1), 3)) * rng.uniform(0.2, 3.0)
    v_axis = rng.normal(size=(count(2), 3)) * rng.uniform(0.2, 3.0)
    height = rng.normal(size=(count(3), 3)) * rng.uniform(0.05, 1.0)
    fx = rng.uniform(20, 400, size=(count(4), 1))
    K = np.zeros((count(4), 3, 3))
    K[:, 0, 0], K[:, 1, 1] = fx[:, 0], fx[:, 0] * rng.uniform(0.8, 1.2)
    K[:, 0, 1] = rng.normal(scale=0.5, size=count(4))  # skew
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = rng.uniform(10, 200), rng.uniform(10, 200), 1.0
    R = _rotation(rng, count(5))
    t = rng.normal(size=(count(6), 3)) * 2.0
    return origin, u_axis, v_axis, height, K, R, t


def _reference(arrays, size, side, cull, batch):
    tensors = [torch.from_numpy(x) for x in arrays]
    cull = torch.from_numpy(np.asarray(cull, dtype=np.float64)) if np.ndim(cull) else cull
    view = relief_projection(*tensors, size, side, cull, batch=batch)
    return {"coeffs": view.coeffs.numpy(), "height": view.height.numpy(),
            "in_front": view.in_front.numpy(), "front": view.front.numpy(),
            "near": view.near, "depth_rate": view.depth_rate.numpy()}


def _assert_agrees(got, want):
    for name in ("coeffs", "height", "depth_rate"):
        value, expected = getattr(got, name), np.broadcast_to(want[name], getattr(got,
                                                                              name).shape)
        scale = max(np.abs(expected).max(), 1e-300)
        np.testing.assert_allclose(value, expected, rtol=0, atol=1e-13 * scale, err_msg=name)
    assert np.array_equal(got.in_front, np.broadcast_to(want["in_front"], got.in_front.shape))
    assert np.array_equal(got.front, np.broadcast_to(want["front"], got.front.shape))
    assert got.near == pytest.approx(want["near"], rel=1e-15)


@_SETTINGS
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 4),
       broadcast=st.lists(st.booleans(), min_size=2, max_size=2),
       side=st.sampled_from([1, -1]), cull=st.sampled_from([1.0, -1.0]),
       size=st.tuples(st.integers(1, 300), st.integers(1, 300)))
def test_relief_view_matches_the_reference(seed, batch, broadcast, side, cull, size):
    arrays = _scene(seed, batch, broadcast)
    got = relief_view(*arrays, size, side, cull, batch=batch)
    _assert_agrees(got, _reference(arrays, size, side, cull, batch))
    assert got.coeffs.shape == (batch, 4, 3) and got.depth_rate.shape == (batch, 3)
    assert got.in_front.dtype == np.bool_


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("mirrored", [False, True])
def test_both_handednesses_and_sides_decide_as_the_reference(side, mirrored):
    """A camera above and below each frame, the frame as given and mirrored (u_axis
    negated: ``(a x b) . f`` changes sign): the same height, side and front sign."""
    origin = np.zeros((1, 3))
    u_axis = np.array([[-1.0 if mirrored else 1.0, 0.0, 0.0]])
    v_axis, height = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, 0.3]])
    K = np.array([[[100.0, 0.0, 64.0], [0.0, 100.0, 64.0], [0.0, 0.0, 1.0]]])
    # looking down from z = 2 and up from z = -2 (x_cam = R (X - C))
    down = np.diag([1.0, -1.0, -1.0])
    R = np.stack([down, np.eye(3)])
    centers = np.array([[0.5, 0.5, 2.0], [0.5, 0.5, -2.0]])
    t = -(R @ centers[..., None])[..., 0]
    arrays = (origin, u_axis, v_axis, height, K, R, t)
    got = relief_view(*arrays, (16, 16), side, 1.0)
    want = _reference(arrays, (16, 16), side, 1.0, None)
    _assert_agrees(got, want)
    assert list(got.in_front) == ([True, False] if side > 0 else [False, True])


def test_a_camera_in_the_base_plane_sees_nothing():
    """A camera in the plane (its height rounds to ~1e-17, either sign) is on neither side."""
    origin, u_axis = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    v_axis, height = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    K, R = np.eye(3)[None], np.eye(3)[None]
    t = np.array([[0.1, 0.2, 0.0]])
    for side in (1, -1):
        view = relief_view(origin, u_axis, v_axis, height, K, R, t, (8, 8), side)
        assert not view.in_front[0] and view.front[0] == 0.0


def test_a_cull_per_view_and_a_larger_call_batch():
    """``cull`` as one value per view (the objects' faces), and ``batch`` above every
    input's (one frame and camera for a batch of textures)."""
    arrays = _scene(3, 3, [False] * 2)
    cull = np.array([1.0, -1.0, 1.0])
    _assert_agrees(relief_view(*arrays, (20, 30), 1, cull),
                   _reference(arrays, (20, 30), 1, cull, None))
    one = _scene(4, 1, [True] * 2)
    wide = relief_view(*one, (20, 30), 1, 1.0, batch=5)
    assert wide.coeffs.shape == (5, 4, 3)
    _assert_agrees(wide, _reference(one, (20, 30), 1, 1.0, 5))


def test_float32_inputs_are_read_as_float64():
    """The engines hand the frame and camera in the texture's dtype: float32 values give
    the reference's float64 result on those same values."""
    arrays32 = [x.astype(np.float32) for x in _scene(5, 2, [False] * 2)]
    got = relief_view(*arrays32, (10, 10), 1, 1.0)
    _assert_agrees(got, _reference([x.astype(np.float64) for x in arrays32], (10, 10), 1,
                                   1.0, None))


def test_an_empty_batch():
    """No views, and a frame of batch 1 against a camera of batch 0 (broadcast to 0, as the
    reference broadcasts)."""
    arrays = [x[:0] for x in _scene(6, 2, [False] * 2)]
    view = relief_view(*arrays, (10, 10), 1, 1.0)
    assert view.coeffs.shape == (0, 4, 3) and view.near == 0.0
    one_frame = [x[:1] for x in _scene(6, 2, [False] * 2)[:4]]
    mixed = [*one_frame, *arrays[4:]]  # the frame of batch 1, the camera of batch 0
    view = relief_view(*mixed, (10, 10), 1, 1.0)
    want = _reference(mixed, (10, 10), 1, 1.0, None)
    assert view.coeffs.shape == want["coeffs"].shape == (0, 4, 3)
    assert view.near == want["near"]


def test_a_cull_per_view_must_match_the_views():
    arrays = _scene(7, 2, [False] * 2)
    with pytest.raises(ValueError, match=r"relief_view: `cull` must be one value or one per "
                                         r"view \(2\), but got 3 values"):
        relief_view(*arrays, (10, 10), 1, np.ones(3))


def test_the_thresholds_are_the_callers():
    """The kernel decides with the thresholds it is handed (the reference's, passed by
    compiled_projection): a camera 1e-6 above the plane is in front at 1e-9, not at 1e-5."""
    origin, u_axis = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    v_axis, height = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    K, R, t = np.eye(3)[None], np.eye(3)[None], np.array([[0.0, 0.0, -1e-6]])
    for threshold, seen in ((1e-9, True), (1e-5, False)):
        _, h, in_front, _, near, _ = projection_cpu.relief_view(
            origin, u_axis, v_axis, height, K, R, t, (8, 8), 1, 1.0, None, threshold, 0.5)
        assert h[0] == pytest.approx(1e-6) and bool(in_front[0]) is seen and near == 0.5
