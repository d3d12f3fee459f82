"""The mesh kernel's single-sample pass against drawing those cells cell by cell.

At 1-2x magnification nearly every cell whose box holds a sample holds exactly one; the
kernel z-tests those from fragments computed in one branch-free, vectorised pass over the
row (``mesh_cpu._single_sample``) instead of the sample-by-sample path every other cell
takes.  With ``mesh_cpu.SINGLE_SAMPLE_PASS`` off the kernel draws them by that path, so
the two renders must agree over the cases the kernel meets: both frame handednesses, front
and back, masks, lateral offsets, float32 and float64, magnifications where one sample per
box is the rule and where it is rare, close and grazing cameras, a camera inside the relief
volume (triangles clipped at the near plane), views split between threads.

The pass keeps the second triangle's fragment only where its ``1/z`` is strictly larger (as
drawing the two in turn does) and values computed by the same expressions, so the renders
agree bit for bit; the single-sample cells are z-tested before the row's other cells, so an
exact tie of ``1/z`` between two cells may go the other way (the same pixels, attributes
within the rasteriser's edge tolerance), which the assertions allow on a few pixels only.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, reject, settings
from hypothesis import strategies as st

import reliefops as ro
from reliefops.engines import _threads, mesh_cpu
from reliefops.ops.projection import relief_projection
from tests.relations import orbit_world, relation_world, swap_uv, to_dtype
from tests.scenes import orbit_camera

pytestmark = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")


def _both(monkeypatch, render):
    """``render()`` with the single-sample pass and without it."""
    monkeypatch.setattr(mesh_cpu, "SINGLE_SAMPLE_PASS", True)
    with_pass = render()
    monkeypatch.setattr(mesh_cpu, "SINGLE_SAMPLE_PASS", False)
    cell_by_cell = render()
    monkeypatch.setattr(mesh_cpu, "SINGLE_SAMPLE_PASS", True)
    return with_pass, cell_by_cell


def _assert_agree(with_pass, cell_by_cell, label):
    """The same pixels; the same bits but at exact ties between cells (at most 0.5 % of the
    drawn pixels, their attributes within the edge tolerance)."""
    assert torch.equal(with_pass.mask, cell_by_cell.mask), label
    drawn = with_pass.mask[:, 0]
    differs = torch.zeros_like(drawn)
    for name in ("color", "depth", "coords"):
        a, b = getattr(with_pass, name), getattr(cell_by_cell, name)
        differs |= (a.nan_to_num() != b.nan_to_num()).any(1)
    assert int(differs.sum()) <= max(2, int(0.005 * int(drawn.sum()))), (label, int(differs.sum()))
    if differs.any():
        gap = (with_pass.coords - cell_by_cell.coords).abs().amax(1)[drawn]
        assert float(gap.max()) < 1e-4, label
        depth_gap = ((with_pass.depth - cell_by_cell.depth).abs()
                     / cell_by_cell.depth)[:, 0][drawn]
        assert float(depth_gap.max()) < 1e-5, label


def _cells_by_samples(tex, frame, cam):
    """``(cells whose box holds one sample, cells whose box holds any)`` of the texel-centre
    grid (the border ring left out), the boxes bounded as the kernel bounds them."""
    view = relief_projection(*(x.detach().double().numpy() for x in (
        frame.origin, frame.u_axis, frame.v_axis, frame.height, cam.K, cam.R, cam.t)),
        tex.size)
    coeffs = view.coeffs[0]
    height, width = tex.size
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    d = tex.displacement[0, 0].double().numpy()
    h = (coeffs[0] + u[..., None] * coeffs[1] + v[..., None] * coeffs[2]
         + d[..., None] * coeffs[3])
    x, y = h[..., 0] / h[..., 2], h[..., 1] / h[..., 2]
    corners_x = np.stack([x[:-1, :-1], x[:-1, 1:], x[1:, :-1], x[1:, 1:]])
    corners_y = np.stack([y[:-1, :-1], y[:-1, 1:], y[1:, :-1], y[1:, 1:]])
    ho, wo = cam.size

    def samples(lo, hi, size):
        first = np.maximum(np.ceil(np.maximum(lo - 1e-4, -1.0)), 0)
        last = np.minimum(np.floor(np.minimum(hi + 1e-4, size + 1.0)), size - 1)
        return np.maximum(last - first + 1, 0)

    count = (samples(corners_y.min(0), corners_y.max(0), ho)
             * samples(corners_x.min(0), corners_x.max(0), wo))
    return int((count == 1).sum()), int((count > 0).sum())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("handedness", ["left", "right"])
@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("mask", [False, True])
def test_the_pass_draws_what_cell_by_cell_draws(monkeypatch, dtype, handedness, side, mask):
    world = relation_world(side=side, mask=mask, size=(20, 28))
    if handedness == "right":
        world = swap_uv(world)
    world = to_dtype(world, dtype)

    def render():
        return ro.render(world.tex, world.frame, world.cam, method="mesh", side=side)

    _assert_agree(*_both(monkeypatch, render), (dtype, handedness, side, mask))


@pytest.mark.parametrize(("magnification", "share"),
                         [(0.4, (0.9, 1.0)), (1.0, (0.3, 0.7)), (1.7, (0.0, 0.1)),
                          (6.0, (0.0, 0.1))])
def test_the_pass_at_every_magnification(monkeypatch, magnification, share):
    """The share of the cells with a sample that the pass draws: all of them at 0.4 pixels
    per texel, about half at 1 (on this steep relief), next to none from 1.7 up (the pass
    then has nothing to do and the other paths draw the view)."""
    world = relation_world(size=(20, 28))
    cam = orbit_camera(world.frame, (20, 28), 35.0, 50.0, 2.2, magnification=magnification,
                       max_size=200)
    single, sampled = _cells_by_samples(world.tex, world.frame, cam)
    assert share[0] * sampled <= single <= share[1] * sampled

    def render():
        return ro.render(world.tex, world.frame, cam, method="mesh")

    _assert_agree(*_both(monkeypatch, render), magnification)


def test_the_pass_with_lateral_offsets_and_a_camera_inside_the_relief(monkeypatch):
    world = relation_world(size=(20, 28))
    generator = torch.Generator().manual_seed(5)
    offset = 0.3 * (torch.rand(1, 2, 20, 28, generator=generator, dtype=torch.float64) - 0.5)
    tex = ro.ReliefTexture(world.tex.color, world.tex.displacement, offset=offset)
    # inside the relief volume, looking along the quad: vertices behind the camera
    frame = world.frame
    K = torch.tensor([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]], dtype=torch.float64)
    eye = (frame.origin[0] + 0.1 * frame.u_axis[0] + 0.4 * frame.v_axis[0]
           + 0.12 * frame.height[0])
    target = frame.origin[0] + 0.8 * frame.u_axis[0] + 0.5 * frame.v_axis[0]
    inside = ro.Camera.look_at(eye, target, -frame.v_axis[0], K, (60, 80))

    def render_offsets():
        return ro.render(tex, world.frame, world.cam, method="mesh")

    def render_inside():
        return ro.render(world.tex, world.frame, inside, method="mesh")

    _assert_agree(*_both(monkeypatch, render_offsets), "offsets")
    _assert_agree(*_both(monkeypatch, render_inside), "inside")


def test_the_pass_on_a_view_split_between_threads(monkeypatch):
    monkeypatch.setattr(_threads, "SPLIT_MIN_PIXELS", 0)
    world = relation_world(size=(20, 28))
    cam = orbit_camera(world.frame, (20, 28), 200.0, 30.0, 2.0, magnification=1.0)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        results = _both(monkeypatch, lambda: ro.render(world.tex, world.frame, cam,
                                                       method="mesh"))
    finally:
        torch.set_num_threads(before)
    _assert_agree(*results, "2 threads")


@settings(max_examples=30, deadline=None)
@given(azimuth=st.floats(0.0, 360.0), elevation=st.floats(5.0, 85.0),
       distance=st.floats(0.8, 3.0), magnification=st.floats(0.3, 3.0),
       roll=st.floats(0.0, 360.0), right_handed=st.booleans(), back=st.booleans())
def test_random_views_draw_what_cell_by_cell_draws(azimuth, elevation, distance,
                                                   magnification, roll, right_handed, back):
    try:
        world, cam, side = orbit_world((10, 12), azimuth, elevation, distance, magnification,
                                       right_handed, back, roll=roll)
    except ValueError:  # the relief box not wholly in front of the camera: no framing
        reject()
    renders = []
    for single_pass in (True, False):
        # (hypothesis runs the body many times: set and restore by hand, no fixture)
        mesh_cpu.SINGLE_SAMPLE_PASS = single_pass
        try:
            renders.append(ro.render(world.tex, world.frame, cam, method="mesh", side=side))
        finally:
            mesh_cpu.SINGLE_SAMPLE_PASS = True
    _assert_agree(*renders, (azimuth, elevation, distance, magnification, roll))


def test_the_benchmark_view_is_bit_identical(monkeypatch):
    """The benchmark scene (a 256x256 relief into a 256x256 view): bit for bit, all of it,
    and nearly every cell with a sample is a single-sample cell there."""
    v, u = torch.meshgrid(torch.linspace(0, 1, 96, dtype=torch.float64),
                          torch.linspace(0, 1, 96, dtype=torch.float64), indexing="ij")
    disp = (0.5 + 0.5 * torch.sin(9 * u) * torch.cos(7 * v))[None, None] * 0.8
    color = torch.stack([u, v, 0.5 + 0.5 * torch.sin(5 * u * v)])[None]
    tex = ro.ReliefTexture(color, disp)
    frame = ro.ReliefFrame.from_quad([0.0, 0.0, 0.0], (1.0, 1.0), height_scale=0.2)
    K = torch.tensor([[115.2, 0, 47.5], [0, 115.2, 47.5], [0, 0, 1]], dtype=torch.float64)
    cam = ro.Camera.look_at([[0.5, -0.6, -1.5]], [[0.0, 0.0, 0.0]], [[0.0, -1.0, 0.0]],
                            K, (96, 96))
    single, sampled = _cells_by_samples(tex, frame, cam)
    assert single > 0.9 * sampled > 3000
    with_pass, cell_by_cell = _both(monkeypatch, lambda: ro.render(tex, frame, cam,
                                                                   method="mesh"))
    assert int(with_pass.mask.sum()) > 2000
    for name in ("color", "depth", "coords", "mask"):
        a, b = getattr(with_pass, name), getattr(cell_by_cell, name)
        assert torch.equal(a.nan_to_num(), b.nan_to_num()), name
    assert np.isfinite(with_pass.depth[with_pass.mask].numpy()).all()
