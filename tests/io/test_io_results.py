"""Render results on disk: EXR with colour + A + Z, PNG/JPEG colour, 16-bit depth PNG."""

from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import reliefops as ro
from reliefops.io import (
    ReliefIOError,
    load_depth_png,
    load_render,
    read_image,
    save_cubemap,
    save_depth_png,
    save_render,
    write_image,
)
from reliefops.io.info import describe
from reliefops.types import CubeMap, RenderResult


def _result(batch=2, h=6, w=9, channels=3, extras=False):
    g = torch.Generator().manual_seed(1)
    mask = torch.rand(batch, 1, h, w, generator=g) > 0.4
    color = torch.rand(batch, channels, h, w, generator=g) * mask
    depth = torch.where(mask, 1 + torch.rand(batch, 1, h, w, generator=g), math.inf)
    coords = torch.where(mask, torch.rand(batch, 2, h, w, generator=g) * 16, math.nan)
    normal = face = None
    if extras:
        normal = torch.nn.functional.normalize(torch.randn(batch, 3, h, w, generator=g), dim=1)
        normal = normal * mask
        face = torch.where(mask, torch.randint(0, 6, (batch, 1, h, w), generator=g), -1)
    return RenderResult(color, depth, mask, coords, normal, face)


def test_render_exr_channels_and_round_trip(tmp_path):
    result = _result(extras=True)
    path = save_render(tmp_path / "v.exr", result, index=1)
    spec = oiio.ImageInput.open(str(path)).spec()
    assert {"R", "G", "B", "A", "Z", "coords.u", "coords.v", "N.x", "face"} <= set(
        spec.channelnames)
    assert spec.alpha_channel >= 0 and spec.z_channel >= 0
    got = load_render(path)
    assert torch.equal(got.color, result.color[1:2])
    assert torch.equal(got.mask, result.mask[1:2])
    assert torch.equal(got.depth, result.depth[1:2])  # +inf stays +inf
    assert torch.equal(torch.isnan(got.coords), torch.isnan(result.coords[1:2]))
    assert torch.equal(torch.nan_to_num(got.coords), torch.nan_to_num(result.coords[1:2]))
    assert torch.equal(got.face, result.face[1:2])
    assert torch.equal(got.normal, result.normal[1:2])
    # Z is the camera depth seen by any EXR reader, A the mask.
    pixels = read_image(path)
    z = pixels[..., list(spec.channelnames).index("Z")]
    np.testing.assert_array_equal(z, result.depth[1, 0].numpy())


def test_render_exr_rgba_color_keeps_own_alpha(tmp_path):
    result = _result(batch=1, channels=4)
    got = load_render(save_render(tmp_path / "v.exr", result))
    assert torch.equal(got.color, result.color)


def test_render_png_jpeg_colour(tmp_path):
    result = _result(batch=1)
    png = read_image(save_render(tmp_path / "v.png", result), dtype=None)
    assert png.dtype == np.uint8 and png.shape == (6, 9, 3)
    expected = np.rint(result.color[0].permute(1, 2, 0).numpy().astype(np.float64) * 255)
    np.testing.assert_array_equal(png, expected)
    rgba = read_image(save_render(tmp_path / "a.png", result, alpha=True, bits=16), dtype=None)
    assert rgba.dtype == np.uint16 and rgba.shape[-1] == 4
    np.testing.assert_array_equal(rgba[..., 3] > 0, result.mask[0, 0].numpy())
    ramp = torch.linspace(0, 1, 32).expand(1, 3, 16, 32).contiguous()
    smooth = RenderResult(ramp, torch.ones(1, 1, 16, 32), torch.ones(1, 1, 16, 32, dtype=bool),
                          torch.zeros(1, 2, 16, 32))
    jpg = read_image(save_render(tmp_path / "v.jpg", smooth))
    assert jpg.shape == (16, 32, 3)
    assert np.abs(jpg - ramp[0].permute(1, 2, 0).numpy()).max() < 4 / 255


def test_save_render_errors(tmp_path):
    result = _result()
    with pytest.raises(ValueError, match=r"save_render: `path` must be an .exr, .png, .jpg or "
                                         r".tif file, but got '.*v\.bmp'"):
        save_render(tmp_path / "v.bmp", result)
    with pytest.raises(ValueError, match=r"`alpha` must be False for JPEG.*save a .png"):
        save_render(tmp_path / "v.jpg", result, alpha=True)
    with pytest.raises(ValueError, match=r"`index` must be a batch index in \[0, 2\), "
                                         r"but got 5"):
        save_render(tmp_path / "v.exr", result, index=5)
    with pytest.raises(ValueError, match=r"`bits` must be 8 or 16, but got 12"):
        save_render(tmp_path / "v.png", result, bits=12)
    with pytest.raises(TypeError, match=r"`result` must be a RenderResult, but got Tensor"):
        save_render(tmp_path / "v.exr", result.color)


def test_load_render_errors(tmp_path):
    plain = write_image(tmp_path / "plain.exr", np.zeros((3, 3, 3), np.float32))
    with pytest.raises(ReliefIOError, match=r"plain\.exr: has no A / Z channel, so it is not "
                                            r"a render file"):
        load_render(plain)
    with pytest.raises(ReliefIOError, match=r"gone\.exr: no such file"):
        load_render(tmp_path / "gone.exr")


def test_depth_png_scale_round_trip(tmp_path):
    result = _result(batch=1)
    path = save_depth_png(tmp_path / "z.png", result.depth, scale=1000)
    raw = read_image(path, dtype=None)
    assert raw.dtype == np.uint16 and raw.shape[-1] == 1
    finite = torch.isfinite(result.depth[0, 0]).numpy()
    np.testing.assert_array_equal(raw[..., 0][~finite], 0)
    np.testing.assert_array_equal(raw[..., 0][finite],
                                  np.rint(result.depth[0, 0].double().numpy()[finite] * 1000))
    back = load_depth_png(path, scale=1000)
    assert torch.equal(torch.isinf(back), torch.isinf(result.depth))
    err = (back - result.depth)[torch.isfinite(back)].abs().max()
    assert float(err) <= 0.5 / 1000 + 1e-7  # half a quantisation step


def test_depth_png_errors(tmp_path):
    z = torch.full((1, 1, 2, 2), 70.0)
    with pytest.raises(ValueError, match=r"save_depth_png: `scale` must be at most 936\.214 so "
                                         r"the largest depth 70 fits in 16 bits, but got 1000"):
        save_depth_png(tmp_path / "z.png", z, scale=1000)
    with pytest.raises(ValueError, match=r"`scale` must be at least 1000 so the smallest depth "
                                         r"0\.0005 does not round to 0"):
        save_depth_png(tmp_path / "z.png", torch.full((2, 2), 0.0005), scale=10)
    with pytest.raises(ValueError, match=r"`scale` must be a positive finite number.*but got -1"):
        save_depth_png(tmp_path / "z.png", z, scale=-1)
    with pytest.raises(ValueError, match=r"`depth` must be non-negative camera z"):
        save_depth_png(tmp_path / "z.png", -z, scale=1)
    with pytest.raises(ValueError, match=r"`depth` must be one depth image.*shape \(2, 1, 2, 2\)"):
        save_depth_png(tmp_path / "z.png", z.repeat(2, 1, 1, 1), scale=1)
    with pytest.raises(ValueError, match=r"`path` must be a .png or .tif file \(16-bit\)"):
        save_depth_png(tmp_path / "z.jpg", z, scale=1)
    eight = write_image(tmp_path / "eight.png", np.zeros((2, 2), np.uint8))
    with pytest.raises(ReliefIOError, match=r"eight\.png: is 1-channel uint8, not a 1-channel "
                                            r"16-bit depth image"):
        load_depth_png(eight)


def test_info_describes_render_and_relief(tmp_path):
    path = save_render(tmp_path / "v.exr", _result(batch=1))
    text = describe(path)
    assert "kind:     render" in text and "coverage:" in text and "depth Z:" in text
    with pytest.raises(ReliefIOError, match=r"none\.exr: no such file"):
        describe(tmp_path / "none.exr")


def test_info_describes_relief_object(tmp_path):
    from reliefops.app.demo import demo_object
    from reliefops.io import save_object

    text = describe(save_object(tmp_path / "o.exr", demo_object(8)))
    assert "kind:     relief object: six faces + box" in text and "box:" in text


def test_info_depth_png_in_scene_units_and_not_a_cube_map(tmp_path):
    # 6 x 8 is 4:3, the aspect ratio of a horizontal cross: it must still read as depth.
    z = torch.full((1, 1, 6, 8), 1.25)
    z[..., 0, 0] = math.inf
    z[..., 3, 5] = 2.5
    path = save_depth_png(tmp_path / "z.png", z, scale=10000)
    text = describe(path)
    assert "cube map" not in text
    assert "kind:     depth image: 16-bit camera z x 10000" in text
    assert "depth:    [1.25, 2.5] scene units" in text
    assert f"coverage: {100 * 47 / 48:.1f} %" in text
    # The scale read back from the file is what load_depth_png needs.
    assert load_depth_png(path, scale=10000)[0, 0, 3, 5].item() == pytest.approx(2.5)


@pytest.mark.parametrize("suffix", [".png", ".exr"])
def test_info_4_by_3_render_is_an_image_not_a_cube_map(tmp_path, suffix):
    # A render that fills its 48 x 36 view: the cross's empty cells are not empty.
    h, w = 36, 48
    result = RenderResult(torch.full((1, 3, h, w), 0.5), torch.ones(1, 1, h, w),
                          torch.ones(1, 1, h, w, dtype=torch.bool),
                          torch.zeros(1, 2, h, w))
    text = describe(save_render(tmp_path / f"v{suffix}", result))
    assert "cube map" not in text


@pytest.mark.parametrize("layout, name", [("hcross", "horizontal"), ("vcross", "vertical")])
def test_info_cube_map_cross_is_detected(tmp_path, layout, name):
    g = torch.Generator().manual_seed(3)
    env = CubeMap(0.1 + 0.9 * torch.rand(1, 6, 3, 8, 8, generator=g))
    path = save_cubemap(tmp_path / f"env_{layout}.png", env, layout=layout)
    path = path[0] if isinstance(path, list) else path
    assert f"loads as a cube map in a {name} cross" in describe(path)


def test_an_antialiased_render_saves_its_coverage_as_alpha_and_its_mask_beside(tmp_path):
    tex = ro.ReliefTexture(torch.rand(1, 3, 16, 16), torch.rand(1, 1, 16, 16) * 0.5)
    frame = ro.ReliefFrame.from_quad([0.0, 0.0, 0.0], (1.0, 1.0), 0.2)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 15.5], [0, 0, 1]])
    cam = ro.Camera.look_at([0.2, -0.3, -2.0], [0.0, 0, 0], [0.0, -1, 0], K, (32, 32))
    result = ro.render(tex, frame, cam, samples=4)
    assert bool(((result.coverage > 0) & (result.coverage < 1)).any())
    loaded = load_render(save_render(tmp_path / "aa.exr", result))
    assert torch.equal(loaded.coverage, result.coverage)
    assert torch.equal(loaded.mask, result.mask)
    assert torch.equal(loaded.color, result.color)
    # A point-sampled render keeps the old layout: A is the mask, no coverage.
    plain = ro.render(tex, frame, cam)
    loaded = load_render(save_render(tmp_path / "plain.exr", plain))
    assert loaded.coverage is None and torch.equal(loaded.mask, plain.mask)
    channels = oiio.ImageInput.open(str(tmp_path / "plain.exr"))
    assert "mask" not in channels.spec().channelnames
    channels.close()
