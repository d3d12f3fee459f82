"""Self-tests of the ray-marcher (tests/groundtruth.py) against analytic cases.

The ray-marcher is the truth every render method is measured against, so it is itself
checked against closed forms: plane intersections for flat and constant relief, the three
planes of a single bilinear step seen from both sides, a viewer behind the plane, masks and
batch broadcasting.
"""

from __future__ import annotations

import math

import pytest
import torch

from reliefops.types import Camera, ReliefFrame, ReliefTexture
from tests.groundtruth import bilinear_height, raymarch


@pytest.fixture(autouse=True)
def _float64_default():
    """This module's analytic cases are float64; scoped per test so the default dtype never
    leaks into other modules (pytest imports every module before it runs any test)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def rotation(axis, angle):
    """Rodrigues rotation matrix (3, 3) about ``axis`` by ``angle`` radians."""
    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    x, y, z = axis.tolist()
    skew = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return torch.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def tilted_frame(height_scale=0.3):
    """A 2 x 1.5 quad rotated off every world axis; relief rises along ``height``."""
    return ReliefFrame.from_quad([0.3, -0.2, 0.1], (2.0, 1.5), height_scale=height_scale,
                                 rotation=rotation([0.3, 1.0, 0.4], 0.7))


def camera_towards(frame, offset_uv, elevation_deg, distance, size=(24, 32), focal=30.0):
    """A camera looking at the quad centre from above its front side.

    ``offset_uv`` is the horizontal viewing direction in the quad's (u, v) axes.
    """
    center = frame.origin[0] + 0.5 * frame.u_axis[0] + 0.5 * frame.v_axis[0]
    u_dir = frame.u_axis[0] / frame.u_axis[0].norm()
    v_dir = frame.v_axis[0] / frame.v_axis[0].norm()
    horizontal = offset_uv[0] * u_dir + offset_uv[1] * v_dir
    horizontal = horizontal / horizontal.norm()
    el = math.radians(elevation_deg)
    eye = center + distance * (math.cos(el) * horizontal + math.sin(el) * frame.normal[0])
    h, w = size
    K = torch.tensor([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])
    return Camera.look_at(eye, center, frame.normal[0], K, size=size)


def pixel_rays(cam):
    """World ray directions (h*w, 3) with unit camera z, and the centre (3,)."""
    h, w = cam.size
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                            torch.arange(w, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)
    dirs = pix @ torch.linalg.inv(cam.K[0]).T @ cam.R[0]
    return dirs, cam.center[0]


def plane_hits(frame, tex_size, cam, level, u_range=None):
    """Analytic intersection of every pixel ray with the plane d = ``level`` of the frame.

    Returns (s (P,), u (P,), v (P,)) with s = +inf where the ray misses the quad part of the
    plane, or where the (u) coordinate falls outside ``u_range``.
    """
    H, W = tex_size
    a, b, f = frame.u_axis[0] / W, frame.v_axis[0] / H, frame.height[0]
    M = torch.stack([a, b, f], -1)
    dirs, center = pixel_rays(cam)
    eye = torch.linalg.solve(M, center - frame.origin[0])
    delta = torch.linalg.solve(M, dirs.T).T
    s = (level - eye[2]) / delta[:, 2]
    u = eye[0] + s * delta[:, 0]
    v = eye[1] + s * delta[:, 1]
    lo, hi = u_range if u_range is not None else (0.0, W)
    ok = (s > 0) & (u >= lo) & (u <= hi) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
    return torch.where(ok, s, math.inf), u, v


def linear_color(H, W):
    """Colour channels that are affine in (u, v): bilinear reproduces them exactly in the
    interior [0.5, W - 0.5] x [0.5, H - 0.5]."""
    ii, jj = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    return torch.stack([jj / W, ii / H, 0.25 + 0.5 * jj / W - 0.25 * ii / H])[None]


@pytest.mark.parametrize("level", [0.0, 0.37, 1.0])
def test_constant_relief_is_the_plane_at_its_level(level):
    H, W = 12, 16
    frame = tilted_frame()
    cam = camera_towards(frame, (0.6, -0.8), 50.0, 4.0)
    tex = ReliefTexture(linear_color(H, W), torch.full((1, 1, H, W), level))
    truth = raymarch(tex, frame, cam)
    s, u, v = plane_hits(frame, (H, W), cam, level)
    hit = torch.isfinite(s)
    assert 100 < int(hit.sum()) < hit.numel()  # the quad covers part of the view
    assert torch.equal(truth.mask.reshape(-1), hit)
    # Camera depth: the ray parameter with unit camera z is exactly camera z.
    torch.testing.assert_close(truth.depth.reshape(-1)[hit], s[hit], rtol=1e-10, atol=0)
    assert torch.isinf(truth.depth.reshape(-1)[~hit]).all()
    coords = truth.coords.reshape(2, -1)
    torch.testing.assert_close(coords[0, hit], u[hit], rtol=0, atol=1e-8)
    torch.testing.assert_close(coords[1, hit], v[hit], rtol=0, atol=1e-8)
    assert torch.isnan(coords[:, ~hit]).all()
    # World position on the plane, its normal the frame's front normal.
    expected = (frame.origin[0] + u[hit, None] / W * frame.u_axis[0]
                + v[hit, None] / H * frame.v_axis[0] + level * frame.height[0])
    torch.testing.assert_close(truth.position.reshape(3, -1)[:, hit].T, expected,
                               rtol=0, atol=1e-9)
    normals = truth.normal.reshape(3, -1)
    torch.testing.assert_close(normals[:, hit].T, frame.normal.expand(int(hit.sum()), 3),
                               rtol=0, atol=1e-12)
    assert (normals[:, ~hit] == 0).all()
    # Colour: affine in (u, v) away from the clamped half-texel border.
    interior = hit & (u > 0.5) & (u < W - 0.5) & (v > 0.5) & (v < H - 0.5)
    color = truth.color.reshape(3, -1)[:, interior]
    uu, vv = u[interior], v[interior]
    expected_color = torch.stack([uu / W, vv / H, 0.25 + 0.5 * uu / W - 0.25 * vv / H])
    torch.testing.assert_close(color, expected_color, rtol=0, atol=1e-9)
    assert (truth.color.reshape(3, -1)[:, ~hit] == 0).all()
    if level == 0.0:
        assert not truth.below.any()  # only a raised plateau can be entered from its side


@pytest.mark.parametrize("side", ["low", "high"])
def test_single_tall_step_seen_obliquely(side):
    """Columns j >= W/2 are at d = 1, the rest at 0: the bilinear surface is the plane d = 0
    for u <= W/2 - 0.5, the ramp d = u - (W/2 - 0.5) up to u = W/2 + 0.5, then d = 1.  The
    first hit is the nearest of the three plane pieces' intersections."""
    H, W = 10, 16
    frame = tilted_frame(height_scale=0.25)
    disp = torch.zeros(1, 1, H, W)
    disp[..., W // 2:] = 1.0
    tex = ReliefTexture(linear_color(H, W), disp)
    direction = (1.0, 0.2) if side == "low" else (-1.0, 0.2)  # walk towards +u / -u
    # The camera sits on the far side of the view direction, looking across the step.
    cam = camera_towards(frame, (-direction[0], -direction[1]), 25.0, 3.5, size=(40, 48),
                         focal=45.0)
    truth = raymarch(tex, frame, cam)

    edge = W / 2 - 0.5
    s_low, *_ = plane_hits(frame, (H, W), cam, 0.0, (0.0, edge))
    s_high, *_ = plane_hits(frame, (H, W), cam, 1.0, (edge + 1.0, W))
    # The ramp d = u - edge, i.e. the plane (u - edge) - d = 0 in frame coordinates.
    a, b, f = frame.u_axis[0] / W, frame.v_axis[0] / H, frame.height[0]
    M = torch.stack([a, b, f], -1)
    dirs, center = pixel_rays(cam)
    eye = torch.linalg.solve(M, center - frame.origin[0])
    delta = torch.linalg.solve(M, dirs.T).T
    s_ramp = -(eye[0] - edge - eye[2]) / (delta[:, 0] - delta[:, 2])
    u_ramp = eye[0] + s_ramp * delta[:, 0]
    v_ramp = eye[1] + s_ramp * delta[:, 1]
    ok = (s_ramp > 0) & (u_ramp >= edge) & (u_ramp <= edge + 1) & (v_ramp >= 0) & (v_ramp <= H)
    s_ramp = torch.where(ok, s_ramp, math.inf)
    s_true = torch.minimum(torch.minimum(s_low, s_high), s_ramp)
    hit = torch.isfinite(s_true)
    ramp_hits = int((hit & (s_true == s_ramp)).sum())
    low_hits = int((hit & (s_true == s_low)).sum())
    high_hits = int((hit & (s_true == s_high)).sum())
    assert low_hits > 20 and high_hits > 20
    if side == "low":
        assert ramp_hits > 20  # the wall faces the camera
    else:
        assert ramp_hits == 0  # the wall faces away (its crossings are from below)
        # The plateau hides the floor just beyond its edge: those rays reach the floor plane
        # later, and must not be drawn there.
        hidden = torch.isfinite(s_low) & (s_high < s_low)
        assert int(hidden.sum()) > 0

    assert torch.equal(truth.mask.reshape(-1), hit)
    torch.testing.assert_close(truth.depth.reshape(-1)[hit], s_true[hit], rtol=1e-9, atol=0)
    # On the ramp the normal is (a + f) x b turned to the front side.
    n_ramp = torch.linalg.cross(a + f, b)
    n_ramp = n_ramp / n_ramp.norm() * torch.sign(n_ramp @ f)
    on_ramp = hit & (s_true == s_ramp)
    on_ramp &= (truth.coords[0, 0].reshape(-1) > edge + 1e-6)
    on_ramp &= (truth.coords[0, 0].reshape(-1) < edge + 1 - 1e-6)
    torch.testing.assert_close(truth.normal.reshape(3, -1)[:, on_ramp].T,
                               n_ramp.expand(int(on_ramp.sum()), 3), rtol=0, atol=1e-12)
    torch.testing.assert_close(truth.displacement.reshape(-1)[on_ramp],
                               truth.coords[0, 0].reshape(-1)[on_ramp] - edge, rtol=0, atol=1e-9)


def test_viewer_behind_the_plane_sees_nothing():
    H, W = 8, 8
    frame = tilted_frame()
    front = camera_towards(frame, (0.3, 0.4), 60.0, 3.0)
    # Mirror the camera through the base plane: same view of the quad, from behind.
    center = frame.origin[0] + 0.5 * frame.u_axis[0] + 0.5 * frame.v_axis[0]
    n = frame.normal[0]
    eye = front.center[0] - 2 * ((front.center[0] - center) @ n) * n
    cam = Camera.look_at(eye, center, n, front.K, size=front.size)
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.rand(1, 1, H, W))
    truth = raymarch(tex, frame, cam)
    assert not truth.mask.any()
    assert torch.isinf(truth.depth).all() and (truth.depth > 0).all()
    assert (truth.color == 0).all() and not torch.isnan(truth.color).any()
    assert torch.isnan(truth.coords).all()
    # The same texture from the front is seen (the test is not vacuous).
    assert raymarch(tex, frame, front).mask.sum() > 50


def test_plateau_at_the_near_edge_is_entered_from_below():
    """A full-height plateau seen obliquely: rays passing beside its near edge enter the
    volume through the missing side wall; they are flagged `below` and never hit."""
    H, W = 8, 8
    frame = tilted_frame(height_scale=0.5)
    cam = camera_towards(frame, (1.0, 0.0), 20.0, 4.0, size=(32, 32), focal=40.0)
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.ones(1, 1, H, W))
    truth = raymarch(tex, frame, cam)
    s, *_ = plane_hits(frame, (H, W), cam, 1.0)
    assert torch.equal(truth.mask.reshape(-1), torch.isfinite(s))
    assert truth.below.any()
    assert not (truth.below & truth.mask).any()  # top hits come from above


def test_bilinear_height_matches_grid_sample_and_its_derivative():
    torch.manual_seed(0)
    disp = torch.rand(2, 5, 7)
    u = torch.rand(2, 50) * 9 - 1  # includes the clamped border and outside
    v = torch.rand(2, 50) * 7 - 1
    rows = torch.arange(2)
    value, d_du, d_dv = bilinear_height(disp, rows, u, v, derivatives=True)
    grid = torch.stack([2 * u / 7 - 1, 2 * v / 5 - 1], -1)[:, None]
    ref = torch.nn.functional.grid_sample(disp[:, None], grid, align_corners=False,
                                          padding_mode="border")[:, 0, 0]
    torch.testing.assert_close(value, ref, rtol=0, atol=1e-12)
    eps = 1e-6
    num_du = (bilinear_height(disp, rows, u + eps, v) - bilinear_height(disp, rows, u - eps, v))
    num_dv = (bilinear_height(disp, rows, u, v + eps) - bilinear_height(disp, rows, u, v - eps))
    # Away from the kinks at texel centres, central differences are exact for a bilinear.
    smooth = ((u - 0.5 - (u - 0.5).round()).abs() > 1e-4) & \
             ((v - 0.5 - (v - 0.5).round()).abs() > 1e-4)
    torch.testing.assert_close(d_du[smooth], (num_du / (2 * eps))[smooth], rtol=0, atol=1e-6)
    torch.testing.assert_close(d_dv[smooth], (num_dv / (2 * eps))[smooth], rtol=0, atol=1e-6)


def test_crossing_is_on_the_surface_and_first():
    """On a random rough surface every hit lies on the surface, and no sample of the ray
    before it (checked every ~1/100 texel) is below the surface, unless the ray is flagged
    `below` (it entered the volume through the missing side wall)."""
    torch.manual_seed(1)
    H, W = 10, 12
    frame = tilted_frame(height_scale=0.4)
    cam = camera_towards(frame, (0.5, 1.0), 35.0, 3.0, size=(20, 24))
    disp = torch.rand(1, 1, H, W)
    tex = ReliefTexture(torch.rand(1, 3, H, W), disp)
    truth = raymarch(tex, frame, cam)
    hit = truth.mask.reshape(-1)
    assert int(hit.sum()) > 100
    u, v = truth.coords.reshape(2, -1)[:, hit]
    surface = bilinear_height(disp[:, 0], torch.zeros(1, dtype=torch.long), u[None], v[None])[0]
    torch.testing.assert_close(truth.displacement.reshape(-1)[hit], surface, rtol=0, atol=1e-9)
    # The world position is at d = D(u, v) in frame coordinates.
    M = torch.stack([frame.u_axis[0] / W, frame.v_axis[0] / H, frame.height[0]], -1)
    uvd = torch.linalg.solve(M, (truth.position.reshape(3, -1)[:, hit].T - frame.origin[0]).T)
    torch.testing.assert_close(uvd[2], surface, rtol=0, atol=1e-9)
    # Dense re-check of "first": fine samples before the hit are all above the surface.
    dirs, center = pixel_rays(cam)
    eye = torch.linalg.solve(M, center - frame.origin[0])
    delta = torch.linalg.solve(M, dirs[hit].T).T
    depth = truth.depth.reshape(-1)[hit]
    frac = torch.linspace(0.0, 1.0, 2000)[None]
    s = depth[:, None] * frac * (1 - 1e-6)
    pu, pv, pd = (eye[k] + s * delta[:, k:k + 1] for k in range(3))
    inside = (pu >= 0) & (pu <= W) & (pv >= 0) & (pv <= H)
    g = pd - bilinear_height(disp[:, 0], torch.zeros(pu.shape[0], dtype=torch.long), pu, pv)
    went_below = ((g < -1e-9) & inside).any(dim=1)
    assert torch.equal(went_below, truth.below.reshape(-1)[hit])
    assert 0 < int(went_below.sum()) < int(hit.sum()) // 4


def test_mask_removes_the_surface_over_empty_texels():
    H, W = 8, 8
    frame = tilted_frame()
    cam = camera_towards(frame, (0.0, 1.0), 80.0, 3.0)
    mask = torch.ones(1, 1, H, W, dtype=torch.bool)
    mask[..., :, : W // 2] = False
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.zeros(1, 1, H, W), mask=mask)
    truth = raymarch(tex, frame, cam)
    full = raymarch(ReliefTexture(tex.color, tex.displacement), frame, cam)
    u = full.coords[:, 0:1]
    assert truth.mask.any()
    assert torch.equal(truth.mask, full.mask & (u >= W // 2))


def test_batch_broadcasts_one_texture_over_cameras():
    torch.manual_seed(2)
    H, W = 8, 10
    frame = tilted_frame()
    cams = [camera_towards(frame, (1.0, 0.3), 40.0, 3.0),
            camera_towards(frame, (-0.2, 1.0), 65.0, 2.5)]
    both = Camera(torch.cat([c.K for c in cams]), torch.cat([c.R for c in cams]),
                  torch.cat([c.t for c in cams]), cams[0].size)
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.rand(1, 1, H, W))
    truth = raymarch(tex, frame, both)
    assert truth.mask.shape == (2, 1, *cams[0].size)
    for i, cam in enumerate(cams):
        single = raymarch(tex, frame, cam)
        assert torch.equal(truth.mask[i:i + 1], single.mask)
        torch.testing.assert_close(truth.depth[i:i + 1], single.depth, rtol=0, atol=0)
        torch.testing.assert_close(truth.color[i:i + 1], single.color, rtol=0, atol=0)


def test_back_side_sees_the_surface_from_below():
    """side="back": a viewer behind the base plane sees the constant surface d = c from
    below (normal away from `height`); from the front it sees nothing."""
    H, W, level = 8, 10, 0.6
    frame = tilted_frame()
    center = frame.origin[0] + 0.5 * frame.u_axis[0] + 0.5 * frame.v_axis[0]
    n = frame.normal[0]
    front = camera_towards(frame, (0.3, 0.4), 55.0, 3.0)
    eye = front.center[0] - 2 * ((front.center[0] - center) @ n) * n
    back = Camera.look_at(eye, center, n, front.K, size=front.size)
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.full((1, 1, H, W), level))
    truth = raymarch(tex, frame, back, side="back")
    s, _, _ = plane_hits(frame, (H, W), back, level)
    hit = torch.isfinite(s)
    assert int(hit.sum()) > 50
    assert torch.equal(truth.mask.reshape(-1), hit)
    torch.testing.assert_close(truth.depth.reshape(-1)[hit], s[hit], rtol=1e-10, atol=0)
    torch.testing.assert_close(truth.normal.reshape(3, -1)[:, hit].T,
                               -frame.normal.expand(int(hit.sum()), 3), rtol=0, atol=1e-12)
    assert not raymarch(tex, frame, front, side="back").mask.any()
    with pytest.raises(ValueError, match="side"):
        raymarch(tex, frame, front, side="up")


def _low_camera(frame, tex_size, azimuth_deg, elevation_deg, side):
    """A camera low over (or, for ``side="back"``, under) the quad, looking across it from
    ``azimuth_deg`` (in the quad's (u, v) axes), framing the whole quad."""
    az = math.radians(azimuth_deg)
    cam = camera_towards(frame, (math.cos(az), math.sin(az)), elevation_deg, 3.0,
                         size=(36, 48), focal=45.0)
    if side == "front":
        return cam
    center = frame.origin[0] + 0.5 * frame.u_axis[0] + 0.5 * frame.v_axis[0]
    n = frame.normal[0]
    eye = cam.center[0] - 2 * ((cam.center[0] - center) @ n) * n
    return Camera.look_at(eye, center, n, cam.K, size=cam.size)


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("swap_axes", [False, True])
def test_raised_plate_has_no_side_walls(side, swap_axes):
    """A constant d = 0.5 is a plate at half height: seen from low, from every diagonal, on
    either side and with either handedness (u_axis and v_axis swapped), the truth is exactly
    the plate (rays that enter the volume through a side below it hit nothing there)."""
    H, W, level = 9, 11, 0.5
    frame = tilted_frame(height_scale=0.6)
    if swap_axes:
        frame = ReliefFrame(frame.origin, frame.v_axis, frame.u_axis, frame.height)
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.full((1, 1, H, W), level))
    for azimuth in (35.0, 125.0, 215.0, 305.0):
        cam = _low_camera(frame, (H, W), azimuth, 14.0, side)
        truth = raymarch(tex, frame, cam, side=side)
        s, u, v = plane_hits(frame, (H, W), cam, level)
        # Rays through the plate's very edge are ties between hit and miss.
        to_edge = torch.stack([u, W - u, v, H - v]).amin(0).abs()
        decided = to_edge > 1e-6
        assert int(torch.isfinite(s).sum()) > 50
        assert bool(truth.below.any())  # rays did pass under the plate
        assert torch.equal(truth.mask.reshape(-1)[decided], torch.isfinite(s)[decided])


def test_no_walls_around_empty_texels():
    """A plate at d = 0.5 with a hole of empty texels: rays that pass under the hole's plate
    and come out under the valid texels beyond hit nothing; the truth is the plane hits over
    valid texels."""
    H, W, level = 10, 10, 0.5
    frame = tilted_frame(height_scale=0.6)
    mask = torch.ones(1, 1, H, W, dtype=torch.bool)
    mask[..., 3:7, 2:8] = False
    tex = ReliefTexture(torch.rand(1, 3, H, W), torch.full((1, 1, H, W), level), mask=mask)
    cam = _low_camera(frame, (H, W), 60.0, 25.0, "front")
    truth = raymarch(tex, frame, cam)
    s, u, v = plane_hits(frame, (H, W), cam, level)
    j, i = u.floor().clamp(0, W - 1).long(), v.floor().clamp(0, H - 1).long()
    expected = torch.isfinite(s) & mask.reshape(-1)[i * W + j]
    off_grid = ((u - u.round()).abs() > 1e-6) & ((v - v.round()).abs() > 1e-6)
    assert int((torch.isfinite(s) & ~expected).sum()) > 20  # the hole is in view
    assert bool(truth.below.any())
    assert torch.equal(truth.mask.reshape(-1)[off_grid], expected[off_grid])
