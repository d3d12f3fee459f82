"""Files a hostile or careless user hands to reliefops (issue 14): every one is refused by a
:class:`ReliefIOError` that names the path and says what is wrong, on one line, with nothing
printed by the native libraries on the way.  Real OpenImageIO files, no mocks."""

from __future__ import annotations

import json
import os

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import reliefops as ro
from reliefops.io import (
    ReliefIOError,
    describe,
    load_cubemap,
    load_image,
    load_object,
    load_relief,
    save_object,
    save_relief,
    write_image,
)


def _write_exr(path, pixels, names, attributes=None):
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], oiio.FLOAT)
    spec.channelnames = tuple(names)
    for name, value in (attributes or {}).items():
        spec.attribute(name, value)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.ascontiguousarray(pixels, dtype=np.float32))
    assert out.close()
    return path


def _texture():
    gen = torch.Generator().manual_seed(1)
    return ro.ReliefTexture(torch.rand(1, 3, 8, 8, generator=gen),
                            0.5 * torch.rand(1, 1, 8, 8, generator=gen))


def _object():
    return ro.ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), [_texture()] * 6)


def test_indexed_colour_channel_without_an_index_names_path_and_channel(tmp_path):
    path = _write_exr(tmp_path / "cx.exr", np.full((4, 4, 4), 0.25),
                      ["color.x", "color.y", "color.z", "displacement"])
    with pytest.raises(ReliefIOError, match=r"cx\.exr: has a colour channel 'color\.x' whose "
                                            r"suffix is not an index.*color\.0, color\.1"):
        load_relief(path)


def test_info_does_not_call_a_relief_it_cannot_load_loadable(tmp_path):
    path = _write_exr(tmp_path / "cx.exr", np.full((4, 4, 4), 0.25),
                      ["color.x", "color.y", "color.z", "displacement"])
    text = describe(path)
    assert "(reliefops.io.load_relief)" not in text
    assert "not loadable" in text and "'color.x'" in text


def test_indexed_colour_channels_with_a_gap_are_refused(tmp_path):
    path = _write_exr(tmp_path / "gap.exr", np.full((4, 4, 3), 0.25),
                      ["color.0", "color.2", "displacement"])
    with pytest.raises(ReliefIOError, match=r"gap\.exr: has colour channels color\.0, color\.2 "
                                            r"with a gap.*expected color\.0, color\.1"):
        load_relief(path)


def test_indexed_colour_channels_without_a_gap_still_load(tmp_path):
    names = ["color.1", "color.0", "displacement"]  # order in the file is irrelevant
    pixels = np.stack([np.full((4, 4), 0.1), np.full((4, 4), 0.2), np.full((4, 4), 0.3)], -1)
    tex, _ = load_relief(_write_exr(tmp_path / "ok.exr", pixels, names))
    assert tex.color.shape[1] == 2
    assert float(tex.color[0, 0, 0, 0]) == pytest.approx(0.2)  # color.0 first


@pytest.mark.parametrize("frame", [
    {"origin": [False, False, False], "u_axis": [True, False, False],
     "v_axis": [False, True, False], "height": [False, False, True]},
    {"origin": ["0", "0", "0"], "u_axis": [1, 0, 0], "v_axis": [0, 1, 0], "height": [0, 0, 1]},
    [1, 2, 3],
], ids=["booleans", "strings", "not_an_object"])
def test_frame_json_that_is_not_numbers_is_refused(tmp_path, frame):
    path = _write_exr(tmp_path / "bf.exr", np.full((2, 2, 2), 0.25), ["Y", "displacement"],
                      {"reliefops:frame": json.dumps(frame)})
    with pytest.raises(ReliefIOError, match=r"bf\.exr: has a malformed 'reliefops:frame' "
                                            r"header attribute \(expected"):
        load_relief(path)


def test_object_box_json_of_booleans_is_refused(tmp_path):
    path = save_object(tmp_path / "obj.exr", _object())
    inp = oiio.ImageInput.open(str(path))
    specs, images = [], []
    for k in range(6):
        inp.seek_subimage(k, 0)
        spec = inp.spec()
        spec.attribute("reliefops:box", json.dumps({"center": [True, False, False],
                                                    "half_extents": [True, True, True],
                                                    "rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1]}))
        specs.append(spec)
        images.append(inp.read_image(k, 0, 0, spec.nchannels, "float"))
    inp.close()
    bad = tmp_path / "bad.exr"
    out = oiio.ImageOutput.create(str(bad))
    assert out.open(str(bad), specs)
    for k in range(6):
        if k:
            assert out.open(str(bad), specs[k], "AppendSubimage")
        assert out.write_image(images[k])
    assert out.close()
    with pytest.raises(ReliefIOError, match=r"bad\.exr: has a malformed 'reliefops:box' "
                                            r"attribute \(expected numbers, got bool True\)"):
        load_object(bad)


@pytest.mark.parametrize("save", [
    lambda target: save_relief(target, _texture()),
    lambda target: write_image(target, np.zeros((2, 2, 3), np.float32)),
    lambda target: save_object(target, _object()),
], ids=["save_relief", "write_image", "save_object"])
def test_saving_onto_a_folder_names_the_target_not_the_temporary(tmp_path, save):
    target = tmp_path / "out.exr"
    target.mkdir()
    with pytest.raises(ReliefIOError, match=r"out\.exr: is a folder") as info:
        save(target)
    assert ".tmp" not in str(info.value)
    assert sorted(os.listdir(tmp_path)) == ["out.exr"] and not os.listdir(target)


def test_load_object_error_is_one_line(tmp_path):
    data = save_object(tmp_path / "obj.exr", _object()).read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[:400])  # inside the header: several EXR errors
    with pytest.raises(ReliefIOError, match=r"cut\.exr: ") as info:
        load_object(tmp_path / "cut.exr")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("loader", [load_image, describe, load_relief,
                                    lambda p: load_cubemap(p, layout="hcross")],
                         ids=["load_image", "describe", "load_relief", "load_cubemap"])
def test_native_library_lines_do_not_reach_stderr(tmp_path, capfd, loader):
    data = write_image(tmp_path / "a.png", np.random.default_rng(0).random((12, 16, 3))
                       ).read_bytes()
    (tmp_path / "cut.png").write_bytes(data[:-20])
    capfd.readouterr()
    with pytest.raises(ReliefIOError, match=r"cut\.png: ") as info:
        loader(tmp_path / "cut.png")
    captured = capfd.readouterr()
    assert "libpng" not in captured.err and captured.err == "", captured.err
    assert "\n" not in str(info.value)


def test_other_stderr_output_inside_a_native_call_is_passed_on(capfd):
    from reliefops.io._native import native_stderr

    with native_stderr() as native:
        os.write(2, b"libpng error: from the library\nsomething else\n")
    assert native.lines == ["libpng error: from the library"]
    assert capfd.readouterr().err == "something else\n"


def test_bytes_paths_are_accepted(tmp_path):
    tex = _texture()
    path = os.fsencode(tmp_path / "r.exr")
    save_relief(path, tex)
    loaded, _ = load_relief(path)
    assert torch.equal(loaded.color, tex.color)
    assert load_image(path).shape == (1, 4, 8, 8)
    assert "relief texture" in describe(path)


@pytest.mark.parametrize("call", [
    lambda: load_relief(None), lambda: load_image(3), lambda: describe(["a.exr"]),
    lambda: save_relief(1.5, _texture()), lambda: load_object(None),
    lambda: load_cubemap(object()),
], ids=["load_relief", "load_image", "describe", "save_relief", "load_object", "load_cubemap"])
def test_paths_of_other_types_are_a_clear_type_error(call):
    with pytest.raises(TypeError, match=r"`path` must be a path \(str, bytes or os\.PathLike\)"
                                        r".*but got"):
        call()


def test_a_nul_in_a_path_is_a_clear_value_error(tmp_path):
    with pytest.raises(ValueError, match=r"load_relief: `path` must be a path without NUL"):
        load_relief(str(tmp_path / "a\0b.exr"))


# ----------------------------------------------------------------------------------------
# found by the fuzz suite (tests/fuzz/test_fuzz_files.py)

def test_an_openimageio_message_that_is_not_utf8_is_still_a_relief_io_error(tmp_path):
    path = write_image(tmp_path / "u.exr", np.zeros((4, 4, 3), np.float32))
    data = bytearray(path.read_bytes())
    at = data.index(b"channels")
    data[at:at + 3] = b"\xff\xfe\xfd"  # the attribute name, echoed in OpenImageIO's error
    size_at = data.index(b"chlist", at) + 7
    data[size_at:size_at + 4] = (3).to_bytes(4, "little")  # and a size that fails
    (tmp_path / "bad.exr").write_bytes(bytes(data))
    for load in (load_image, load_relief, describe, load_object):
        with pytest.raises(ReliefIOError, match=r"bad\.exr: not a readable image.*not UTF-8"):
            load(tmp_path / "bad.exr")


def test_header_attributes_of_another_type_are_ignored_not_compared(tmp_path):
    path = tmp_path / "arr.exr"
    spec = oiio.ImageSpec(4, 4, 4, oiio.FLOAT)
    spec.channelnames = ("R", "G", "B", "displacement")
    for name in ("reliefops:kind", "reliefops:frame", "reliefops:layout", "reliefops:box"):
        spec.attribute(name, oiio.TypeDesc("float[4]"), (1.0, 2.0, 3.0, 4.0))
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.full((4, 4, 4), 0.25, np.float32)) and out.close()
    assert "relief texture (reliefops.io.load_relief)" in describe(path)
    tex, frame = load_relief(path)
    assert frame is None and tex.size == (4, 4)
    with pytest.raises(ReliefIOError, match=r"arr\.exr: is not a relief-object file"):
        load_object(path)


def test_channel_names_with_control_characters_keep_the_error_on_one_line(tmp_path):
    path = _write_exr(tmp_path / "nl.exr", np.zeros((4, 4, 2)), ["R", "coo\nrds"])
    with pytest.raises(ReliefIOError, match=r"nl\.exr: has no 'displacement' channel") as info:
        load_relief(path)
    assert "\n" not in str(info.value) and r"coo\nrds" in str(info.value)


@pytest.mark.parametrize("names, fragment", [
    (["R", "G", "B", "A", "Z", "coords.u"], r"has coords\.u without all of coords\.u, coords\.v"),
    (["R", "G", "B", "A", "Z", "N.x", "N.z"], r"has N\.x, N\.z without all of N\.x, N\.y, N\.z"),
    (["color.x", "color.y", "A", "Z"],
     r"has a colour channel 'color\.x' whose suffix is not an index"),
], ids=["coords", "normal", "color_x"])
def test_load_render_refuses_partial_channel_groups(tmp_path, names, fragment):
    from reliefops.io import load_render

    path = _write_exr(tmp_path / "r.exr", np.full((4, 4, len(names)), 0.5), names)
    with pytest.raises(ReliefIOError, match=r"r\.exr: " + fragment):
        load_render(path)


def test_a_signalling_nan_in_a_float_file_reads_without_a_warning(tmp_path):
    import warnings

    from reliefops.io import read_image

    pixels = np.zeros((2, 2, 1), np.float32)
    pixels.view(np.uint32)[0, 0, 0] = 0x7F800001  # a signalling NaN, as a flipped bit makes
    path = write_image(tmp_path / "snan.tif", pixels)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        image = read_image(path, np.float64)
    assert np.isnan(image[0, 0, 0]) and image[1, 1, 0] == 0


def test_a_cube_map_file_holding_nan_is_a_relief_io_error(tmp_path):
    image = np.full((4, 8, 3), 0.5, np.float32)
    image[1, 2, 0] = np.nan
    path = write_image(tmp_path / "sky.exr", image)
    with pytest.raises(ReliefIOError, match=r"sky\.exr: holds an invalid cube map: CubeMap: "
                                            r"`faces` must be finite"):
        load_cubemap(path, layout="latlong")
