"""reliefops.io.images and the atomic writer: real files through OpenImageIO."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from reliefops.io import (
    ReliefIOError,
    from_numpy_image,
    load_image,
    read_image,
    to_numpy_image,
    write_image,
)


def test_reliefioerror_is_oserror_and_names_path():
    err = ReliefIOError("/x/y.exr", "truncated", "re-save it")
    assert isinstance(err, OSError)
    assert str(err) == "/x/y.exr: truncated (re-save it)"
    assert err.path == "/x/y.exr"


@pytest.mark.parametrize("dtype,scale", [(np.uint8, 255), (np.uint16, 65535)])
def test_png_integer_round_trip_exact(tmp_path, dtype, scale):
    rng = np.random.default_rng(0)
    image = rng.integers(0, scale + 1, size=(9, 13, 3)).astype(dtype)
    path = write_image(tmp_path / "a.png", image)
    assert read_image(path, dtype=None).dtype == dtype
    np.testing.assert_array_equal(read_image(path, dtype=None), image)
    np.testing.assert_array_equal(read_image(path, np.float64), image / scale)


def test_float_to_png_quantises_with_rounding_and_clipping(tmp_path):
    image = np.array([[[-0.5, 0.5 / 255 + 1e-9, 2.0]]], dtype=np.float32)
    got = read_image(write_image(tmp_path / "q.png", image), dtype=None)
    assert got.ravel().tolist() == [0, 1, 255]
    got16 = read_image(write_image(tmp_path / "q16.png", image, bits=16), dtype=None)
    assert got16.dtype == np.uint16 and got16.ravel().tolist() == [0, 129, 65535]


def test_exr_float_round_trip_exact_and_half(tmp_path):
    image = np.random.default_rng(1).normal(size=(5, 6, 2)).astype(np.float32)
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "f.exr", image)), image)
    half = read_image(write_image(tmp_path / "h.exr", image, bits=16), dtype=None)
    assert half.dtype == np.float16
    np.testing.assert_allclose(half, image, rtol=1e-3, atol=1e-3)


def test_tensor_numpy_helpers_round_trip_and_bgr():
    rgb = np.random.default_rng(2).integers(0, 256, size=(4, 5, 3)).astype(np.uint8)
    t = from_numpy_image(rgb)
    assert t.shape == (1, 3, 4, 5) and t.dtype == torch.float32
    np.testing.assert_array_equal(to_numpy_image(t, np.uint8), rgb)
    bgr = rgb[..., ::-1].copy()
    torch.testing.assert_close(from_numpy_image(bgr, bgr=True), t)
    np.testing.assert_array_equal(to_numpy_image(t, np.uint8, bgr=True), bgr)
    batch = from_numpy_image(np.stack([rgb, rgb]), dtype=torch.float64)
    assert batch.shape == (2, 3, 4, 5) and batch.dtype == torch.float64
    assert to_numpy_image(batch).shape == (2, 4, 5, 3)
    assert from_numpy_image(rgb[..., 0]).shape == (1, 1, 4, 5)


def test_opencv_arrays_interoperate(tmp_path):
    import cv2

    rgb = np.random.default_rng(3).integers(0, 256, size=(6, 7, 3)).astype(np.uint8)
    path = tmp_path / "cv.png"
    assert cv2.imwrite(str(path), rgb[..., ::-1])  # OpenCV writes BGR
    torch.testing.assert_close(load_image(path), from_numpy_image(rgb))


def test_numpy_helper_errors():
    with pytest.raises(ValueError, match=r"from_numpy_image: `image` must be .* but got shape"):
        from_numpy_image(np.zeros((1, 2, 3, 4, 5)))
    with pytest.raises(TypeError, match=r"`image` must be uint8, uint16 or float.*dtype int32"):
        from_numpy_image(np.zeros((3, 3), np.int32))
    with pytest.raises(TypeError, match=r"to_numpy_image: `image` must be a torch.Tensor"):
        to_numpy_image(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"write_image: `bits` must be None, 8, 16 or 32"):
        write_image("x.png", np.zeros((2, 2)), bits=12)


def test_read_errors_name_path(tmp_path):
    missing = tmp_path / "missing.png"
    with pytest.raises(ReliefIOError, match=r"missing\.png: no such file"):
        read_image(missing)
    with pytest.raises(ReliefIOError, match=r"is a folder"):
        read_image(tmp_path)
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"this is not an image")
    with pytest.raises(ReliefIOError, match=r"junk\.exr: not a readable image"):
        read_image(junk)
    good = write_image(tmp_path / "t.png", np.random.default_rng(4).random((64, 64, 3)))
    data = good.read_bytes()
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReliefIOError, match=r"truncated\.png: truncated or corrupted"):
        read_image(truncated)


def test_write_errors(tmp_path):
    with pytest.raises(ReliefIOError, match=r"nofolder.*does not exist"):
        write_image(tmp_path / "nofolder" / "a.png", np.zeros((2, 2, 3)))
    with pytest.raises(ReliefIOError, match=r"a\.unknownext: no image writer"):
        write_image(tmp_path / "a.unknownext", np.zeros((2, 2, 3)))
    assert os.listdir(tmp_path) == []


def test_interrupted_write_never_shows_partial_file(tmp_path, monkeypatch):
    """A KeyboardInterrupt between writing the temp file and renaming it leaves nothing."""
    import reliefops.io._core as core

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(core.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_image(tmp_path / "x.png", np.zeros((3, 3, 3)))
    assert os.listdir(tmp_path) == []


def test_failed_rename_keeps_previous_file(tmp_path, monkeypatch):
    """A failure at the last step keeps the previous file intact and removes the temp."""
    import reliefops.io._core as core

    path = write_image(tmp_path / "keep.exr", np.ones((4, 4, 1), np.float32))
    before = path.read_bytes()

    def failing(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(core.os, "replace", failing)
    with pytest.raises(OSError, match="disk full"):
        write_image(path, np.zeros((4, 4, 1), np.float32))
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["keep.exr"]
