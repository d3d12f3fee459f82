"""Oliveira's serial two-pass pre-warp (``method="two_pass"``) on analytic cases.

Ground truths: a flat texture's offset map is the identity; a constant displacement ``d`` is
an exact scaling about the epipole by ``h / (h - d)`` (so the map's source at cell ``p`` is
``e + (p - e)(h - d) / h``, and linear interpolation reproduces it exactly); of two texels
that land on one cell the one nearer the epipole is nearer the viewer; and the ray-marcher of
:mod:`tests.groundtruth` for whole renders.
"""

from __future__ import annotations

import pytest
import torch

import reliefops as ro
from reliefops.ops import prewarp as P
from reliefops.ops._two_pass import two_pass_warp
from tests.scenes import check_against_truth_and_mesh


def axis_frame(size, dtype=torch.float64):
    """One world unit per texel: ``u`` along x, ``v`` along y, ``height`` along -z (8 units)."""
    height, width = size
    return ro.ReliefFrame(torch.zeros(3, dtype=dtype),
                          torch.tensor([float(width), 0, 0], dtype=dtype),
                          torch.tensor([0, float(height), 0], dtype=dtype),
                          torch.tensor([0, 0, -8.0], dtype=dtype))


def center_at(frame, size, ue, ve, h):
    """World camera centre at frame coordinates ``(u_e, v_e, h)``."""
    height, width = size
    return (frame.origin + ue / width * frame.u_axis + ve / height * frame.v_axis
            + h * frame.height)


def texture(displacement, mask=None):
    disp = displacement.to(torch.float64)
    color = torch.rand(disp.shape[0], 3, *disp.shape[-2:], dtype=torch.float64,
                       generator=torch.Generator().manual_seed(0))
    return ro.ReliefTexture(color, disp, mask=mask)


# Cameras for a constant displacement: epipole inside, far outside low left, far right.
EPIPOLE_VIEWS = pytest.mark.parametrize(
    "view", [(7.0, 5.0, 1.5), (-20.0, 30.0, 2.0), (40.0, -9.0, 0.9)],
    ids=["epipole_inside", "epipole_outside_low_left", "epipole_far_right"])


def constant_displacement_map(method, view, size=(12, 16), d=0.4):
    """The offset map of a constant displacement ``d`` seen from ``view = (u_e, v_e, h)`` and
    its analytic source: the exact scaling about the epipole by ``s = (h - d) / h``.
    Returns ``(om, expected source (2, H', W'), s)``."""
    ue, ve, h = view
    frame = axis_frame(size)
    om = P.offset_map(texture(torch.full((1, 1, *size), d, dtype=torch.float64)), frame,
                      center_at(frame, size, *view), method=method, margin="auto")
    s = (h - d) / h
    pos = om.positions()[0]
    return om, torch.stack([ue + (pos[0] - ue) * s, ve + (pos[1] - ve) * s]), s


def check_exact_source(om, expected, d=0.4):
    """Every covered cell holds the analytic source and the constant displacement."""
    m = om.mask[0, 0]
    torch.testing.assert_close(om.source()[0][:, m], expected[:, m], atol=1e-9, rtol=0)
    torch.testing.assert_close(om.displacement[0, 0][m],
                               torch.full_like(expected[0][m], d))


@EPIPOLE_VIEWS
def test_constant_displacement_is_an_exact_scaling_about_the_epipole(view):
    size = (12, 16)
    om, expected, s = constant_displacement_map("two_pass", view, size)
    m = om.mask[0, 0]
    # Every cell whose exact source lies inside the quad (half a cell in from its edge) is
    # covered, and nothing lands outside the scaled quad.
    inside = ((expected[0] > 0.5 * s) & (expected[0] < size[1] - 0.5 * s)
              & (expected[1] > 0.5 * s) & (expected[1] < size[0] - 0.5 * s))
    assert bool(m[inside].all())
    outside = ((expected[0] < -1e-6) | (expected[0] > size[1] + 1e-6)
               | (expected[1] < -1e-6) | (expected[1] > size[0] + 1e-6))
    assert not bool(m[outside].any())
    check_exact_source(om, expected)


def block_texture(size, rows, cols, top=0.6):
    disp = torch.zeros(1, 1, *size, dtype=torch.float64)
    disp[..., rows[0]:rows[1], cols[0]:cols[1]] = top
    return disp


def step_case(side, method):
    """A block of height 0.6 (4 texels wide) seen from the left or the right of a 10 x 32
    texture (mirror images of each other); returns the offset map and the analytic extent
    ``(lo, hi)`` of the pre-warped top, its rows and the block's source columns."""
    size, top = (10, 32), 0.6
    cols = (9, 13) if side == "left" else (19, 23)
    disp = block_texture(size, (0, 10), cols, top)
    ue = -30.0 if side == "left" else 62.0
    ve, h = 5.0, 4.0
    frame = axis_frame(size)
    om = P.offset_map(texture(disp), frame, center_at(frame, size, ue, ve, h), method=method,
                      margin="auto")
    s = (h - top) / h
    # The top's texel centres (cols[0] + 0.5 .. cols[1] - 0.5) scale about u_e by 1 / s.
    lo, hi = sorted([ue + (cols[0] + 0.5 - ue) / s, ue + (cols[1] - 0.5 - ue) / s])
    pos = om.positions()[0]
    rows = (pos[1] > ve + (1.0 - ve) / s) & (pos[1] < ve + (9.0 - ve) / s)
    return om, pos, rows, (lo, hi), cols, top


def check_step(side, method):
    om, pos, rows, (lo, hi), cols, top = step_case(side, method)
    on_top = rows & (pos[0] > lo + 0.5) & (pos[0] < hi - 0.5)
    seen = om.displacement[0, 0][on_top]
    assert seen.numel() >= 16
    torch.testing.assert_close(seen, torch.full_like(seen, top))
    # ...including cells that ground texels also reach: the top moved over the ground.
    ground_src = (pos[0] > cols[1]) if side == "left" else (pos[0] < cols[0])
    assert int((on_top & ground_src).sum()) >= 2 * 8
    # Beyond the top, away from the epipole, the ground is seen again.
    far = (pos[0] > hi + 1.5) if side == "left" else (pos[0] < lo - 1.5)
    far &= rows & (pos[0] > 0.5) & (pos[0] < 31.5) & (pos[1] > 0.5) & (pos[1] < 9.5)
    assert int(far.sum()) >= 8 * 4
    assert bool(om.mask[0, 0][far].all())
    assert float(om.displacement[0, 0][far].abs().max()) == 0.0


@pytest.mark.parametrize("side", ["left", "right"])
def test_step_the_texel_nearer_the_epipole_wins(side):
    """Where the block's top pre-warps over the ground (scaled away from the epipole), the
    top is seen, with the epipole on either side."""
    check_step(side, "two_pass")


def masked_hole_map(method):
    """The offset map of a 16 x 20 texture with empty texels ``[8, 14) x [6, 11)`` (u, v) and
    a bump away from the hole, so things move; returns ``(om, sources of covered cells)``."""
    size = (16, 20)
    disp = torch.zeros(1, 1, *size, dtype=torch.float64)
    disp[..., 2:6, 2:6] = 0.5
    mask = torch.ones(1, 1, *size, dtype=torch.bool)
    mask[..., 6:11, 8:14] = False
    frame = axis_frame(size)
    om = P.offset_map(texture(disp, mask), frame, center_at(frame, size, -10.0, 30.0, 1.8),
                      method=method, margin="auto")
    return om, om.source()[0][:, om.mask[0, 0]]


def test_empty_texels_are_never_drawn_nor_stretched_into():
    om, src = masked_hole_map("two_pass")
    # Interpolation only spans pairs of valid texel centres: nothing strictly between the
    # centres around the hole (7.5 .. 14.5 in u, 5.5 .. 11.5 in v) is ever fetched.
    inside = (src[0] > 7.5 + 1e-6) & (src[0] < 14.5 - 1e-6) & (src[1] > 5.5 + 1e-6) & (
        src[1] < 11.5 - 1e-6)
    assert not bool(inside.any())
    assert bool(om.mask.any())


def row_case(xs, sources, epipole_x, width):
    """A two-row vertex grid (rows at y = 0 and y = 1) whose vertex j lands at ``xs[j]`` and
    comes from ``sources[j]``: ray_param is what the pre-warp would give,
    ``(source - e) / (x - e)``.  Attribute 0 is the vertex index."""
    xs = torch.tensor(xs, dtype=torch.float64)
    src = torch.tensor(sources, dtype=torch.float64)
    n = xs.numel()
    pos = torch.stack([xs.expand(2, n), torch.arange(2.0, dtype=torch.float64)[:, None].expand(
        2, n)])[None]
    ray = ((src - epipole_x) / (xs - epipole_x)).expand(2, n)[None, None]
    ids = torch.arange(float(n), dtype=torch.float64).expand(2, n)[None, None]
    ok = torch.ones(1, 1, 2, n, dtype=torch.bool)
    epi = torch.tensor([[epipole_x, 0.5]], dtype=torch.float64)
    vals, mask = two_pass_warp(pos, ray, ok, ids, (2, width), epi)
    return vals[0, 0, 0], mask[0, 0, 0]


def test_linear_interpolation_between_neighbouring_texels():
    vals, mask = row_case([0.0, 1.0, 5.0, 6.0], [0.0, 1.0, 2.0, 3.0], 100.0, 8)
    assert mask.tolist() == [True] * 7 + [False]
    torch.testing.assert_close(vals[:7], torch.tensor([0.0, 1.0, 1.25, 1.5, 1.75, 2.0, 3.0],
                                                      dtype=torch.float64))


def test_a_fold_is_resolved_toward_the_epipole():
    """Vertex 2 jumps left over vertices 0-1 (a taller texel).  Traversing toward the
    epipole, the last write wins: with the epipole on the right the segments nearer the
    right (2-3) are written last; on the left, the segments nearer the left (0-1)."""
    xs, sources = [2.0, 3.0, 0.0, 4.0], [0.0, 1.0, 2.0, 3.0]
    vals, mask = row_case(xs, sources, 100.0, 6)
    # segment 2-3 spans cells 0..4 (value 2 + x / 4): it is nearest the epipole, it wins.
    torch.testing.assert_close(vals[:5], torch.tensor([2.0, 2.25, 2.5, 2.75, 3.0],
                                                      dtype=torch.float64))
    vals, mask = row_case(xs, sources, -100.0, 6)
    # now segment 0-1 (cells 2, 3) is nearest the epipole and wins there; 1-2 (cells 0..3)
    # beats 2-3 on cells 0, 1; cell 4 only 2-3 reaches.
    torch.testing.assert_close(vals[:5], torch.tensor([2.0, 5 / 3, 0.0, 1.0, 3.0],
                                                      dtype=torch.float64))
    assert mask[:5].all() and not mask[5]


def check_batch_and_float32(method: str) -> None:
    """``offset_map(method=...)`` on two textures and two cameras in one call equals the
    per-item calls exactly, and float32 agrees with float64 (masks on 99 % of the cells,
    offsets within 1e-3 texel on 99 % of the common ones)."""
    size = (12, 14)
    disp = torch.zeros(2, 1, *size, dtype=torch.float64)
    disp[0, :, 3:8, 4:9] = 0.7
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, size[0], dtype=torch.float64),
                            torch.linspace(-1, 1, size[1], dtype=torch.float64), indexing="ij")
    disp[1, 0] = 0.5 * torch.exp(-3 * (xx**2 + yy**2))
    tex = texture(disp)
    frame = axis_frame(size)
    centers = torch.cat([center_at(frame, size, -15.0, 4.0, 1.6),
                         center_at(frame, size, 20.0, 30.0, 2.5)])
    batched = P.offset_map(tex, frame, centers, method=method, margin=6)
    for b in range(2):
        single_tex = ro.ReliefTexture(tex.color[b:b + 1], tex.displacement[b:b + 1])
        single = P.offset_map(single_tex, frame, centers[b:b + 1], method=method, margin=6)
        assert torch.equal(batched.mask[b:b + 1], single.mask)
        assert torch.equal(batched.offsets[b:b + 1], single.offsets)
        assert torch.equal(batched.displacement[b:b + 1], single.displacement)
    tex32 = ro.ReliefTexture(tex.color.float(), tex.displacement.float())
    frame32 = ro.ReliefFrame(*(x.float() for x in (frame.origin, frame.u_axis, frame.v_axis,
                                                   frame.height)))
    om32 = P.offset_map(tex32, frame32, centers.float(), method=method, margin=6)
    assert om32.offsets.dtype == torch.float32 and batched.offsets.dtype == torch.float64
    both = om32.mask & batched.mask
    # float32 rounding can move a cell across a segment end; nearly all agree.
    assert float((om32.mask ^ batched.mask).float().mean()) < 0.01
    err = (om32.offsets.double() - batched.offsets).abs().amax(1, keepdim=True)[both]
    assert float(err.quantile(0.99)) < 1e-3


def test_batch_equals_looped_and_float32_matches_float64():
    check_batch_and_float32("two_pass")


def test_render_two_pass_against_the_ray_marcher_and_mesh():
    """A smooth scene (no tall features): two_pass is close to the truth and to the mesh."""
    # measured: 43.2 / 50.4 dB, IoU 0.991 / 0.992, median depth error 1e-4
    check_against_truth_and_mesh("two_pass", psnr_min=40.0, coords_median_max=0.02)


# -- the serial warp under a change of the texture's axes ---------------------------------
#
# Swapping u_axis and v_axis (the texture transposed) is the same world surface, but the
# serial warp then runs along the other axis first: its row pass resolves visibility within
# what were columns.  Reversing u (u_axis negated, origin moved to the other end, columns
# flipped) changes the frame's handedness without changing which axis goes first.


def _random_view(case: int):
    """A seeded random relief, frame and camera: smooth (bicubic from a 3 x 3 grid, values in
    [0.2, 0.7]) or sharp (blocks of any height) displacement of 8-24 texels, a frame rotated
    off the world axes in either handedness, seen from the front or the back at 15-75
    degrees of elevation from any azimuth.
    Returns ``(tex, frame, cam, side, smooth)``."""
    from tests.scenes import color_texture, orbit_camera, rotation

    gen = torch.Generator().manual_seed(7919 * case + 11)

    def rnd():
        return float(torch.rand((), generator=gen, dtype=torch.float64))

    height = 8 + int(rnd() * 17)
    width = min(24, max(8, int(height * (0.6 + 0.8 * rnd()))))
    smooth = case % 2 == 0
    if smooth:
        # gentle: at most about 0.5 of the relief's height over half the texture
        coarse = 0.2 + 0.5 * torch.rand(1, 1, 3, 3, generator=gen, dtype=torch.float64)
        disp = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bicubic",
                                               align_corners=True)
    else:
        disp = torch.full((1, 1, height, width), 0.1 + 0.3 * rnd(), dtype=torch.float64)
        for _ in range(3):
            bh, bw = 2 + int(rnd() * height // 2), 2 + int(rnd() * width // 2)
            i, j = int(rnd() * (height - bh + 1)), int(rnd() * (width - bw + 1))
            disp[..., i:i + bh, j:j + bw] = rnd()
    tex = ro.ReliefTexture(color_texture(height, width, seed=case), disp.clamp(0, 1))
    axis = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5]
    frame = ro.ReliefFrame.from_quad(torch.tensor([rnd(), rnd(), rnd()], dtype=torch.float64),
                                     (width / height, 1.0), height_scale=0.15 + 0.25 * rnd(),
                                     rotation=rotation(axis, 360 * rnd()))
    if case % 4 >= 2:
        frame, tex = _swap_axes(frame, tex)
    side = "back" if case % 8 >= 4 else "front"
    elevation = 15 + 60 * rnd()
    cam = orbit_camera(frame, tex.size, 360 * rnd(), elevation if side == "front" else
                       -elevation, 2.2 + rnd(), magnification=2.0)
    return tex, frame, cam, side, smooth


def _swap_axes(frame, tex):
    """The same world surface with ``u`` and ``v`` exchanged (texture transposed)."""
    return (ro.ReliefFrame(frame.origin, frame.v_axis, frame.u_axis, frame.height),
            ro.ReliefTexture(tex.color.transpose(-1, -2).contiguous(),
                             tex.displacement.transpose(-1, -2).contiguous()))


def _reverse_u(frame, tex):
    """The same world surface with ``u`` running the other way (texture columns flipped)."""
    return (ro.ReliefFrame(frame.origin + frame.u_axis, -frame.u_axis, frame.v_axis,
                           frame.height),
            ro.ReliefTexture(tex.color.flip(-1).contiguous(),
                             tex.displacement.flip(-1).contiguous()))


def test_reversing_u_draws_the_same_surface():
    """A reversal of u flips the frame's handedness and the row pass's direction, not the
    order of the passes: the serial warp must draw the same pixels with mirrored source
    coordinates (measured: identical masks, coordinates equal to 1e-9 texel), front and
    back, in either handedness.  A sign that depends on the handedness or on the traversal
    direction would break this."""
    for case in range(0, 8, 2):  # smooth; front, back; either handedness
        tex, frame, cam, side, _ = _random_view(case)
        out = ro.render(tex, frame, cam, method="two_pass", side=side)
        frame_r, tex_r = _reverse_u(frame, tex)
        rev = ro.render(tex_r, frame_r, cam, method="two_pass", side=side)
        assert int(out.mask.sum()) > 100
        assert torch.equal(out.mask, rev.mask), case
        width = tex.size[1]
        coords = out.coords[:, :, out.mask[0, 0]]
        mirrored = rev.coords[:, :, out.mask[0, 0]]
        torch.testing.assert_close(mirrored[:, 0], width - coords[:, 0], rtol=0, atol=1e-6)
        torch.testing.assert_close(mirrored[:, 1], coords[:, 1], rtol=0, atol=1e-6)


def test_planar_relief_does_not_depend_on_the_pass_order():
    """A planar (ramp) displacement has no occlusion: each 1-D pass is a monotonic warp and
    the order of the passes cannot matter beyond a cell at the silhouette (measured: IoU
    >= 0.994 between the two orders, front and back, epipole inside and outside)."""
    size = (12, 16)
    jj, ii = torch.meshgrid(torch.arange(size[1], dtype=torch.float64) + 0.5,
                            torch.arange(size[0], dtype=torch.float64) + 0.5, indexing="xy")
    from tests.scenes import color_texture, iou, orbit_camera

    views = [(30.0, 40.0, 2.4, "front"), (200.0, 70.0, 1.0, "front"),
             (120.0, 35.0, 2.4, "back"), (300.0, 60.0, 1.5, "back")]
    for k, (azimuth, elevation, distance, side) in enumerate(views):
        slope_u, slope_v = (0.4, -0.3) if k % 2 else (-0.2, 0.45)
        disp = (0.5 + slope_u * (jj / size[1] - 0.5) + slope_v * (ii / size[0] - 0.5))
        tex = ro.ReliefTexture(color_texture(*size, seed=k), disp[None, None])
        frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (4 / 3, 1.0),
                                         height_scale=0.3)
        cam = orbit_camera(frame, size, azimuth, elevation if side == "front" else -elevation,
                           distance, magnification=3.0)
        first = ro.render(tex, frame, cam, method="two_pass", side=side).mask
        frame_s, tex_s = _swap_axes(frame, tex)
        second = ro.render(tex_s, frame_s, cam, method="two_pass", side=side).mask
        assert float(iou(first, second)[0]) >= 0.99, (k, float(iou(first, second)[0]))


def test_pass_order_dependence_is_bounded():
    """The measured price of the serial warp's order, on a seeded random sweep (16 views;
    gentle smooth and sharp relief, both handednesses, front and back, 15-75 degrees): IoU
    between the masks drawn with rows first and with columns first (the u/v swap).  Measured
    on this sweep: median 0.9985, lower quartile 0.9975, worst 0.973 (sharp blocks; smooth
    relief: worst 0.9974).  The bounds leave room for rounding, not for an error that depends
    on which texture axis is which (an epipole, size or margin read along the wrong axis)."""
    from tests.scenes import iou

    smooth_ious, all_ious = [], []
    for case in range(16):
        tex, frame, cam, side, smooth = _random_view(case)
        first = ro.render(tex, frame, cam, method="two_pass", side=side).mask
        frame_s, tex_s = _swap_axes(frame, tex)
        second = ro.render(tex_s, frame_s, cam, method="two_pass", side=side).mask
        value = float(iou(first, second)[0])
        all_ious.append(value)
        if smooth:
            smooth_ious.append(value)
    all_ious = torch.tensor(all_ious)
    assert float(all_ious.median()) >= 0.995, all_ious
    assert float(all_ious.min()) >= 0.96, all_ious
    assert min(smooth_ious) >= 0.99, smooth_ious
