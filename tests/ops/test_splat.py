"""The point-splat pre-warp (``method="splat"``) on analytic cases.

Ground truths as in :mod:`tests.ops.test_two_pass`: the identity for a flat texture, an exact
scaling about the epipole for a constant displacement (the splat's first-order sub-cell model
is exact where the warp is affine, filled holes included), the nearer-the-epipole texel for a
step, empty texels never fetched, and the ray-marcher for whole renders.
"""

from __future__ import annotations

import pytest
import torch

from reliefops.ops import prewarp as P
from reliefops.ops._splat import _fill_holes, splat_warp
from tests.ops.test_two_pass import (
    EPIPOLE_VIEWS,
    axis_frame,
    center_at,
    check_batch_and_float32,
    check_exact_source,
    check_step,
    constant_displacement_map,
    masked_hole_map,
    texture,
)
from tests.scenes import check_against_truth_and_mesh


def grid(height, width, scale=1.0, dtype=torch.float64):
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype),
                            indexing="ij")
    return torch.stack([xs, ys])[None] * scale


@pytest.mark.parametrize("scale", [1.0, 1.7, 2.6, 7.5, 20.0],
                         ids=["same", "magnified", "more", "much_more", "beyond_footprint"])
def test_uniform_magnification_is_reconstructed_exactly_and_hole_free(scale):
    """A 6 x 7 vertex grid scaled about the origin: every cell inside the scaled grid is
    covered and holds the exact inverse ``source = cell / scale``, nothing outside: while
    neighbours are linked (up to 16 cells apart) by the footprints, beyond by the cells'
    triangles (before they were: wall lines, the 20-cell squares between them left open)."""
    src = grid(6, 7)
    pos = src * scale
    ok = torch.ones(1, 1, 6, 7, dtype=torch.bool)
    size = (int(6 * scale) + 3, int(7 * scale) + 3)
    vals, mask = splat_warp(pos, torch.ones(1, 1, 6, 7, dtype=torch.float64), ok, src, size)
    cells = grid(*size)[0]
    inside = (cells[0] <= 6 * scale + 1e-9) & (cells[1] <= 5 * scale + 1e-9)
    m = mask[0, 0]
    assert torch.equal(m, inside)
    torch.testing.assert_close(vals[0][:, m], cells[:, m] / scale, atol=1e-12, rtol=0)


@pytest.mark.parametrize("angle, scale", [(30.0, 1.0), (-50.0, 2.2), (75.0, 5.0)])
def test_rotated_grid_is_tiled_exactly_up_to_its_border(angle, scale):
    """A rotated, scaled vertex grid (a view of a flat quad, without perspective): the
    footprints are each vertex's source cell mapped through its model, so every cell whose
    source lies inside the grid is covered with the exact inverse, and none beyond its
    border (axis-aligned boxes would cover a diagonal edge's corners and leave gaps between
    rotated vertices)."""
    src = grid(6, 7)
    theta = torch.tensor(angle * torch.pi / 180, dtype=torch.float64)
    rot = torch.stack([torch.stack([theta.cos(), -theta.sin()]),
                       torch.stack([theta.sin(), theta.cos()])])
    offset = torch.tensor([25.0, 25.0], dtype=torch.float64)
    pos = (torch.einsum("ij,bjhw->bihw", rot, src) * scale + offset[None, :, None, None])
    ok = torch.ones(1, 1, 6, 7, dtype=torch.bool)
    vals, mask = splat_warp(pos, torch.ones(1, 1, 6, 7, dtype=torch.float64), ok, src, (50, 50))
    cells = grid(50, 50)[0]
    source = torch.einsum("ji,jhw->ihw", rot, cells - offset[:, None, None]) / scale
    margin = 1e-2 / scale  # texels; beyond that a cell centre is clearly in or out
    inside = ((source[0] >= margin) & (source[0] <= 6 - margin)
              & (source[1] >= margin) & (source[1] <= 5 - margin))
    outside = ((source[0] < -margin) | (source[0] > 6 + margin)
               | (source[1] < -margin) | (source[1] > 5 + margin))
    m = mask[0, 0]
    assert bool(m[inside].all()) and not bool(m[outside].any())
    torch.testing.assert_close(vals[0][:, m], source[:, m], atol=1e-9, rtol=0)


@EPIPOLE_VIEWS
def test_constant_displacement_is_an_exact_scaling_about_the_epipole(view):
    size = (12, 16)
    om, expected, _ = constant_displacement_map("splat", view, size)
    # Exactly the cells whose exact source lies on the quad are covered.
    on_quad = ((expected[0] >= -1e-9) & (expected[0] <= size[1] + 1e-9)
               & (expected[1] >= -1e-9) & (expected[1] <= size[0] + 1e-9))
    assert torch.equal(om.mask[0, 0], on_quad)
    check_exact_source(om, expected)


@pytest.mark.parametrize("side", ["left", "right"])
def test_step_the_texel_nearer_the_viewer_wins(side):
    """The z-test on ``1 + k3 d``: where the block's top pre-warps over the ground, the top is
    seen; beyond it the ground; with the epipole on either side."""
    check_step(side, "splat")


def test_a_wall_seen_obliquely_is_filled_between_its_top_and_foot():
    """The wall between a block's top and the ground spans many cells when seen obliquely:
    wall lines plus hole filling cover it like the mesh does, with displacements between the
    ground's and the top's."""
    size = (10, 32)
    disp = torch.zeros(1, 1, *size, dtype=torch.float64)
    disp[..., 9:13] = 0.6
    frame = axis_frame(size)
    center = center_at(frame, size, 62.0, 5.0, 1.5)  # the wall at u = 13 faces the camera
    splat = P.offset_map(texture(disp), frame, center, method="splat", margin="auto")
    mesh = P.offset_map(texture(disp), frame, center, method="mesh", margin="auto")
    # Every cell the mesh covers is covered (hole-free across the wall); the wall's lines
    # round to the nearest cell across their direction, so along the slanted silhouette
    # edge they overshoot it by at most half a cell (measured IoU 0.937).
    inter = (splat.mask & mesh.mask).sum()
    assert float(inter / mesh.mask.sum()) >= 0.995
    assert float(inter / (splat.mask | mesh.mask).sum()) >= 0.92
    pos = splat.positions()[0]
    wall = splat.mask[0, 0] & (pos[0] > 14.0) & (pos[0] < 20.0) & (pos[1] > 1) & (pos[1] < 9)
    assert int(wall.sum()) >= 30  # the wall is ~7 cells wide here
    d = splat.displacement[0, 0][wall]
    assert float(d.min()) >= 0.0 and float(d.max()) <= 0.6


def test_empty_texels_are_never_drawn_nor_stretched_into():
    om, src = masked_hole_map("splat")
    # The splat reaches half way to the next (empty) texel centre, never into an empty
    # texel: nothing is fetched from [8, 14] x [6, 11].
    inside = (src[0] > 8.0 + 1e-9) & (src[0] < 14.0 - 1e-9) & (src[1] > 6.0 + 1e-9) & (
        src[1] < 11.0 - 1e-9)
    assert not bool(inside.any())
    assert bool(om.mask.any())
    # A vertex grid with invalid vertices only: nothing drawn at all.
    vals, m = splat_warp(grid(4, 4), torch.ones(1, 1, 4, 4, dtype=torch.float64),
                         torch.zeros(1, 1, 4, 4, dtype=torch.bool), grid(4, 4), (4, 4))
    assert not bool(m.any()) and float(vals.abs().max()) == 0.0


def test_hole_filling_prefers_the_farther_neighbour_and_never_grows_the_silhouette():
    """On packed keys (larger = farther): a 1-cell gap between a near patch and a far one is
    filled from the far one, a 2 x 2 hole inside the far patch is closed, a 6-cell-wide hole
    and the empty space around the patches stay empty."""
    near, far, empty = 5 << 32, 9 << 32, -1
    keys = torch.full((1, 12, 20), empty, dtype=torch.int64)
    keys[:, 2:10, 2:6] = near
    keys[:, 2:10, 7:18] = far  # column 6 is a 1-cell gap
    keys[:, 4:6, 9:11] = empty  # a 2 x 2 hole
    keys[:, 2:10, 12:18] = far
    keys[:, 3:9, 12:16] = empty  # a 6 x 4 hole... open towards nothing: stays
    keys[:, 3:9, 12:18] = empty
    filled = _fill_holes(keys, 2)
    assert bool((filled[:, 2:10, 6] == far).all())
    assert bool((filled[:, 4:6, 9:11] == far).all())
    assert bool((filled[:, 4:8, 13:17] == empty).all())
    outside = torch.ones(12, 20, dtype=torch.bool)
    outside[2:10, 2:18] = False
    assert bool((filled[0][outside] == empty).all())
    # Covered cells never change.
    covered = keys >= 0
    assert torch.equal(filled[covered], keys[covered])


def test_batch_equals_looped_and_float32_matches_float64():
    check_batch_and_float32("splat")


def test_render_splat_against_the_ray_marcher_and_mesh():
    # measured at 40 texels (drawn in the view): 41.0 / 46.5 dB, IoU 0.991 / 0.997, median
    # depth error 2e-4
    check_against_truth_and_mesh("splat", psnr_min=36.0, coords_median_max=0.05)


# -- render(method="splat")'s output contract with the camera close above the relief ------


def _smooth_relief(size=32, top=0.8, seed=0, dtype=torch.float64):
    """Colour and a smooth displacement (four gaussians scaled to ``top``) of ``size``^2."""
    generator = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(size, dtype=dtype) + 0.5,
                          torch.arange(size, dtype=dtype) + 0.5, indexing="ij")
    disp = torch.zeros_like(u)
    for _ in range(4):
        cu, cv = (torch.rand(2, generator=generator, dtype=dtype) * size).tolist()
        sigma = float(torch.rand(1, generator=generator, dtype=dtype)) * size / 4 + size / 10
        disp = disp + torch.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma * sigma))
    color = torch.stack([torch.sin(u / 3) * 0.5 + 0.5, torch.cos(v / 4) * 0.5 + 0.5,
                         (u + v) / (2 * size)])[None]
    return color, (disp / disp.max() * top)[None, None]


def _orbit_view(color, disp, distance, elevation, azimuth, height_scale=0.25, focal=20.0,
                size=(48, 48), transposed=False, side="front"):
    """A unit quad at the origin (relief towards -z) seen from ``distance`` at ``elevation``
    degrees, looking at its centre.  ``transposed``: u and v axes swapped and the texture
    transposed (the same world surface, the other handedness); ``side="back"``: the
    height flipped (the camera on the far side of it, relief measured away from it)."""
    import math

    import reliefops as ro

    dtype = disp.dtype
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0),
                                     height_scale=height_scale)
    if transposed:
        frame = ro.ReliefFrame(frame.origin, frame.v_axis, frame.u_axis, frame.height)
        color, disp = color.transpose(-1, -2), disp.transpose(-1, -2)
    if side == "back":
        frame = ro.ReliefFrame(frame.origin, frame.u_axis, frame.v_axis, -frame.height)
    el, az = math.radians(elevation), math.radians(azimuth)
    eye = distance * torch.tensor([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                   -math.sin(el)], dtype=dtype)
    h, w = size
    K = torch.tensor([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]], dtype=dtype)
    cam = ro.Camera.look_at(eye, torch.zeros(3, dtype=dtype),
                            torch.tensor([0.0, 0.0, -1.0], dtype=dtype), K, size)
    return ro.ReliefTexture(color, disp), frame, cam


def _render_splat(tex, frame, cam, engine, side="front"):
    """``render(method="splat")`` by the compiled kernel or the torch reference."""
    import reliefops as ro
    from reliefops import engines
    from reliefops.engines import mesh_cpu

    if engine == "kernel" and not mesh_cpu.AVAILABLE:
        pytest.skip("numba is not installed")
    with engines.forced("compiled" if engine == "kernel" else "torch"):
        return ro.render(tex, frame, cam, method="splat", side=side)


def _contract_violations(out, tex_size) -> dict[str, int]:
    """Pixels that break render's output contract: depth finite and > 0 exactly where the
    mask is set (+inf elsewhere), coords within ``[0, W] x [0, H]`` where set, finite
    colour."""
    height, width = tex_size
    m, depth = out.mask, out.depth
    u, v = out.coords[:, 0:1], out.coords[:, 1:2]
    return {"depth": int((m & ~(torch.isfinite(depth) & (depth > 0))).sum()),
            "empty_depth": int((~m & ~torch.isposinf(depth)).sum()),
            "coords": int((m & ~((u >= 0) & (u <= width) & (v >= 0) & (v <= height))).sum()),
            "color": int((~torch.isfinite(out.color)).sum())}


@pytest.mark.parametrize("engine", ["kernel", "torch"])
def test_render_splat_close_above_the_relief_keeps_its_contract(engine):
    """The issue's scene: 32 x 32 texels of smooth relief up to 0.8, height 0.25, the camera
    0.35 from the centre at 40 degrees (its height 0.90, just above the tallest texel).
    Before the fix: negative depths (the linear model covered pixels whose rays rise), coords
    down to u = -0.66 (the fill extrapolated a model a pixel past its cell) and about 900
    pixels fewer than mesh covers (IoU 0.46: footprints beyond 16 pixels became lattices of
    lines).  The view is magnified to a median of 10 pixels per texel, beyond the 8 up to
    which splat matches mesh to 0.98: measured 0.88 after the fix."""
    import reliefops as ro

    color, disp = _smooth_relief()
    tex, frame, cam = _orbit_view(color, disp, 0.35, 40.0, 180.0)
    out = _render_splat(tex, frame, cam, engine)
    assert _contract_violations(out, tex.size) == {"depth": 0, "empty_depth": 0, "coords": 0,
                                                   "color": 0}
    mesh = ro.render(tex, frame, cam, method="mesh")
    iou = float((out.mask & mesh.mask).sum() / (out.mask | mesh.mask).sum())
    assert iou >= 0.85, iou


def _random_view(rng, transposed, side):
    """A seeded scene: smooth relief (with a block, walls, in some), the camera above the
    tallest texel at a close, far or grazing distance and elevation, any focal length
    (minified to magnified)."""
    import math

    color, disp = _smooth_relief(top=float(rng.uniform(0.2, 1.0)), seed=int(rng.integers(1e6)))
    if rng.random() < 0.4:
        i0, j0 = (int(k) for k in rng.integers(0, 24, 2))
        disp[..., i0:i0 + 6, j0:j0 + 6] = float(rng.uniform(0.3, 1.0))
    height_scale = float(rng.uniform(0.1, 0.4))
    elevation = float(rng.choice([rng.uniform(6, 20), rng.uniform(20, 85)]))
    lowest = height_scale * float(disp.max()) / math.sin(math.radians(elevation)) * 1.02
    distance = max(lowest, float(math.exp(rng.uniform(math.log(0.2), math.log(4.0)))))
    size = (int(rng.integers(32, 80)), int(rng.integers(32, 80)))
    focal = float(math.exp(rng.uniform(math.log(0.1), math.log(1.5)))) * size[1]
    return _orbit_view(color, disp, distance, elevation, float(rng.uniform(0, 360)),
                       height_scale, focal, size, transposed, side)


@pytest.mark.parametrize("transposed", [False, True], ids=["frame", "transposed_frame"])
@pytest.mark.parametrize("side", ["front", "back"])
def test_render_splat_keeps_its_contract_on_random_views_above_the_relief(transposed, side):
    """A seeded sweep of close, far and grazing cameras above the relief, minified to
    magnified, on both handednesses and sides: no contract violation anywhere, the torch
    reference and the kernel alike (before the fix: 31 of 300 such scenes broke it)."""
    import numpy as np

    rng = np.random.default_rng(7)
    for k in range(12):
        tex, frame, cam = _random_view(rng, transposed, side)
        for engine in ("torch", "kernel"):
            try:
                out = _render_splat(tex, frame, cam, engine, side)
            except pytest.skip.Exception:
                continue
            bad = _contract_violations(out, tex.size)
            assert not any(bad.values()), (k, engine, bad)


@pytest.mark.parametrize("orientation", [1.0, -1.0])
def test_folded_vertices_kernel_and_reference_agree(orientation):
    """The relief's own silhouette (the corners of cells with a mesh triangle facing away):
    the kernel's branch-free pass marks the vertices the reference marks, on random grids
    with folds, edge-on cells, invalid corners and ties of the diagonal rule (heights drawn
    from a few values), whether its rows are made in one range or two."""
    import numpy as np

    from reliefops.engines import mesh_cpu, splat_cpu
    from reliefops.ops._splat import _folded_vertices

    if not mesh_cpu.AVAILABLE:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(3)
    marked = 0
    for _ in range(20):
        hv, wv = (int(k) for k in rng.integers(2, 12, 2))
        ys, xs = np.meshgrid(np.arange(hv, dtype=float), np.arange(wv, dtype=float),
                             indexing="ij")
        x = xs + rng.choice([0.0, 0.5, 1.5], (hv, wv)) * rng.normal(size=(hv, wv))
        y = ys + rng.choice([0.0, 0.5, 1.5], (hv, wv)) * rng.normal(size=(hv, wv))
        d = rng.choice([0.0, 0.25, 0.5, 1.0], (hv, wv))
        ok = rng.random((hv, wv)) < 0.85
        scratch = [np.zeros((hv + 2, wv + 2)) for _ in range(3)]
        ok_pad = np.zeros((hv + 2, wv + 2), dtype=np.bool_)
        for pad, full in zip((*scratch, ok_pad), (x, y, d, ok), strict=True):
            pad[1:-1, 1:-1] = full
        # the cells' flags and the vertices' folds made in two ranges of rows each (as the
        # parts of a split view make them) and in one
        away = np.zeros((hv + 2, wv + 2), dtype=np.int32)
        cut = int(rng.integers(0, hv + 3))
        for r0, r1 in ((0, cut), (cut, hv + 2)):
            splat_cpu._away_rows(*scratch, ok_pad, orientation, away, r0, r1)
        fold = np.zeros_like(ok_pad)
        splat_cpu._fold_rows(away, ok_pad, fold, 0, hv + 2)
        in_parts = np.ones_like(ok_pad)  # every entry written: none left from this
        for r0, r1 in ((0, hv + 2 - cut), (hv + 2 - cut, hv + 2)):
            splat_cpu._fold_rows(away, ok_pad, in_parts, r0, r1)
        assert (in_parts == fold).all()
        reference = _folded_vertices(torch.from_numpy(np.stack([x, y]))[None],
                                     torch.from_numpy(ok)[None, None],
                                     torch.from_numpy(d)[None, None],
                                     torch.tensor([orientation], dtype=torch.float64))
        assert (fold[1:-1, 1:-1] == reference[0, 0].numpy()).all()
        assert not fold[0].any() and not fold[-1].any()
        marked += int(fold.sum())
    assert 0 < marked


def test_splat_kernel_clamps_coords_an_ulp_past_the_border():
    # Found by the long property profile: a footprint's linear model put a pixel at
    # u = W + 4e-15 (texture 28 wide); the contract is coords within [0, W] x [0, H].
    np = pytest.importorskip("numpy")
    from reliefops.engines import splat_cpu

    if not splat_cpu.AVAILABLE:
        pytest.skip("the compiled splat kernel needs numba")
    width, height = 28, 52
    best_id = np.array([[0, 1, -1]], dtype=np.int64)
    out = np.zeros((4, 1, 3))
    out[0, 0] = [width + 4e-15, -1e-15, 3.0]  # u
    out[1, 0] = [height + 1e-14, 5.0, 3.0]  # v
    out[2, 0] = 0.1  # displacement
    dq = np.array([0.0, 0.0, -1.0, 1.0])  # z = (d - h) / (q . (x, y, 1)) = 0.9 everywhere
    grid = np.zeros((1, 3, 2))
    mask = np.zeros((1, 1, 3), dtype=np.bool_)
    splat_cpu._finish(best_id, dq, 0.0, 0.2, width, height, out, grid, mask, 0, 1,
                      np.zeros((0, 1, 1)), np.zeros((0, 1, 1)))
    assert mask[0, 0].tolist() == [True, True, False]
    assert out[0, 0, 0] == width and out[1, 0, 0] == height
    assert out[0, 0, 1] == 0.0 and out[1, 0, 1] == 5.0
