"""The ray-march's own colour fetch at each hit (``raymarch_cpu.march(..., color=...)``, the
``color_batch`` stage of ``"raymarch"``) against ``grid_sample`` on the same kernel's
sampling grid (the stage forced to torch): the same colour to rounding, the same
visibility bit for bit, over float32 and float64, one to five channels, a colour shared by
a batch of cameras or one per view, texture masks, views onto the border texels, views
from behind, hypothesis-drawn cameras, and one view's rays split between threads.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import reliefops as ro
from reliefops.engines import raymarch_cpu
from tests.engines.test_mesh_color_fetch import _assert_same_render, _one, _renders, _with_color
from tests.scenes import SCENES, orbit_camera, scene, stack_cameras

pytestmark = pytest.mark.skipif(not ro.engines.select("visibility", device="cpu",
                                                      method="raymarch").compiled,
                                reason="numba is not installed")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", SCENES)
def test_the_fetch_at_each_hit_is_grid_samples_on_every_scene(name, dtype):
    world = scene(name, size=20, magnification=1.6)
    tex = _with_color(world.tex, 3, seed=1, dtype=dtype)
    fused, sampled = _renders(tex, world.frame.to(dtype=dtype), world.cam.to(dtype=dtype),
                              method="raymarch")
    assert fused.mask.any()
    _assert_same_render(fused, sampled, dtype)


@pytest.mark.parametrize("channels", [1, 2, 5])
@pytest.mark.parametrize("per_view", [False, True])
@pytest.mark.parametrize("side", ["front", "back"])
def test_channels_batches_and_sides(channels, per_view, side):
    world = scene("bumps", size=16, magnification=0.7)  # minified: several texels per pixel
    cams = stack_cameras([_one(world.cam, 0), _one(world.cam, 1), _one(world.cam, 0)])
    tex = _with_color(world.tex, channels, seed=channels, dtype=torch.float32,
                      batch=3 if per_view else 1)
    fused, sampled = _renders(tex, world.frame, cams, method="raymarch", side=side)
    _assert_same_render(fused, sampled, torch.float32)


def test_masked_textures():
    world = scene("steps", size=20, magnification=2.0)
    generator = torch.Generator().manual_seed(3)
    mask = torch.rand(1, 1, 20, 20, generator=generator) > 0.2
    tex = _with_color(world.tex, 3, seed=4, dtype=torch.float64, mask=mask)
    fused, sampled = _renders(tex, world.frame, world.cam, method="raymarch")
    assert fused.mask.any() and not fused.mask.all()
    _assert_same_render(fused, sampled, torch.float64)


def test_views_onto_the_border_texels_clamp_the_footprint():
    """A head-on view of a 6x6 texture magnified about 4x: the pixels between the quad's
    edge and the outermost texel centres read those texels alone, as grid_sample does on
    the grid clamped to the centres."""
    tex = _with_color(ro.ReliefTexture(torch.zeros(1, 1, 6, 6), torch.zeros(1, 1, 6, 6)), 3,
                      seed=5, dtype=torch.float64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (1.0, 1.0),
                                     height_scale=0.1)
    K = torch.tensor([[25.0, 0, 15.5], [0, 25.0, 15.5], [0, 0, 1]], dtype=torch.float64)
    cam = ro.Camera.look_at([[0.0, 0.0, -1.0]], [[0.0, 0.0, 0.0]], [[0.0, -1.0, 0.0]],
                            K, (32, 32))
    fused, sampled = _renders(tex, frame, cam, method="raymarch")
    u = fused.coords[:, 0][fused.mask[:, 0]]
    v = fused.coords[:, 1][fused.mask[:, 0]]
    assert (u < 0.5).any() and (u > 5.5).any() and (v < 0.5).any() and (v > 5.5).any()
    _assert_same_render(fused, sampled, torch.float64)


@pytest.mark.parametrize("threads", [2, 3])
def test_one_view_split_between_threads_fetches_the_same_bits(threads):
    world = scene("tilted_rolled", size=20, magnification=1.5)
    tex = _with_color(world.tex, 3, seed=6, dtype=torch.float32)
    before = torch.get_num_threads()
    results = []
    try:
        for count in (1, threads):
            torch.set_num_threads(count)
            results.append(ro.render(tex, world.frame, _one(world.cam, 0), method="raymarch"))
    finally:
        torch.set_num_threads(before)
    one, split = results
    assert torch.equal(one.color, split.color)
    assert torch.equal(one.mask, split.mask)


@settings(max_examples=20, deadline=None)
@given(azimuth=st.floats(0, 360), elevation=st.floats(12, 89), distance=st.floats(0.9, 3.0),
       magnification=st.floats(0.4, 3.0), seed=st.integers(0, 2**16))
def test_any_camera_fetches_what_grid_sample_fetches(azimuth, elevation, distance,
                                                     magnification, seed):
    world = scene("nonsquare", size=12)
    cam = orbit_camera(world.frame, world.tex.size, azimuth, elevation, distance,
                       magnification, max_size=48)
    tex = _with_color(world.tex, 3, seed=seed, dtype=torch.float32)
    fused, sampled = _renders(tex, world.frame, cam, method="raymarch")
    _assert_same_render(fused, sampled, torch.float32)


def test_march_returns_the_fetch_only_when_asked():
    """``march`` hands back four arrays, five with ``color``; its coordinates where nothing
    is hit are ``empty_coords`` (0, the reference's, or NaN, the public convention)."""
    disp = np.zeros((1, 4, 4))
    eye = np.array([[2.0, 2.0, 3.0]])
    delta = np.array([[[0.0, 5.0], [0.0, 0.0], [-1.0, 0.0]]])  # down onto the quad; away
    t_enter, t_exit, live = raymarch_cpu.clip_to_box(eye, delta, (4, 4), 1e-4,
                                                     np.array([True]))
    fractions = np.linspace(0.0, 1.0, 17)
    args = (disp, None, eye, delta, t_enter, t_exit, live, fractions, 1.0, 24, np.float64)
    plain = raymarch_cpu.march(*args)
    assert len(plain) == 4 and plain[0][0, 0, 1] == 0.0
    color = np.arange(48.0).reshape(1, 3, 4, 4)
    coords, depth, _, mask, fetched = raymarch_cpu.march(*args, color=color,
                                                         empty_coords=np.nan)
    assert mask[0].tolist() == [True, False]
    assert np.isnan(coords[0, :, 1]).all() and np.isinf(depth[0, 1])
    # the hit at texel (2, 2): the four texels around it, equally
    np.testing.assert_allclose(fetched[0, :, 0], color[0, :, 1:3, 1:3].mean(axis=(1, 2)))
    assert (fetched[0, :, 1] == 0).all()
