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
    covered while neighbours are linked (up to 16 cells apart) and holds the exact inverse
    ``source = cell / scale``; beyond, wall lines and hole filling leave the squares between
    the lines open; nothing is drawn more than half a cell outside (beyond the links the
    edge is a line of cells drawn at the nearest cell column)."""
    src = grid(6, 7)
    pos = src * scale
    ok = torch.ones(1, 1, 6, 7, dtype=torch.bool)
    size = (int(6 * scale) + 3, int(7 * scale) + 3)
    vals, mask = splat_warp(pos, torch.ones(1, 1, 6, 7, dtype=torch.float64), ok, src, size)
    cells = grid(*size)[0]
    inside = (cells[0] <= 6 * scale + 1e-9) & (cells[1] <= 5 * scale + 1e-9)
    near = (cells[0] <= 6 * scale + 0.5) & (cells[1] <= 5 * scale + 0.5)
    m = mask[0, 0]
    assert not bool(m[~near].any())
    if scale <= 16.0:
        assert torch.equal(m, inside)
        torch.testing.assert_close(vals[0][:, m], cells[:, m] / scale, atol=1e-12, rtol=0)
    else:
        # Beyond the footprints' reach, neighbours are joined by wall lines (the fill closes
        # two cells beside them, not the 20-cell squares between), which interpolate along
        # the line only: within one source texel.
        assert 0.05 < float(m[inside].float().mean()) < 0.3
        assert float((vals[0][:, m] - cells[:, m] / scale).abs().max()) < 1.0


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
