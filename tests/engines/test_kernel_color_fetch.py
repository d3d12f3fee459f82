"""The compiled kernels' own colour fetch (the ``color_batch`` stage of ``"mesh"``, whose
kernel fetches as it writes each pixel, ``render_mesh(..., color=...)``, of ``"splat"``,
whose kernel fetches in its output pass, ``render_splat(..., color=...)``, and of
``"raymarch"``, which fetches at each hit, ``raymarch_cpu.march(..., color=...)``) against
``grid_sample`` on the same kernel's sampling grid (the stage forced to torch): the same
colour to rounding, and the same visibility bit for bit, over the cases it meets: float32
and float64, one to five channels, a colour shared by a batch of cameras or one per view,
texture masks, lateral offsets (mesh), views that reach the texture's border texels (where
the bilinear footprint is clamped) and views from behind, magnified and minified,
hypothesis-drawn cameras, one view split between threads or not.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import reliefops as ro
from reliefops import engines
from reliefops.engines import _threads, mesh_cpu
from tests.scenes import SCENES, orbit_camera, scene, stack_cameras

pytestmark = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")

# the methods whose compiled kernel fetches the colour itself at any batch
METHODS = ["mesh", "splat", "raymarch"]

# grid_sample reads a grid rounded to the colour's dtype, the kernel the float64 texel: the
# float32 grid moves grid_sample's point by up to W 2^-24 texels (W <= 36 here), times a
# colour step of up to 4 per texel, plus the float32 rounding of the weighted sum
ATOL = {torch.float32: 2e-5, torch.float64: 1e-12}


def _one(cam: ro.Camera, index: int) -> ro.Camera:
    return ro.Camera(cam.K[index:index + 1], cam.R[index:index + 1], cam.t[index:index + 1],
                     cam.size)


def _renders(tex, frame, cam, method="mesh", **options):
    """(the kernel's fetch, grid_sample on the kernel's grid)"""
    with engines.forced("compiled", stages=("visibility", "color_batch")):
        fused = ro.render(tex, frame, cam, method=method, **options)
    with engines.forced("compiled", stages=("visibility",)), \
            engines.forced("torch", stages=("color_batch",)):
        sampled = ro.render(tex, frame, cam, method=method, **options)
    return fused, sampled


def _assert_same_render(fused, sampled, dtype):
    assert fused.color.dtype == sampled.color.dtype == dtype
    assert fused.color.shape == sampled.color.shape
    assert fused.color.is_contiguous()
    assert torch.equal(fused.mask, sampled.mask)
    assert torch.equal(fused.depth, sampled.depth)
    assert torch.equal(fused.coords.nan_to_num(-7.0), sampled.coords.nan_to_num(-7.0))
    torch.testing.assert_close(fused.color, sampled.color, atol=ATOL[dtype], rtol=0)
    # empty pixels fetch exactly 0
    assert torch.all(fused.color.masked_select(~fused.mask.expand_as(fused.color)) == 0)


def _with_color(tex, channels, seed, dtype, batch=1, mask=None):
    generator = torch.Generator().manual_seed(seed)
    height, width = tex.size
    color = torch.rand(batch, channels, height, width, generator=generator,
                       dtype=torch.float64) * 4.0 - 2.0
    return ro.ReliefTexture(color.to(dtype), tex.displacement.expand(batch, -1, -1, -1)
                            .to(dtype).contiguous(), mask=mask)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", SCENES)
def test_the_kernels_fetch_is_grid_samples_on_every_scene(name, dtype, method):
    world = scene(name, size=24 if method == "mesh" else 20, magnification=1.6)
    tex = _with_color(world.tex, 3, seed=1, dtype=dtype)
    fused, sampled = _renders(tex, world.frame.to(dtype=dtype), world.cam.to(dtype=dtype),
                              method=method)
    assert fused.mask.any()
    _assert_same_render(fused, sampled, dtype)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("channels", [1, 2, 5])
@pytest.mark.parametrize("per_view", [False, True])
@pytest.mark.parametrize("side", ["front", "back"])
def test_channels_batches_and_sides(channels, per_view, side, method):
    world = scene("bumps", size=20, magnification=0.7)  # minified: several texels per pixel
    cams = stack_cameras([_one(world.cam, 0), _one(world.cam, 1), _one(world.cam, 0)])
    tex = _with_color(world.tex, channels, seed=channels, dtype=torch.float32,
                      batch=3 if per_view else 1)
    fused, sampled = _renders(tex, world.frame, cams, method=method, side=side)
    _assert_same_render(fused, sampled, torch.float32)


@pytest.mark.parametrize("method", METHODS)
def test_masked_textures_and_lateral_offsets(method):
    world = scene("steps", size=24, magnification=2.0)
    generator = torch.Generator().manual_seed(3)
    mask = torch.rand(1, 1, 24, 24, generator=generator) > 0.2
    tex = _with_color(world.tex, 3, seed=4, dtype=torch.float64, mask=mask)
    offset = (torch.rand(1, 2, 24, 24, generator=generator, dtype=torch.float64) - 0.5) * 0.4
    if method == "mesh":  # (the ray-march has no lateral offsets: it marches the mask alone)
        tex = ro.ReliefTexture(tex.color, tex.displacement, mask=mask, offset=offset)
    fused, sampled = _renders(tex, world.frame, world.cam, method=method)
    assert fused.mask.any() and not fused.mask.all()
    _assert_same_render(fused, sampled, torch.float64)


@pytest.mark.parametrize("method", METHODS)
def test_views_onto_the_border_texels_clamp_the_footprint(method):
    """A head-on view of a 6x6 texture magnified about 4x, the whole quad in view: the
    pixels between the quad's edge and the outermost texel centres read those texels alone
    (the footprint clamped, as grid_sample's zero padding with the grid clamped to the
    centres), and the kernel agrees there too."""
    tex = _with_color(ro.ReliefTexture(torch.zeros(1, 1, 6, 6), torch.zeros(1, 1, 6, 6)), 3,
                      seed=5, dtype=torch.float64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (1.0, 1.0),
                                     height_scale=0.1)
    K = torch.tensor([[25.0, 0, 15.5], [0, 25.0, 15.5], [0, 0, 1]], dtype=torch.float64)
    cam = ro.Camera.look_at([[0.0, 0.0, -1.0]], [[0.0, 0.0, 0.0]], [[0.0, -1.0, 0.0]],
                            K, (32, 32))
    fused, sampled = _renders(tex, frame, cam, method=method)
    u = fused.coords[:, 0][fused.mask[:, 0]]
    v = fused.coords[:, 1][fused.mask[:, 0]]
    # pixels beyond the border centres, on every side
    assert (u < 0.5).any() and (u > 5.5).any() and (v < 0.5).any() and (v > 5.5).any()
    _assert_same_render(fused, sampled, torch.float64)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("threads", [2, 3])
def test_one_view_split_between_threads_fetches_the_same_bits(monkeypatch, threads, method):
    monkeypatch.setattr(_threads, "SPLIT_MIN_PIXELS", 0)  # (the mesh kernel's rows)
    world = scene("tilted_rolled", size=24, magnification=1.5)
    tex = _with_color(world.tex, 3, seed=6, dtype=torch.float32)
    before = torch.get_num_threads()
    results = []
    try:
        for count in (1, threads):
            torch.set_num_threads(count)
            results.append(ro.render(tex, world.frame, _one(world.cam, 0), method=method))
    finally:
        torch.set_num_threads(before)
    one, split = results
    assert torch.equal(one.color, split.color)
    assert torch.equal(one.mask, split.mask)


@settings(max_examples=25, deadline=None)
@given(azimuth=st.floats(0, 360), elevation=st.floats(12, 89), distance=st.floats(0.9, 3.0),
       magnification=st.floats(0.4, 3.0), seed=st.integers(0, 2**16),
       method=st.sampled_from(METHODS))
def test_any_camera_fetches_what_grid_sample_fetches(azimuth, elevation, distance,
                                                     magnification, seed, method):
    world = scene("nonsquare", size=16)
    cam = orbit_camera(world.frame, world.tex.size, azimuth, elevation, distance,
                       magnification, max_size=64)
    tex = _with_color(world.tex, 3, seed=seed, dtype=torch.float32)
    try:
        fused, sampled = _renders(tex, world.frame, cam, method=method)
    except ValueError:  # the splat refuses a camera inside the relief volume
        assume(method != "splat")
        raise
    _assert_same_render(fused, sampled, torch.float32)


def test_splat_color_goes_alone():
    from reliefops.engines import splat_cpu

    disp = np.zeros((1, 4, 4), dtype=np.float32)
    with pytest.raises(ValueError, match=r"splat_cpu.render_splat: `color` must be given "
                                         r"alone.*but got one of them too"):
        splat_cpu.render_splat(disp, None, np.zeros((1, 4, 3)), np.zeros((1, 4)),
                               np.ones(1, dtype=bool), (4, 4), 1e-6, np.float32,
                               outputs=(np.zeros((1, 4, 4, 4), np.float32),
                                        np.zeros((1, 4, 4, 2), np.float32),
                                        np.zeros((1, 1, 4, 4), bool)),
                               color=np.zeros((1, 3, 4, 4), dtype=np.float32))


def test_color_goes_alone():
    disp = np.zeros((1, 4, 4), dtype=np.float32)
    coeffs = np.zeros((1, 4, 3))
    with pytest.raises(ValueError, match=r"mesh_cpu.render_mesh: `color` must be given "
                                         r"alone.*but got one of them too"):
        mesh_cpu.render_mesh(disp, None, coeffs, np.ones(1), (4, 4), 1e-6, np.float32,
                             touched=np.zeros((1, 4), dtype=np.int64),
                             color=np.zeros((1, 3, 4, 4), dtype=np.float32))
