"""The triangle rasteriser (reliefops.ops.raster.rasterize_triangles) and the warped grids
drawn with it (rasterize_grid_mesh).

Oracles: point-in-polygon coverage of the warped grid's outline (OpenCV's
``pointPolygonTest``), barycentric reproduction of affine attributes, the closed form of
perspective-correct interpolation, and hand-built folds for the z-test and culling.  Both
engines (the vectorised torch one and the compiled CPU one) are held to the same oracles and
to each other.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
import torch

import reliefops.ops.raster as raster_ops
from reliefops.engines import mesh_cpu, splat_cpu
from reliefops.ops.raster import cell_diagonals, rasterize_grid_mesh, rasterize_triangles
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)

ENGINES = ["torch", pytest.param("numba", marks=pytest.mark.skipif(
    not mesh_cpu.AVAILABLE, reason="numba not installed"))]


def grid(hv, wv, spacing=1.0, offset=(0.0, 0.0), dtype=torch.float64):
    ys, xs = torch.meshgrid(torch.arange(hv, dtype=dtype), torch.arange(wv, dtype=dtype),
                            indexing="ij")
    return torch.stack([xs * spacing + offset[0], ys * spacing + offset[1]])[None]


def raster(positions, size, weight=None, valid=None, attributes=None, front=1.0,
           engine="torch"):
    batch, _, hv, wv = positions.shape
    if weight is None:
        weight = torch.ones(batch, 1, hv, wv, dtype=positions.dtype)
    if valid is None:
        valid = torch.ones(batch, 1, hv, wv, dtype=torch.bool)
    if attributes is None:
        attributes = positions
    front_sign = torch.full((batch,), float(front), dtype=positions.dtype)
    return rasterize_grid_mesh(positions, weight, valid, attributes, size, front_sign,
                               engine=engine)


def sample_points(size):
    ys, xs = torch.meshgrid(torch.arange(size[0], dtype=torch.float64),
                            torch.arange(size[1], dtype=torch.float64), indexing="ij")
    return xs, ys


def outline(positions):
    """The boundary polygon of a (non-folded) warped vertex grid, as an OpenCV contour."""
    p = positions[0].permute(1, 2, 0).numpy()  # (Hv, Wv, 2)
    ring = np.concatenate([p[0, :], p[1:, -1], p[-1, -2::-1], p[-2:0:-1, 0]])
    return ring.astype(np.float32).reshape(-1, 1, 2)


def signed_distance_to_outline(positions, size):
    contour = outline(positions)
    xs, ys = sample_points(size)
    return np.array([[cv2.pointPolygonTest(contour, (float(x), float(y)), True)
                      for x, y in zip(rx, ry, strict=True)]
                     for rx, ry in zip(xs.numpy(), ys.numpy(), strict=True)])


def smooth_warp(hv, wv, amplitude, seed):
    """A random, smooth, fold-free warp of a regular grid (spacing 1.7 samples)."""
    gen = torch.Generator().manual_seed(seed)
    base = grid(hv, wv, spacing=1.7, offset=(2.3, 1.9))
    coarse = torch.randn(1, 2, 4, 4, generator=gen, dtype=torch.float64)
    field = torch.nn.functional.interpolate(coarse, size=(hv, wv), mode="bicubic",
                                            align_corners=True)
    return base + amplitude * field


@pytest.mark.parametrize("engine", ENGINES)
def test_identity_grid_reproduces_positions(engine):
    pos = grid(5, 6)
    attr, weight, mask = raster(pos, (5, 6), engine=engine)
    assert bool(mask.all())
    torch.testing.assert_close(attr, pos, atol=1e-12, rtol=0)
    assert bool((weight == 1).all())


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_warped_grid_has_no_cracks_and_no_spill(engine, seed):
    """A finely warped random grid covers every sample inside its outline (holes = 0), no
    sample outside it, and the interpolated positions are the samples themselves."""
    pos = smooth_warp(24, 28, amplitude=1.2, seed=seed)
    size = (48, 54)
    attr, _, mask = raster(pos, size, engine=engine)
    dist = signed_distance_to_outline(pos, size)  # > 0 inside
    inside = torch.from_numpy(dist > 1e-3)
    outside = torch.from_numpy(dist < -1e-3)
    holes = int((inside & ~mask[0, 0]).sum())
    spill = int((outside & mask[0, 0]).sum())
    assert inside.sum() > 1000
    assert holes == 0, f"{holes} holes inside the warped grid"
    assert spill == 0, f"{spill} samples covered outside the grid"
    xs, ys = sample_points(size)
    m = mask[0, 0]
    # Affine attributes are reproduced by barycentric interpolation: exactly inside, and
    # within the conservative edge tolerance (1e-4 samples, barycentrics clamped) on edges.
    err = torch.maximum((attr[0, 0] - xs).abs(), (attr[0, 1] - ys).abs())[m]
    assert float(err.max()) < 2e-4
    assert float(err.median()) < 1e-9


@pytest.mark.parametrize("engine", ENGINES)
def test_samples_exactly_on_shared_edges_and_vertices_are_covered(engine):
    """Vertices on integer samples and diagonals through samples: every shared edge is hit
    exactly by floating point, the classical crack case."""
    pos = grid(9, 9, spacing=2.0)  # vertices at even samples, diagonals through odd ones
    attr, _, mask = raster(pos, (17, 17), engine=engine)
    assert bool(mask.all())
    xs, ys = sample_points((17, 17))
    torch.testing.assert_close(attr[0, 0], xs, atol=1e-9, rtol=0)
    torch.testing.assert_close(attr[0, 1], ys, atol=1e-9, rtol=0)


@pytest.mark.parametrize("engine", ENGINES)
def test_perspective_correct_interpolation(engine):
    """One cell, per-vertex weights w: attribute = sum(l_i w_i a_i) / sum(l_i w_i)."""
    pos = grid(2, 2, spacing=8.0)
    weight = torch.tensor([[[[1.0, 0.25], [0.5, 2.0]]]], dtype=torch.float64)
    values = torch.tensor([[[[3.0, -1.0], [7.0, 5.0]]]], dtype=torch.float64)
    attr, out_w, mask = raster(pos, (9, 9), weight=weight, attributes=values, engine=engine)
    assert bool(mask.all())
    xs, ys = sample_points((9, 9))
    fx, fy = xs / 8, ys / 8
    # Triangle 0 (v00, v01, v10) holds fx + fy <= 1, triangle 1 (v11, v10, v01) the rest.
    lower = fx + fy <= 1
    l00, l01, l10 = 1 - fx - fy, fx, fy
    k11, k10, k01 = fx + fy - 1, 1 - fx, 1 - fy
    w, a = weight[0, 0], values[0, 0]
    num_lo = l00 * w[0, 0] * a[0, 0] + l01 * w[0, 1] * a[0, 1] + l10 * w[1, 0] * a[1, 0]
    den_lo = l00 * w[0, 0] + l01 * w[0, 1] + l10 * w[1, 0]
    num_hi = k11 * w[1, 1] * a[1, 1] + k10 * w[1, 0] * a[1, 0] + k01 * w[0, 1] * a[0, 1]
    den_hi = k11 * w[1, 1] + k10 * w[1, 0] + k01 * w[0, 1]
    expect = torch.where(lower, num_lo / den_lo, num_hi / den_hi)
    expect_w = torch.where(lower, den_lo, den_hi)
    # On the shared diagonal both triangles agree, whichever wins.
    torch.testing.assert_close(attr[0, 0], expect, atol=1e-9, rtol=0)
    torch.testing.assert_close(out_w[0, 0], expect_w, atol=1e-9, rtol=0)


def folded_strip(weights):
    """A 2 x 4 vertex strip folded like a Z: cells 0 and 2 face front and overlap on
    x in [2, 6]; cell 1 runs backwards (back-facing)."""
    xs = torch.tensor([0.0, 6.0, 2.0, 8.0], dtype=torch.float64)
    pos = torch.stack([xs.repeat(2, 1), torch.tensor([[0.0] * 4, [4.0] * 4],
                                                     dtype=torch.float64)])[None]
    weight = torch.tensor(weights, dtype=torch.float64).repeat(2, 1)[None, None]
    ident = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=torch.float64).repeat(2, 1)[None, None]
    return pos, weight, ident


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("near_cell", [0, 2])
def test_z_test_picks_the_nearer_surface(engine, near_cell):
    # Weight is 1/z: the larger weight is nearer.
    weights = [3.0, 3.0, 1.0, 1.0] if near_cell == 0 else [1.0, 1.0, 3.0, 3.0]
    pos, weight, ident = folded_strip(weights)
    attr, out_w, mask = raster(pos, (5, 9), weight=weight, attributes=ident, engine=engine)
    overlap = mask[0, 0].clone()
    overlap[:, :3] = False
    overlap[:, 6:] = False  # strictly inside x in (2, 6)
    # The attribute is the column index: cell 0 interpolates in [0, 1], cell 2 in [2, 3].
    seen = attr[0, 0][overlap]
    if near_cell == 0:
        assert bool((seen <= 1 + 1e-9).all())
    else:
        assert bool((seen >= 2 - 1e-9).all())
    assert bool((out_w[0, 0][overlap] > 1.0).all())
    # Outside the overlap each cell is drawn alone.
    assert bool(mask[0, 0, :, 0].all()) and bool(mask[0, 0, :, 8].all())


@pytest.mark.parametrize("engine", ENGINES)
def test_back_facing_triangles_are_culled(engine):
    pos, weight, ident = folded_strip([1.0, 1.0, 1.0, 1.0])
    attr, _, mask = raster(pos, (5, 9), weight=weight, attributes=ident, front=-1.0,
                           engine=engine)
    # Only cell 1 (x from 6 back to 2) faces the -1 side.
    xs, _ = sample_points((5, 9))
    m = mask[0, 0]
    assert bool(m.any())
    assert bool(((xs[m] >= 2) & (xs[m] <= 6)).all())
    assert bool(((attr[0, 0][m] >= 1 - 1e-9) & (attr[0, 0][m] <= 2 + 1e-9)).all())
    # An unwarped grid seen from its back draws nothing.
    _, _, mask = raster(grid(4, 4), (4, 4), front=-1.0, engine=engine)
    assert not bool(mask.any())


@pytest.mark.parametrize("engine", ENGINES)
def test_invalid_vertices_remove_their_triangles(engine):
    pos = grid(5, 5, spacing=4.0)
    valid = torch.ones(1, 1, 5, 5, dtype=torch.bool)
    valid[0, 0, 2, 2] = False  # the centre vertex: its six triangles go
    _, _, mask = raster(pos, (17, 17), valid=valid, engine=engine)
    xs, ys = sample_points((17, 17))
    fx, fy = xs - 8, ys - 8  # relative to the removed vertex
    # The hexagon of the six triangles touching (8, 8): |dx|, |dy| < 4 and not in the two
    # corners cut off by the diagonals of cells (1,1) and (2,2) (the lower-left/upper-right
    # triangles of those cells do not touch the vertex).
    in_cell = (fx.abs() < 4 - 1e-6) & (fy.abs() < 4 - 1e-6)
    far_corner = ((fx < 0) & (fy < 0) & (fx + fy < -4 + 1e-6)) | (
        (fx > 0) & (fy > 0) & (fx + fy > 4 - 1e-6))
    hexagon = in_cell & ~far_corner
    assert int(hexagon.sum()) > 20
    assert not bool(mask[0, 0][hexagon].any())
    assert bool(mask[0, 0][~hexagon].all())


@pytest.mark.parametrize("engine", ENGINES)
def test_degenerate_and_non_finite_vertices_draw_nothing(engine):
    pos = torch.zeros(1, 2, 3, 3, dtype=torch.float64) + 1.0  # every cell collapsed
    _, _, mask = raster(pos, (4, 4), engine=engine)
    assert not bool(mask.any())
    pos = grid(3, 3, spacing=2.0)
    pos[0, 0, 1, 1] = float("nan")
    pos[0, 1, 0, 0] = float("inf")
    # Cell (1, 1)'s second triangle (v11, v10, v01) is the only one touching neither the
    # centre vertex nor the corner: it covers x + y >= 6 in [2, 4]^2.
    xs, ys = sample_points((5, 5))
    expect = (xs >= 2) & (ys >= 2) & (xs + ys >= 6)
    for valid in (torch.isfinite(pos).all(1, keepdim=True), None):  # flagged or not
        attr, w, mask = raster(pos, (5, 5), valid=valid, engine=engine)
        assert not bool(torch.isnan(attr).any()) and not bool(torch.isnan(w).any())
        assert torch.equal(mask[0, 0], expect)


@pytest.mark.parametrize("engine", ENGINES)
def test_off_screen_and_huge_triangles_are_clipped(engine):
    pos = grid(3, 3, spacing=1e4, offset=(-5e3, -5e3))
    attr, _, mask = raster(pos, (6, 7), engine=engine)
    assert bool(mask.all())
    xs, ys = sample_points((6, 7))
    torch.testing.assert_close(attr[0, 0], xs, atol=1e-6, rtol=0)
    _, _, mask = raster(grid(3, 3, offset=(100.0, 100.0)), (6, 7), engine=engine)
    assert not bool(mask.any())


@pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba not installed")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_engines_agree(dtype):
    pos = smooth_warp(20, 22, amplitude=3.0, seed=4).to(dtype)  # strong warp: folds
    gen = torch.Generator().manual_seed(9)
    weight = (0.5 + torch.rand(1, 1, 20, 22, generator=gen, dtype=torch.float64)).to(dtype)
    valid = torch.rand(1, 1, 20, 22, generator=gen) > 0.05
    attributes = torch.cat([pos, weight], 1)
    out_t = raster(pos, (40, 44), weight, valid, attributes, engine="torch")
    out_n = raster(pos, (40, 44), weight, valid, attributes, engine="numba")
    ties = (out_t[2] != out_n[2]).sum()
    assert int(ties) <= 2, f"{int(ties)} samples covered by one engine only"
    both = out_t[2] & out_n[2]
    diff = (out_t[0] - out_n[0]).abs()[both.expand_as(out_t[0])]
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert float((diff > tol).float().mean()) < 2e-3  # exact ties may pick either surface


def test_rasteriser_gradient_flows_to_attributes():
    pos = smooth_warp(4, 4, amplitude=0.3, seed=1)
    attributes = torch.rand(1, 2, 4, 4, dtype=torch.float64, requires_grad=True)
    weight = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    valid = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    front = torch.ones(1, dtype=torch.float64)

    def f(a):
        return rasterize_grid_mesh(pos, weight, valid, a, (8, 8), front, engine="torch")[0]

    assert torch.autograd.gradcheck(f, (attributes,), eps=1e-6, atol=1e-6)


def test_diagonal_rule_is_one_rule_in_every_engine():
    """``cell_diagonals`` (torch, every device) and the compiled kernels' per-cell copies
    (the mesh's and the splat's wall triangles; numba's per-file cache does not follow a
    change in another file's function, so each kernel file has its own) choose the same
    diagonal for every pattern of corner heights and validity, ties included."""
    heights = (0.0, 0.25, 0.5, 1.0)
    for values in itertools.product(heights, repeat=4):
        for valid in itertools.product((True, False), repeat=4):
            d = torch.tensor(values, dtype=torch.float64).reshape(1, 1, 2, 2)
            ok = torch.tensor(valid).reshape(1, 1, 2, 2)
            want = bool(cell_diagonals(d, ok)[0, 0, 0])
            args = (*values, *valid)
            for module in (mesh_cpu, splat_cpu):
                rule = getattr(module._split_along_ad, "py_func", module._split_along_ad)
                assert rule(*args) == want, (module.__name__, values, valid)


def random_soup(seed, count=40, images=3, size=(23, 19)):
    gen = torch.Generator().manual_seed(seed)
    centre = torch.rand(count, 1, 2, generator=gen, dtype=torch.float64) * torch.tensor(
        [size[1] + 4.0, size[0] + 4.0], dtype=torch.float64) - 2
    xy = centre + (torch.rand(count, 3, 2, generator=gen, dtype=torch.float64) - 0.5) * 12
    nearness = torch.rand(count, 3, generator=gen, dtype=torch.float64) + 0.5
    image = torch.randint(0, images, (count,), generator=gen)
    return xy[..., 0], xy[..., 1], nearness, image


def edge_functions(px, py, x, y):
    """``(N, S)`` barycentrics of samples ``(x, y)`` ``(S,)`` in every triangle, by the signed
    sub-areas (either orientation)."""
    def cross(a, b):
        return (px[:, b, None] - px[:, a, None]) * (y[None] - py[:, a, None]) - (
            x[None] - px[:, a, None]) * (py[:, b, None] - py[:, a, None])
    area = (px[:, 1] - px[:, 0]) * (py[:, 2] - py[:, 0]) - (px[:, 2] - px[:, 0]) * (
        py[:, 1] - py[:, 0])
    return torch.stack([cross(1, 2), cross(2, 0), cross(0, 1)], -1) / area[:, None, None]


@pytest.mark.parametrize("seed", range(3))
def test_triangle_soup_matches_a_brute_force_z_buffer(seed):
    """Away from edges (1e-3 grid units), coverage, winner and barycentrics are those of a
    brute-force z-buffer over every (triangle, sample) pair, both orientations drawn."""
    size, images = (23, 19), 3
    px, py, nearness, image = random_soup(seed, images=images, size=size)
    sample, tri, bary = rasterize_triangles(px, py, nearness, size, image=image, images=images)
    ys, xs = torch.meshgrid(torch.arange(size[0], dtype=torch.float64),
                            torch.arange(size[1], dtype=torch.float64), indexing="ij")
    lam = edge_functions(px, py, xs.reshape(-1), ys.reshape(-1))  # (N, S, 3)
    inside = lam.amin(-1) > 1e-3
    margin = lam.amin(-1).abs() > 1e-3
    key = torch.where(inside, (lam * nearness[:, None]).sum(-1), -torch.inf)  # (N, S)
    covered = torch.zeros(images, size[0] * size[1], dtype=torch.bool)
    covered[image[:, None].expand_as(inside)[inside], inside.nonzero()[:, 1]] = True
    got = torch.zeros(images * size[0] * size[1], dtype=torch.bool)
    got[sample] = True
    sure = torch.zeros(images, size[0] * size[1], dtype=torch.bool)
    sure.index_put_((image[:, None].expand_as(margin)[~margin], (~margin).nonzero()[:, 1]),
                    torch.tensor(True))
    sure = ~sure.reshape(-1)  # no triangle edge within the margin of the sample
    assert torch.equal(got[sure], covered.reshape(-1)[sure])
    for s, t, b in zip(sample.tolist(), tri.tolist(), bary, strict=True):
        if not sure[s]:
            continue
        img, pix = divmod(s, size[0] * size[1])
        mine = key[:, pix].masked_fill(image != img, -torch.inf)
        assert int(mine.argmax()) == t
        torch.testing.assert_close(b, lam[t, pix], rtol=0, atol=1e-9)


def test_triangle_soup_winners_do_not_depend_on_chunks(monkeypatch):
    """Chunking bounds memory only: one triangle per chunk gives the same winners, ties
    included (equal nearness everywhere)."""
    px, py, _, image = random_soup(7, count=60)
    ties = torch.ones(60, 3, dtype=torch.float64)
    want = rasterize_triangles(px, py, ties, (23, 19), image=image, images=3)
    for chunk in (1, 37):
        monkeypatch.setattr(raster_ops, "_CHUNK_SAMPLES", chunk)
        got = rasterize_triangles(px, py, ties, (23, 19), image=image, images=3)
        assert all(torch.equal(a, b) for a, b in zip(want, got, strict=True))


def test_triangle_soup_orientation_and_closed_fans():
    """Orientation +1 / -1 keeps one winding, 0 both; a closed fan whose edges run through
    sample centres covers every sample of its hull with no crack, reproducing x and y."""
    # eight triangles around (2, 2) over the square [0, 4]^2, alternately wound
    ring = [(0, 0), (2, 0), (4, 0), (4, 2), (4, 4), (2, 4), (0, 4), (0, 2)]
    tris = [((2, 2), ring[k], ring[(k + 1) % 8]) for k in range(8)]
    tris = [t if k % 2 == 0 else (t[0], t[2], t[1]) for k, t in enumerate(tris)]
    xy = torch.tensor(tris, dtype=torch.float64)
    px, py = xy[..., 0], xy[..., 1]
    near = torch.ones(8, 3, dtype=torch.float64)
    sample, tri, bary = rasterize_triangles(px, py, near, (5, 5))
    assert sample.tolist() == list(range(25))
    torch.testing.assert_close((bary * px[tri]).sum(1), (sample % 5).double())
    torch.testing.assert_close((bary * py[tri]).sum(1), (sample // 5).double())
    area = (px[:, 1] - px[:, 0]) * (py[:, 2] - py[:, 0]) - (px[:, 2] - px[:, 0]) * (
        py[:, 1] - py[:, 0])
    for orientation in (1, -1):
        _, tri, _ = rasterize_triangles(px, py, near, (5, 5), orientation=orientation)
        assert bool((area[tri] * orientation > 0).all())
    degenerate = torch.tensor([[0.0, 2.0, 4.0]], dtype=torch.float64)
    assert rasterize_triangles(degenerate, degenerate, near[:1], (5, 5))[0].numel() == 0

