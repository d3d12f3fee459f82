"""Pre-warp constants, pre-warped coordinates and offset maps against independent geometry.

Oracles are written here in plain NumPy float64 vector algebra (no reliefops helper): the
seed's cross-product formulas, the frame-coordinate solve, and the intersection of the ray
from the camera through the displaced texel with the base plane.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.ops import prewarp as P
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)


def random_frames(batch, seed, orthogonal=False):
    """Frames with arbitrary (non-orthogonal, unequal) axes and an oblique height vector."""
    rng = np.random.default_rng(seed)
    origin = rng.normal(size=(batch, 3))
    u = rng.normal(size=(batch, 3))
    v = rng.normal(size=(batch, 3))
    n = np.cross(u, v)
    f = -0.3 * n / np.linalg.norm(n, axis=1, keepdims=True)
    if not orthogonal:
        f = f + 0.1 * rng.normal(size=(batch, 3))
    return origin, u, v, f


def to_frame(origin, u, v, f, dtype=torch.float64):
    return ro.ReliefFrame(*(torch.tensor(x, dtype=dtype) for x in (origin, u, v, f)))


def seed_constants(origin, u, v, f, center, tex_size):
    """Oliveira's k1, k2, k3 from the cross products, written out independently."""
    height, width = tex_size
    a, b, c = u / width, v / height, origin - center
    k1 = np.einsum("bi,bi->b", f, np.cross(b, c)) / np.einsum("bi,bi->b", a, np.cross(b, c))
    k2 = np.einsum("bi,bi->b", f, np.cross(c, a)) / np.einsum("bi,bi->b", b, np.cross(c, a))
    k3 = np.einsum("bi,bi->b", f, np.cross(a, b)) / np.einsum("bi,bi->b", c, np.cross(a, b))
    return np.stack([k1, k2, k3], 1)


def frame_solve(origin, u, v, f, center, tex_size):
    height, width = tex_size
    M = np.stack([u / width, v / height, f], axis=-1)
    return np.linalg.solve(M, (center - origin)[..., None])[..., 0]


def ray_plane_prewarp(origin, u, v, f, center, tex_size, us, vs, d):
    """Where the ray from ``center`` through X(us, vs, d) meets the base plane, in texels.

    All (B, n) arrays; plain vector algebra: the plane through ``origin`` spanned by
    ``u/W, v/H``; the line ``C + s (X - C)``; solve ``C + s (X - C) = origin + p a + q b``.
    """
    height, width = tex_size
    a, b = u / width, v / height
    X = (origin[:, None] + us[..., None] * a[:, None] + vs[..., None] * b[:, None]
         + d[..., None] * f[:, None])
    n = np.cross(a, b)
    direction = X - center[:, None]
    s = (np.einsum("bi,bi->b", n, origin - center)[:, None]
         / np.einsum("bi,bni->bn", n, direction))
    Q = center[:, None] + s[..., None] * direction
    # Q - origin = p a + q b + r n with r = 0 on the plane: one 3x3 solve per frame.
    basis = np.stack([a, b, n], axis=-1)  # (B, 3, 3)
    pqr = np.linalg.solve(basis[:, None], (Q - origin[:, None])[..., None])[..., 0]
    assert np.abs(pqr[..., 2]).max() < 1e-9
    return pqr[..., 0], pqr[..., 1], s


# ----------------------------------------------------------------------------------------
def test_frame_coordinates_docstring_example():
    frame = ro.ReliefFrame(torch.zeros(3), torch.tensor([4.0, 0, 0]), torch.tensor([0.0, 4, 0]),
                           torch.tensor([0.0, 0, -1]))
    out = P.frame_coordinates(frame, torch.tensor([2.0, 1, -3]), (8, 8))
    torch.testing.assert_close(out, torch.tensor([[4.0, 2.0, 3.0]]))


@pytest.mark.parametrize("orthogonal", [True, False])
def test_prewarp_constants_equal_seed_formulas_and_epipole_form(orthogonal):
    origin, u, v, f = random_frames(6, seed=1, orthogonal=orthogonal)
    rng = np.random.default_rng(2)
    center = origin + 2.5 * f / np.linalg.norm(f, axis=1, keepdims=True) + rng.normal(
        size=(6, 3))
    tex_size = (24, 40)
    frame = to_frame(origin, u, v, f)
    k = P.prewarp_constants(frame, torch.tensor(center), tex_size).numpy()
    np.testing.assert_allclose(k, seed_constants(origin, u, v, f, center, tex_size),
                               rtol=1e-10, atol=1e-12)
    eye = P.frame_coordinates(frame, torch.tensor(center), tex_size).numpy()
    np.testing.assert_allclose(eye, frame_solve(origin, u, v, f, center, tex_size), rtol=1e-10)
    ue, ve, h = eye.T
    np.testing.assert_allclose(k, np.stack([-ue / h, -ve / h, -1 / h], 1), rtol=1e-9)


def test_prewarp_constants_float32_and_broadcast():
    origin, u, v, f = random_frames(1, seed=3)
    centers = origin + np.array([[0.1, 0.2, 0.3], [-1.0, 0.5, 2.0], [0.3, -0.4, -2.0]])
    frame = to_frame(origin, u, v, f, torch.float32)
    k = P.prewarp_constants(frame, torch.tensor(centers, dtype=torch.float32), (16, 16))
    assert k.dtype == torch.float32 and k.shape == (3, 3)
    ref = seed_constants(np.repeat(origin, 3, 0), np.repeat(u, 3, 0), np.repeat(v, 3, 0),
                         np.repeat(f, 3, 0), centers, (16, 16))
    np.testing.assert_allclose(k.numpy(), ref, rtol=2e-5, atol=1e-5)


def test_prewarp_coordinates_is_radial_scaling_about_the_epipole():
    gen = torch.Generator().manual_seed(0)
    disp = torch.rand(2, 1, 6, 9, generator=gen, dtype=torch.float64) * 0.9
    ue, ve, h = (torch.tensor(x, dtype=torch.float64) for x in ([3.3, -20.0], [1.7, 40.0],
                                                                  [2.0, 1.2]))
    k = torch.stack([-ue / h, -ve / h, -1 / h], 1)
    uv, valid = P.prewarp_coordinates(disp, k)
    assert bool(valid.all())
    j, i = torch.meshgrid(torch.arange(9.0), torch.arange(6.0), indexing="xy")
    us, vs = (j + 0.5).double(), (i + 0.5).double()
    scale = h.double()[:, None, None] / (h.double()[:, None, None] - disp[:, 0])
    torch.testing.assert_close(uv[:, 0], ue.double()[:, None, None] + (us - ue.double()[
        :, None, None]) * scale, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(uv[:, 1], ve.double()[:, None, None] + (vs - ve.double()[
        :, None, None]) * scale, rtol=1e-12, atol=1e-12)
    # Zero displacement stays put; explicit source coordinates are honoured.
    uv0, _ = P.prewarp_coordinates(torch.zeros(1, 1, 6, 9, dtype=torch.float64), k[:1])
    torch.testing.assert_close(uv0[0], torch.stack([us, vs]))
    coords = torch.stack([us, vs])[None] * 2
    uvc, _ = P.prewarp_coordinates(torch.zeros(1, 1, 6, 9, dtype=torch.float64), k[:1], coords)
    torch.testing.assert_close(uvc, coords)


@pytest.mark.parametrize("seed", [0, 1])
def test_prewarped_point_is_where_the_ray_through_the_texel_meets_the_plane(seed):
    origin, u, v, f = random_frames(1, seed=seed + 10)
    tex_size = (7, 11)
    center = origin + 1.8 * f / np.linalg.norm(f) * 4 + 0.4  # in front of the plane
    frame = to_frame(origin, u, v, f)
    eye = P.frame_coordinates(frame, torch.tensor(center), tex_size)
    assert float(eye[0, 2]) > 1.0  # above every texel
    gen = torch.Generator().manual_seed(seed)
    disp = torch.rand(1, 1, *tex_size, generator=gen, dtype=torch.float64)
    k = P.prewarp_constants(frame, torch.tensor(center), tex_size)
    uv, valid = P.prewarp_coordinates(disp, k)
    assert bool(valid.all())
    j, i = np.meshgrid(np.arange(11) + 0.5, np.arange(7) + 0.5)
    pu, pv, _ = ray_plane_prewarp(origin, u, v, f, center, tex_size, j.reshape(1, -1),
                                  i.reshape(1, -1), disp.numpy().reshape(1, -1))
    np.testing.assert_allclose(uv[0, 0].numpy().reshape(-1), pu[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(uv[0, 1].numpy().reshape(-1), pv[0], rtol=1e-9, atol=1e-9)


def test_prewarp_coordinates_flags_texels_at_or_above_the_eye():
    disp = torch.tensor([[[[0.0, 0.25, 0.5, 0.75, 1.0]]]], dtype=torch.float64)
    k = torch.tensor([[-1.0, -1.0, -1 / 0.5]], dtype=torch.float64)  # h = 0.5
    uv, valid = P.prewarp_coordinates(disp, k)
    assert valid[0, 0, 0].tolist() == [True, True, False, False, False]
    assert not bool(torch.isnan(uv).any()) and not bool(torch.isinf(uv).any())
    assert bool((uv[..., 2:] == 0).all())


# ----------------------------------------------------------------------------------------
# Offset maps.

def bump_and_block(size=(20, 24), dtype=torch.float64, border_zero=True):
    height, width = size
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype) + 0.5,
                            torch.arange(width, dtype=dtype) + 0.5, indexing="ij")
    disp = 0.5 * torch.exp(-((xs - 8) ** 2 + (ys - 12) ** 2) / 10)
    disp[4:9, 14:19] = 0.7  # a block with vertical walls
    if border_zero:
        disp[[0, -1], :] = 0
        disp[:, [0, -1]] = 0
    gen = torch.Generator().manual_seed(0)
    color = torch.rand(1, 3, height, width, generator=gen, dtype=dtype)
    return ro.ReliefTexture(color, disp[None, None])


def axis_frame(size=(20, 24), dtype=torch.float64):
    height, width = size
    return ro.ReliefFrame(torch.zeros(3, dtype=dtype), torch.tensor([float(width), 0, 0],
                                                                    dtype=dtype),
                          torch.tensor([0, float(height), 0], dtype=dtype),
                          torch.tensor([0, 0, -8.0], dtype=dtype))


def oblique_center(frame, tex_size, ue, ve, h):
    """World camera centre at frame coordinates (ue, ve, h)."""
    height, width = tex_size
    return (frame.origin + ue / width * frame.u_axis + ve / height * frame.v_axis
            + h * frame.height)[0]


METHODS = ["mesh"] + [pytest.param(m, marks=pytest.mark.skipif(
    importlib.util.find_spec(f"reliefops.ops._{m}") is None,
    reason=f"reliefops/ops/_{m}.py not written yet")) for m in ("two_pass", "splat")]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("margin", [0, 3])
def test_flat_texture_offset_map_is_identity(method, margin):
    size = (10, 14)
    tex = ro.ReliefTexture(torch.rand(1, 3, *size, dtype=torch.float64),
                           torch.zeros(1, 1, *size, dtype=torch.float64))
    frame = axis_frame(size)
    om = P.offset_map(tex, frame, oblique_center(frame, size, -5.0, 20.0, 1.5), method=method,
                      margin=margin)
    assert om.origin == (-margin, -margin)
    assert om.size == (size[0] + 2 * margin, size[1] + 2 * margin)
    inner = om.mask[0, 0, margin:margin + size[0], margin:margin + size[1]]
    assert bool(inner.all())
    ring = om.mask[0, 0].clone()
    ring[margin:margin + size[0], margin:margin + size[1]] = False
    assert not bool(ring.any()), "nothing lands outside a flat quad"
    assert float(om.offsets.abs().max()) < 1e-9
    assert float(om.displacement.abs().max()) == 0.0


@pytest.mark.parametrize("view", [(12.0, 10.0, 2.0), (-30.0, 45.0, 1.3), (60.0, -20.0, 4.0)],
                         ids=["epipole_inside", "oblique", "far_oblique"])
def test_mesh_offset_map_cells_prewarp_back_onto_themselves(view):
    """The defining property: the source texel stored at a cell, pre-warped with the
    displacement seen there, lands on that cell's centre."""
    size = (20, 24)
    tex, frame = bump_and_block(size), axis_frame(size)
    center = oblique_center(frame, size, *view)
    om = P.offset_map(tex, frame, center, margin="auto")
    m = om.mask[0, 0]
    src = om.source()[0]
    ue, ve, h = view
    scale = h / (h - om.displacement[0, 0])
    pu = ue + (src[0] - ue) * scale
    pv = ve + (src[1] - ve) * scale
    pos = om.positions()[0]
    err = torch.maximum((pu - pos[0]).abs(), (pv - pos[1]).abs())[m]
    # Exact inside triangles; cells within the rasteriser's conservative edge tolerance
    # (1e-4 cells) of a triangle take its clamped edge value.
    assert float(err.median()) < 1e-9
    assert float(err.max()) < 1e-3
    # Hole-free: with a zero border, every cell of the quad sees something.
    u0, v0 = om.origin
    quad = m[-v0:-v0 + size[0], -u0:-u0 + size[1]]
    assert bool(quad.all()), f"{int((~quad).sum())} holes in the quad"
    # Offsets are source minus position.
    torch.testing.assert_close(om.offsets[0][:, m], (src - pos)[:, m])


def test_mesh_offset_map_nearest_texel_wins():
    """Cells onto which the block's top pre-warps see the top (d = 0.7), never the ground
    or the bump behind it."""
    size = (20, 24)
    tex, frame = bump_and_block(size), axis_frame(size)
    ue, ve, h = -30.0, 40.0, 1.6
    om = P.offset_map(tex, frame, oblique_center(frame, size, ue, ve, h), margin="auto")
    # The top face [14, 19] x [4, 9] at d = 0.7 (texel centres 14.5..18.5, 4.5..8.5: the
    # bilinear top spans those centres) scales about the epipole by h / (h - d).
    s = h / (h - 0.7)
    lo_u, hi_u = ue + (14.5 - ue) * s, ue + (18.5 - ue) * s
    lo_v, hi_v = ve + (4.5 - ve) * s, ve + (8.5 - ve) * s
    pos = om.positions()[0]
    inside = ((pos[0] > min(lo_u, hi_u) + 0.5) & (pos[0] < max(lo_u, hi_u) - 0.5)
              & (pos[1] > min(lo_v, hi_v) + 0.5) & (pos[1] < max(lo_v, hi_v) - 0.5))
    assert int(inside.sum()) >= 6
    torch.testing.assert_close(om.displacement[0, 0][inside],
                               torch.full((int(inside.sum()),), 0.7, dtype=torch.float64))
    src = om.source()[0]
    assert bool(((src[0][inside] > 14.4) & (src[0][inside] < 18.6)).all())


def test_margin_auto_contains_the_prewarped_relief_and_matches_margin_zero():
    size = (20, 24)
    tex, frame = bump_and_block(size, border_zero=False), axis_frame(size)
    center = oblique_center(frame, size, -40.0, 12.0, 1.5)
    auto = P.offset_map(tex, frame, center, margin="auto")
    zero = P.offset_map(tex, frame, center, margin=0)
    assert zero.origin == (0, 0) and zero.size == size
    u0, v0 = auto.origin
    # Seen from the -u side, tall texels pre-warp away from the epipole, beyond u = W.
    assert u0 + auto.size[1] > size[1], "the block leans out past u = W: the domain must grow"
    # Inside the quad both maps agree cell for cell.
    sub = (slice(None), slice(None), slice(-v0, -v0 + size[0]), slice(-u0, -u0 + size[1]))
    assert torch.equal(auto.mask[sub], zero.mask)
    torch.testing.assert_close(auto.source()[sub], zero.source(), equal_nan=True)
    # Something lands outside the quad, and nothing is cut off: the map holds the pre-warp
    # of the whole relief surface (texel centres and the quad's border ring).
    outside = auto.mask.clone()
    outside[sub] = False
    assert bool(outside.any())
    ue, ve, h = -40.0, 12.0, 1.5
    us = torch.tensor([0.0] + [j + 0.5 for j in range(size[1])] + [size[1]], dtype=torch.float64)
    vs = torch.tensor([0.0] + [i + 0.5 for i in range(size[0])] + [size[0]], dtype=torch.float64)
    disp = torch.nn.functional.pad(tex.displacement, (1, 1, 1, 1), mode="replicate")[0, 0]
    scale = h / (h - disp)
    pu, pv = ue + (us[None, :] - ue) * scale, ve + (vs[:, None] - ve) * scale
    assert u0 <= float(pu.min()) and float(pu.max()) <= u0 + auto.size[1]
    assert v0 <= float(pv.min()) and float(pv.max()) <= v0 + auto.size[0]


def test_margin_auto_in_a_batch_is_the_union_and_agrees_with_single_calls():
    size = (20, 24)
    tex, frame = bump_and_block(size, border_zero=False), axis_frame(size)
    centers = torch.stack([oblique_center(frame, size, -40.0, 12.0, 1.5),
                           oblique_center(frame, size, 50.0, -30.0, 2.0)])
    both = P.offset_map(tex, frame, centers, margin="auto")
    for i in range(2):
        one = P.offset_map(tex, frame, centers[i], margin="auto")
        du, dv = one.origin[0] - both.origin[0], one.origin[1] - both.origin[1]
        assert du >= 0 and dv >= 0
        h, w = one.size
        sub = both.source()[i:i + 1, :, dv:dv + h, du:du + w]
        torch.testing.assert_close(sub, one.source(), equal_nan=True, atol=1e-9, rtol=0)
        outside = both.mask[i:i + 1].clone()
        outside[:, :, dv:dv + h, du:du + w] = False
        assert not bool(outside.any())


def test_offset_map_viewer_behind_or_in_plane_is_empty():
    size = (8, 8)
    tex, frame = bump_and_block(size), axis_frame(size)
    for h in (-1.0, 0.0):
        om = P.offset_map(tex, frame, oblique_center(frame, size, 4.0, 4.0, h))
        assert not bool(om.mask.any())
        assert not bool(torch.isnan(om.offsets).any())
        assert bool((om.offsets == 0).all()) and bool((om.displacement == 0).all())


def test_offset_map_masked_texels_are_never_drawn():
    size = (12, 12)
    tex = bump_and_block(size)
    mask = torch.ones(1, 1, *size, dtype=torch.bool)
    mask[..., 3:9, 3:9] = False
    tex = ro.ReliefTexture(tex.color, tex.displacement, mask=mask)
    frame = axis_frame(size)
    om = P.offset_map(tex, frame, oblique_center(frame, size, 6.0, 6.0, 3.0), margin=0)
    src = om.source()[0]
    m = om.mask[0, 0]
    # Sources never fall inside the masked hole (beyond the half-texel bilinear rim).
    hole = (src[0] > 3.5 + 1e-6) & (src[0] < 8.5 - 1e-6) & (src[1] > 3.5 + 1e-6) & (
        src[1] < 8.5 - 1e-6)
    assert not bool(hole[m].any())
    assert not bool(m[4:8, 4:8].any())


def test_offset_map_side_back_sees_from_below():
    size = (10, 10)
    tex, frame = bump_and_block(size), axis_frame(size)
    below = oblique_center(frame, size, 5.0, 5.0, -2.0)
    assert not bool(P.offset_map(tex, frame, below).mask.any())
    om = P.offset_map(tex, frame, below, side="back")
    assert bool(om.mask.any())
    assert not bool(torch.isnan(om.offsets).any())
