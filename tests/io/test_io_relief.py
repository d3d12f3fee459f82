"""Relief textures on disk: the one-EXR format and colour + displacement + normal images."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from reliefops.io import (
    ReliefIOError,
    load_relief,
    load_relief_images,
    read_image,
    save_relief,
    write_image,
)
from reliefops.types import ReliefFrame, ReliefTexture


def _texture(h=11, w=17, channels=3, seed=0, normal=True, mask=True):
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(1, 3, h, w, generator=g), dim=1)
    return ReliefTexture(torch.rand(1, channels, h, w, generator=g),
                         torch.rand(1, 1, h, w, generator=g),
                         n if normal else None,
                         (torch.rand(1, 1, h, w, generator=g) > 0.3) if mask else None)


def _frame():
    rotation = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.3, 0.2], [0.3, 0.0, -0.1],
                                                     [-0.2, 0.1, 0.0]]))
    return ReliefFrame.from_quad(torch.tensor([0.1, -0.2, 0.3]), (1.3, 0.7), 0.123456789,
                                 rotation)


@pytest.mark.parametrize("channels", [1, 3, 4, 2])
def test_relief_round_trip_bit_exact(tmp_path, channels):
    tex = _texture(channels=channels)
    frame = _frame()
    path = save_relief(tmp_path / "r.exr", tex, frame)
    got, got_frame = load_relief(path)
    # Bit-exact: compare the raw float32 bit patterns, not values within a tolerance.
    assert torch.equal(got.displacement.view(torch.int32), tex.displacement.view(torch.int32))
    assert torch.equal(got.color, tex.color)
    assert torch.equal(got.normal, tex.normal)
    assert torch.equal(got.mask, tex.mask)
    for name in ("origin", "u_axis", "v_axis", "height"):
        assert torch.equal(getattr(got_frame, name), getattr(frame, name))


def test_relief_exr_layout_is_documented_channels_and_header(tmp_path):
    path = save_relief(tmp_path / "r.exr", _texture(), _frame())
    spec = oiio.ImageInput.open(str(path)).spec()
    assert set(spec.channelnames) == {"R", "G", "B", "displacement", "N.x", "N.y", "N.z",
                                      "mask"}
    assert spec.format == oiio.FLOAT
    assert spec.getattribute("compression") == "zip"
    assert spec.getattribute("reliefops:kind") == "relief"
    assert spec.getattribute("reliefops:physical_width") == pytest.approx(1.3, rel=1e-5)
    assert spec.getattribute("reliefops:physical_height") == pytest.approx(0.7, rel=1e-5)
    assert spec.getattribute("reliefops:height_scale") == pytest.approx(0.123456789, rel=1e-5)


def test_relief_float64_frame_exact_and_no_frame(tmp_path):
    frame = ReliefFrame(torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64),
                        torch.tensor([1 / 3, 0.0, 0.0], dtype=torch.float64),
                        torch.tensor([0.0, 2 / 7, 0.0], dtype=torch.float64),
                        torch.tensor([0.0, 0.0, -0.1], dtype=torch.float64))
    path = save_relief(tmp_path / "r.exr", _texture(normal=False, mask=False), frame)
    tex, got = load_relief(path, dtype=torch.float64)
    assert tex.normal is None and tex.mask is None and tex.dtype == torch.float64
    assert torch.equal(got.u_axis, frame.u_axis) and torch.equal(got.v_axis, frame.v_axis)
    _, none = load_relief(save_relief(tmp_path / "n.exr", _texture()))
    assert none is None


def test_save_relief_errors(tmp_path):
    tex = _texture()
    batch2 = ReliefTexture(tex.color.repeat(2, 1, 1, 1), tex.displacement.repeat(2, 1, 1, 1))
    with pytest.raises(ValueError, match=r"save_relief: `tex.color` must be a batch of 1.*"
                                         r"but got batch 2"):
        save_relief(tmp_path / "b.exr", batch2)
    with pytest.raises(ValueError, match=r"`path` must be an .exr file.*but got '.*r.png'"):
        save_relief(tmp_path / "r.png", tex)
    with pytest.raises(TypeError, match=r"`tex` must be a ReliefTexture, but got dict"):
        save_relief(tmp_path / "r.exr", {})
    with pytest.raises(ReliefIOError, match=r"missing_dir.*does not exist"):
        save_relief(tmp_path / "missing_dir" / "r.exr", tex)


def _write_exr(path, pixels, names):
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], oiio.FLOAT)
    spec.channelnames = tuple(names)
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.ascontiguousarray(pixels, dtype=np.float32))
    out.close()
    return path


def test_load_relief_errors(tmp_path):
    with pytest.raises(ReliefIOError, match=r"nothere\.exr: no such file"):
        load_relief(tmp_path / "nothere.exr")
    plain = write_image(tmp_path / "plain.exr", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ReliefIOError, match=r"plain\.exr: has no 'displacement' channel.*"
                                            r"load_relief_images"):
        load_relief(plain)
    no_color = _write_exr(tmp_path / "nc.exr", np.zeros((4, 4, 1)), ["displacement"])
    with pytest.raises(ReliefIOError, match=r"nc\.exr: has no colour channels"):
        load_relief(no_color)
    partial = _write_exr(tmp_path / "pn.exr", np.zeros((4, 4, 3)), ["Y", "displacement", "N.x"])
    with pytest.raises(ReliefIOError, match=r"pn\.exr: has an incomplete normal map: N\.x"):
        load_relief(partial)
    out_of_range = _write_exr(tmp_path / "oor.exr", np.full((4, 4, 2), 2.0), ["Y",
                                                                             "displacement"])
    with pytest.raises(ReliefIOError, match=r"oor\.exr: holds an invalid relief texture: "
                                            r"ReliefTexture: `displacement` must be in \[0, 1\]"):
        load_relief(out_of_range)
    data = save_relief(tmp_path / "full.exr", _texture(64, 64)).read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ReliefIOError, match=r"cut\.exr: truncated or corrupted pixel data"):
        load_relief(tmp_path / "cut.exr")
    bad_frame = tmp_path / "bf.exr"
    spec = oiio.ImageSpec(2, 2, 2, oiio.FLOAT)
    spec.channelnames = ("Y", "displacement")
    spec.attribute("reliefops:frame", "{not json")
    out = oiio.ImageOutput.create(str(bad_frame))
    out.open(str(bad_frame), spec)
    out.write_image(np.zeros((2, 2, 2), np.float32))
    out.close()
    with pytest.raises(ReliefIOError, match=r"bf\.exr: has a malformed 'reliefops:frame'"):
        load_relief(bad_frame)


def test_relief_images_8_and_16_bit_and_float(tmp_path):
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, size=(6, 8, 3)).astype(np.uint8)
    disp16 = rng.integers(0, 65536, size=(6, 8)).astype(np.uint16)
    write_image(tmp_path / "c.png", color)
    write_image(tmp_path / "d16.png", disp16)
    tex = load_relief_images(tmp_path / "c.png", tmp_path / "d16.png")
    np.testing.assert_array_equal(tex.displacement[0, 0].numpy(),
                                  (disp16 / 65535.0).astype(np.float32))
    np.testing.assert_array_equal(tex.color[0].permute(1, 2, 0).numpy(),
                                  (color / 255.0).astype(np.float32))
    gray_rgb = np.repeat(rng.integers(0, 256, size=(6, 8, 1)).astype(np.uint8), 3, axis=-1)
    write_image(tmp_path / "d8.tif", gray_rgb)
    tex8 = load_relief_images(tmp_path / "c.png", tmp_path / "d8.tif", invert=True)
    np.testing.assert_allclose(tex8.displacement[0, 0].numpy(), 1 - gray_rgb[..., 0] / 255.0,
                               atol=1e-7)
    dispf = rng.random((6, 8)).astype(np.float32)
    write_image(tmp_path / "df.exr", dispf)
    texf = load_relief_images(tmp_path / "c.png", tmp_path / "df.exr")
    assert torch.equal(texf.displacement[0, 0], torch.from_numpy(dispf))
    write_image(tmp_path / "dbig.exr", dispf * 10 + 3)
    texn = load_relief_images(tmp_path / "c.png", tmp_path / "dbig.exr", normalize=True)
    assert float(texn.displacement.min()) == 0.0 and float(texn.displacement.max()) == 1.0


def test_relief_images_normal_map_conventions(tmp_path):
    """``n = 2 rgb - 1`` in the tangent frame (green along +v_axis, DESIGN.md); "directx"
    negates green; both renormalised, exactly as ops.shading.decode_normal_map."""
    from reliefops.ops.shading import decode_normal_map

    write_image(tmp_path / "c.png", np.zeros((4, 4, 3), np.uint8))
    write_image(tmp_path / "d.png", np.zeros((4, 4), np.uint8))
    rgb = np.random.default_rng(5).random((4, 4, 3))
    rgb[0, 0] = (0.5, 1.0, 0.5)  # n = (0, 1, 0)
    write_image(tmp_path / "n.png", rgb, bits=16)
    gl = load_relief_images(tmp_path / "c.png", tmp_path / "d.png", tmp_path / "n.png")
    dx = load_relief_images(tmp_path / "c.png", tmp_path / "d.png", tmp_path / "n.png",
                            normal_convention="directx")
    torch.testing.assert_close(gl.normal[0, :, 0, 0], torch.tensor([0.0, 1.0, 0.0]),
                               atol=2e-5, rtol=0)
    torch.testing.assert_close(dx.normal[0, :, 0, 0], torch.tensor([0.0, -1.0, 0.0]),
                               atol=2e-5, rtol=0)
    stored = torch.from_numpy(read_image(tmp_path / "n.png", np.float64)).permute(2, 0, 1)[None]
    torch.testing.assert_close(gl.normal, decode_normal_map(stored).float())
    torch.testing.assert_close(gl.normal.norm(dim=1), torch.ones(1, 4, 4))


def test_relief_images_mask(tmp_path):
    write_image(tmp_path / "c.png", np.zeros((3, 3, 3), np.uint8))
    write_image(tmp_path / "d.png", np.zeros((3, 3), np.uint8))
    m = np.zeros((3, 3), np.uint8)
    m[1, 1] = 255
    write_image(tmp_path / "m.png", m)
    tex = load_relief_images(tmp_path / "c.png", tmp_path / "d.png", mask_path=tmp_path / "m.png")
    assert tex.mask.dtype == torch.bool and tex.mask.sum() == 1 and tex.mask[0, 0, 1, 1]


def test_relief_images_errors(tmp_path):
    write_image(tmp_path / "c.png", np.zeros((4, 6, 3), np.uint8))
    write_image(tmp_path / "small.png", np.zeros((4, 5), np.uint8))
    with pytest.raises(ReliefIOError, match=r"small\.png: is 5x4 but the colour image "
                                            r".*c\.png is 6x4"):
        load_relief_images(tmp_path / "c.png", tmp_path / "small.png")
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 1] = 7
    write_image(tmp_path / "rgb.png", rgb)
    with pytest.raises(ReliefIOError, match=r"rgb\.png: has 3 channels that differ.*"
                                            r"displacement_channel=0"):
        load_relief_images(tmp_path / "c.png", tmp_path / "rgb.png")
    tex = load_relief_images(tmp_path / "c.png", tmp_path / "rgb.png", displacement_channel=1)
    assert float(tex.displacement.max()) == pytest.approx(7 / 255)
    with pytest.raises(ReliefIOError, match=r"has 3 channel\(s\); displacement_channel=5"):
        load_relief_images(tmp_path / "c.png", tmp_path / "rgb.png", displacement_channel=5)
    write_image(tmp_path / "neg.exr", np.full((4, 6), -0.25, np.float32))
    with pytest.raises(ReliefIOError, match=r"neg\.exr: holds displacement in \[-0.25, -0.25\], "
                                            r"outside \[0, 1\] \(pass normalize=True"):
        load_relief_images(tmp_path / "c.png", tmp_path / "neg.exr")
    write_image(tmp_path / "nan.exr", np.full((4, 6), np.nan, np.float32))
    with pytest.raises(ReliefIOError, match=r"nan\.exr: holds NaN or infinite"):
        load_relief_images(tmp_path / "c.png", tmp_path / "nan.exr")
    write_image(tmp_path / "d.png", np.zeros((4, 6), np.uint8))
    write_image(tmp_path / "n1.png", np.zeros((4, 6), np.uint8))
    with pytest.raises(ReliefIOError, match=r"n1\.png: has 1 channel\(s\); a normal map needs 3"):
        load_relief_images(tmp_path / "c.png", tmp_path / "d.png", tmp_path / "n1.png")
    write_image(tmp_path / "n_small.png", np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ReliefIOError, match=r"n_small\.png: is 2x2 but the colour image"):
        load_relief_images(tmp_path / "c.png", tmp_path / "d.png", tmp_path / "n_small.png")
    with pytest.raises(ReliefIOError, match=r"m_small\.png: is 2x2 but the colour image"):
        write_image(tmp_path / "m_small.png", np.zeros((2, 2), np.uint8))
        load_relief_images(tmp_path / "c.png", tmp_path / "d.png", mask_path=tmp_path /
                           "m_small.png")
    with pytest.raises(ValueError, match=r"`normal_convention` must be one of 'opengl', "
                                         r"'directx', but got 'vulkan'"):
        load_relief_images(tmp_path / "c.png", tmp_path / "d.png", normal_convention="vulkan")
    with pytest.raises(ReliefIOError, match=r"nope\.png: no such file"):
        load_relief_images(tmp_path / "nope.png", tmp_path / "d.png")
    assert read_image(tmp_path / "c.png").shape == (4, 6, 3)
