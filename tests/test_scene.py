"""Scene files: validation (every error names the file, the key and the fix) and rendering
(the scene renders exactly what the equivalent ro.render call renders)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.app.demo import demo_object
from reliefops.app.scene import SceneError, load_scene, parse_scene, render_scene
from reliefops.io import (
    load_relief,
    load_render,
    read_image,
    save_cubemap,
    save_relief,
    write_image,
)


def _tex(size=32):
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size),
                          indexing="ij")
    disp = torch.exp(-(x**2 + y**2) * 4)[None, None]
    color = torch.stack([0.5 + 0.5 * x, 0.5 + 0.5 * y, 0.5 + 0 * x])[None]
    return ro.ReliefTexture(color, disp)


@pytest.fixture
def relief_file(tmp_path):
    frame = ro.ReliefFrame.from_quad([0.0, 0.0, 0.0], (1.0, 1.0), 0.2)
    return save_relief(tmp_path / "bump.exr", _tex(), frame)


def _write(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


BASIC = """
[output]
dir = "out"
formats = ["png", "exr", "depth_png"]

[[relief]]
file = "bump.exr"

[[camera]]
name = "front"
size = [33, 41]
fov_deg = 50
eye = [0.3, -0.2, -2.0]
"""


def test_scene_renders_what_render_renders(tmp_path, relief_file):
    spec = parse_scene(_write(tmp_path, BASIC))
    paths = render_scene(load_scene(spec), progress=False)
    names = sorted(p.name for p in paths)
    assert names == ["view_front_000.exr", "view_front_000.png", "view_front_000_depth.png"]
    assert all(p.parent == tmp_path / "out" for p in paths)
    tex, frame = load_relief(relief_file)
    f = 0.5 * 41 / math.tan(math.radians(25))
    K = torch.tensor([[f, 0, 20.0], [0, f, 16.0], [0, 0, 1]])
    cam = ro.Camera.look_at(torch.tensor([0.3, -0.2, -2.0]), torch.zeros(3),
                            torch.tensor([0.0, -1.0, 0.0]), K, (33, 41))
    expected = ro.render(tex, frame, cam)
    got = load_render(tmp_path / "out" / "view_front_000.exr")
    assert got.mask.sum() > 100
    assert torch.equal(got.mask, expected.mask)
    torch.testing.assert_close(got.color, expected.color, atol=1e-6, rtol=0)
    torch.testing.assert_close(got.depth, expected.depth, atol=1e-6, rtol=1e-6)
    png = read_image(tmp_path / "out" / "view_front_000.png")
    assert png.shape == (33, 41, 3) and png[~expected.mask[0, 0].numpy()].max() == 0  # black


def test_orbit_lights_env_and_object(tmp_path, relief_file):
    env = ro.CubeMap(torch.rand(1, 6, 3, 8, 8, generator=torch.Generator().manual_seed(0)))
    save_cubemap(tmp_path / "env.exr", env)
    text = """
[render]
shading = "reflect"
reflectivity = 0.5
method = "splat"

[output]
formats = ["png"]
background = "environment"

[environment]
file = "env.exr"

[[relief]]
file = "bump.exr"
quad = { center = [0, 0, 0.5], size = [2, 2], height_scale = 0.3 }

[[light]]
direction = [0, -1, -1]
color = [1, 0.9, 0.8]

[[camera]]
size = [24, 24]
fx = 30
orbit = { radius = 3, elevation_deg = 25, views = 3 }
"""
    spec = parse_scene(_write(tmp_path, text))
    scene = load_scene(spec)
    assert scene.cameras[0][1].batch == 3
    torch.testing.assert_close(scene.reliefs[0][2].u_axis, torch.tensor([[2.0, 0, 0]]))
    paths = render_scene(scene, tmp_path / "elsewhere", progress=False)
    assert [p.name for p in paths] == [f"view_camera1_{i:03d}.png" for i in range(3)]
    centres = [scene.cameras[0][1].center[i] for i in range(3)]
    for c in centres:  # orbit at the given radius around the target
        assert float(c.norm()) == pytest.approx(3.0, rel=1e-5)
    assert read_image(paths[0]).std() > 0.01  # environment backdrop, not black


def _fails(tmp_path, text, pattern):
    with pytest.raises(SceneError, match=pattern):
        parse_scene(_write(tmp_path, text))


CAM = '\n[[camera]]\nsize = [8, 8]\nfov_deg = 40\neye = [0, 0, -2]\n'
REL = '\n[[relief]]\nfile = "bump.exr"\n'


def test_scene_errors_name_file_key_and_fix(tmp_path, relief_file):
    s = r"scene\.toml: "
    _fails(tmp_path, REL + CAM + "\n[render]\nmethd = 'mesh'\n",
           s + r"\[render\]: key 'methd': is not a known key \(allowed keys: .*method")
    _fails(tmp_path, '[[relief]]\nfile = "nope.exr"\n' + CAM,
           s + r"\[\[relief\]\] #1: key 'file': file 'nope.exr' does not exist \(paths are "
           r"relative to the scene file's folder")
    _fails(tmp_path, REL + "\n[[camera]]\nfov_deg = 40\neye = [0, 0, -2]\n",
           s + r"\[\[camera\]\] #1: key 'size': is missing \(add size = \.\.\.\)")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 0]\nfov_deg = 40\neye = [0, 0, -2]\n",
           r"key 'size': must be \[height, width\] in pixels")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\nfov_deg = 200\neye = [0, 0, -2]\n",
           r"key 'fov_deg': must be in \(0, 180\) degrees, but got 200")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\neye = [0, 0, -2]\n",
           r"#1: needs exactly one of K, fov_deg or fx .*fov_deg = 45")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\nfx = 10\n",
           r"needs exactly one pose: eye .*orbit")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\nfx = 10\neye = [0, 0, -2]\n"
           "orbit = {radius = 2}\n", r"gives eye and orbit; use exactly one pose")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\nfx = 10\norbit = {views = 3}\n",
           r"\[\[camera\]\] #1\.orbit: key 'radius': is missing")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\nfx = 10\neye = [0, 0]\n",
           r"key 'eye': must be a list of 3 finite numbers, but got \[0, 0\]")
    _fails(tmp_path, REL + "\n[[camera]]\nsize = [8, 8]\nfx = 'ten'\neye = [0, 0, -2]\n",
           r"key 'fx': must be a number, but got 'ten'")
    _fails(tmp_path, REL, s + r"top level: has no camera \(add a \[\[camera\]\] table")
    _fails(tmp_path, CAM, s + r"top level: has nothing to render \(add a \[\[relief\]\]")
    _fails(tmp_path, REL + CAM + "[render]\nshading = 'reflect'\n",
           r"\[render\]: key 'shading': \"reflect\" needs an environment \(add \[environment\]")
    _fails(tmp_path, REL + CAM + "[render]\nshading = 'lambert'\n",
           r"key 'shading': \"lambert\" needs at least one light \(add a \[\[light\]\]")
    _fails(tmp_path, REL + CAM + "[render]\nreflectivity = 0.5\n",
           r"key 'reflectivity': only applies to a lit shading")
    _fails(tmp_path, REL + CAM + "[render]\nmethod = 'magic'\n",
           r"key 'method': must be one of 'mesh', 'two_pass', 'splat', 'raymarch', but got 'magic'")
    _fails(tmp_path, REL + CAM + "[render]\nmargin = -3\n",
           r"key 'margin': must be \"auto\" or a non-negative integer, but got -3")
    _fails(tmp_path, REL + CAM + "[output]\nformats = ['gif']\n",
           r"\[output\]: key 'formats': must list formats among png, jpg, exr, depth_png")
    _fails(tmp_path, REL + CAM + "[output]\nbackground = 'environment'\n",
           r"key 'background': \"environment\" needs an \[environment\] table")
    _fails(tmp_path, REL + CAM + "[[light]]\ntype = 'point'\n",
           r"\[\[light\]\] #1: key 'position': is missing")
    _fails(tmp_path, REL + CAM + "[[light]]\ndirection = [0, 0, 0]\n",
           r"key 'direction': must be a non-zero vector")
    _fails(tmp_path, '[[relief]]\ncolor = "c.png"\n' + CAM,
           r"\[\[relief\]\] #1: key 'color': file 'c.png' does not exist")
    write_image(tmp_path / "c.png", np.zeros((4, 4, 3), np.uint8))
    _fails(tmp_path, '[[relief]]\ncolor = "c.png"\ndisplacement = "c.png"\n' + CAM,
           r"needs a placement: frame = .*separate images carry no frame")
    _fails(tmp_path, '[[relief]]\nfile = "bump.exr"\nbuiltin = "demo"\n' + CAM,
           r"gives file and builtin; use exactly one source")
    _fails(tmp_path, REL + "[relief.frame]\norigin = [0, 0, 0]\n" + CAM,
           r"\[\[relief\]\] #1\.frame: key 'u_axis': is missing")
    _fails(tmp_path, "relief = 3\n" + CAM,
           r"key 'relief' must be an array of tables \(\[\[relief\]\]\)")
    _fails(tmp_path, REL + CAM + "[environment]\nlayout = 'hcross'\n",
           r"\[environment\]: needs exactly one source")
    _fails(tmp_path, "[[relief]\nfile = 1", s + r"invalid TOML: .*line 1")
    with pytest.raises(SceneError, match=r"missing\.toml: scene file does not exist"):
        parse_scene(tmp_path / "missing.toml")


def test_load_errors_are_scene_errors(tmp_path):
    save_relief(tmp_path / "noframe.exr", _tex())
    spec = parse_scene(_write(tmp_path, '[[relief]]\nfile = "noframe.exr"\n' + CAM))
    with pytest.raises(SceneError, match=r"scene\.toml: \[\[relief\]\] #1: the relief file "
                                         r".*noframe\.exr stores no frame \(fix: add frame"):
        load_scene(spec)
    spec = parse_scene(_write(tmp_path, '[[relief]]\nfile = "noframe.exr"\n[relief.frame]\n'
                              "origin = [0, 0, 0]\nu_axis = [1, 0, 0]\nv_axis = [2, 0, 0]\n"
                              "height = [0, 0, -1]\n" + CAM))
    with pytest.raises(SceneError, match=r"\[\[relief\]\] #1: frame: ReliefFrame: `u_axis, "
                                         r"v_axis` must be non-parallel"):
        load_scene(spec)
    text = REL.replace("bump", "noframe") + "quad = {size = [1, 1]}\n" + \
        "\n[[camera]]\nsize = [8, 8]\nfx = 10\nR = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]\n" \
        "t = [0, 0, 2]\n"
    with pytest.raises(SceneError, match=r"\[\[camera\]\] #1: Camera: `R` must be a rotation"):
        load_scene(parse_scene(_write(tmp_path, text)))
    (tmp_path / "broken.exr").write_bytes(b"not an exr")
    spec = parse_scene(_write(tmp_path, '[[relief]]\nfile = "broken.exr"\n' + CAM))
    with pytest.raises(OSError, match=r"broken\.exr: not a readable image"):
        load_scene(spec)


def test_reliefs_and_objects_are_z_composited(tmp_path, relief_file):
    from reliefops.app.demo import demo_object
    from reliefops.objects import render_object

    text = """
[output]
formats = ["exr"]

[[relief]]
file = "bump.exr"
quad = { center = [0, 0, 0.5], size = [2, 2], height_scale = 0.3 }

[[object]]
builtin = "demo"
resolution = 12

[[camera]]
size = [24, 24]
fx = 20
eye = [0.4, -0.3, -3]
"""
    scene = load_scene(parse_scene(_write(tmp_path, text)))
    (path,) = render_scene(scene, progress=False)
    got = load_render(path)
    cam = scene.cameras[0][1]
    relief = ro.render(scene.reliefs[0][1], scene.reliefs[0][2], cam)
    obj = render_object(demo_object(12), cam)
    assert bool(obj.mask.any()) and bool((relief.mask & ~obj.mask).any())
    torch.testing.assert_close(got.depth, torch.minimum(relief.depth, obj.depth))


def test_docs_complete_example_keeps_every_relief_outside_the_object(tmp_path):
    # docs/scene-file.md's example renders its reliefs beside the demo object; a relief
    # inside the object's box would be hidden by it.
    text = (Path(__file__).resolve().parents[1] / "docs" / "scene-file.md").read_text()
    example = text.split("## A complete example", 1)[1].split("```toml\n", 1)[1]
    example = example.split("```", 1)[0]
    (tmp_path / "scene.toml").write_text(example)
    for name in re.findall(r'"([\w.]+\.(?:png|exr))"', example):
        (tmp_path / name).touch()  # parse_scene checks that the files exist, not what they hold
    spec = parse_scene(tmp_path / "scene.toml")
    obj = demo_object(8)
    lo = (obj.center - obj.half_extents).reshape(3).double()
    hi = (obj.center + obj.half_extents).reshape(3).double()
    assert torch.allclose(obj.rotation.reshape(3, 3).double(), torch.eye(3, dtype=torch.double))
    demo = [r for r in spec.reliefs if r.file is not None and r.file.name.startswith("demo")]
    assert len(demo) == 1 and demo[0].quad is not None
    frame = ro.ReliefFrame.from_quad(**demo[0].quad)
    corners = torch.stack([(frame.origin + a * frame.u_axis + b * frame.v_axis
                            + c * frame.height).reshape(3).double()
                           for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    # Separated from the box along some axis: the whole relief volume is outside it.
    assert any(bool((corners[:, k] > hi[k]).all() or (corners[:, k] < lo[k]).all())
               for k in range(3))


def test_every_error_of_a_scene_file_is_reported_at_once(tmp_path, relief_file):
    """One bad value must not hide the next: each bad key of every table gets its own line,
    in file order, and the CLI prints one line each."""
    text = ('[[relief]]\nfile = "nope.exr"\n'
            '[[camera]]\nsize = [8, 8]\nfov_deg = 40\neye = [0, 0, -2]\nup = [0, 1]\n'
            '[[camera]]\nsize = [8, 8]\nfov_deg = 400\neye = [0, 0, -2]\n'
            '[render]\nmethod = "magic"\nshading = "glow"\nmargin = -3\ncolour = 1\n'
            '[[light]]\ndirection = "up"\n'
            '[output]\nformats = ["gif"]\ndepth_scale = -1\nalpha = "yes"\n')
    path = _write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        parse_scene(path)
    lines = info.value.errors
    expected = [r"\[\[relief\]\] #1: key 'file': file 'nope.exr' does not exist",
                r"\[\[camera\]\] #1: key 'up': must be a list of 3 finite numbers",
                r"\[\[camera\]\] #2: key 'fov_deg': must be in \(0, 180\)",
                r"\[\[light\]\] #1: key 'direction': must be a list",
                r"\[render\]: key 'colour': is not a known key",
                r"\[render\]: key 'margin': must be \"auto\" or a non-negative integer",
                r"\[render\]: key 'method': must be one of",
                r"\[render\]: key 'shading': must be one of",
                r"\[output\]: key 'formats': must list formats among",
                r"\[output\]: key 'depth_scale': must be > 0",
                r"\[output\]: key 'alpha': must be true/false"]
    for pattern in expected:
        assert sum(bool(re.search(pattern, line)) for line in lines) == 1, (pattern, lines)
    assert len(lines) == len(expected), lines
    assert all(line.startswith(f"{path}: ") for line in lines)
    assert str(info.value) == "\n".join(lines)

    import contextlib
    import io

    from reliefops.app.cli import main
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        assert main(["render", str(path)]) == 2
    printed = stderr.getvalue().splitlines()
    assert len(printed) == len(expected) and all(
        line.startswith("reliefops: error: ") for line in printed)


def _sky_up_latlong(tmp_path):
    """A lat-long in OpenImageIO's y-up convention: blue sky in the top half, brown ground
    in the bottom half, a red marker at the image centre (the map's +z)."""
    image = np.zeros((32, 64, 3), np.float32)
    image[:16] = (0.2, 0.4, 1.0)
    image[16:] = (0.4, 0.25, 0.1)
    image[14:18, 30:34] = (1.0, 0.0, 0.0)
    return write_image(tmp_path / "sky_latlong.exr", image)


ENV_SCENE = """
[output]
dir = "out"
formats = ["png"]
background = "environment"

[[relief]]
file = "bump.exr"
quad = {{ center = [0, 0, 5], size = [0.1, 0.1] }}

[[camera]]
size = [32, 32]
fov_deg = 90
eye = [0, 0, 0]
target = [0, 0, 1]

[environment]
file = "sky_latlong.exr"
{extra}
"""


def _backdrop(tmp_path, extra):
    path = _write(tmp_path, ENV_SCENE.format(extra=extra))
    (image_path,) = render_scene(load_scene(parse_scene(path)), progress=False)
    return read_image(image_path)


def test_sky_up_latlong_shows_its_sky_at_the_top_with_the_default_camera_up(
        tmp_path, relief_file):
    """The docs' cameras have image up = world -y; a sky-up lat-long must show its sky at
    the top of their views by default (it rendered upside down), and `up` turns it."""
    _sky_up_latlong(tmp_path)
    default = _backdrop(tmp_path, "")
    top, bottom = default[:8].mean((0, 1)), default[-8:].mean((0, 1))
    assert top[2] > 0.9 and bottom[2] < 0.2, (top, bottom)          # sky above, ground below
    assert default[16, 16, 0] > 0.9 > default[16, 16, 1] + 0.5       # the map's +z ahead
    flipped = _backdrop(tmp_path, "up = [0, 1, 0]")  # the map unrotated: world +y is its sky
    assert flipped[:8].mean((0, 1))[2] < 0.2 and flipped[-8:].mean((0, 1))[2] > 0.9
    turned = _backdrop(tmp_path, "yaw_deg = 180")    # the marker now behind the camera
    assert turned[:8].mean((0, 1))[2] > 0.9 and turned[14:18, 14:18, 0].max() < 0.5
    _fails(tmp_path, ENV_SCENE.format(extra="up = [0, 0, 0]"),
           r"\[environment\]: key 'up': must be a non-zero vector")


# -- found by the fuzz suite (tests/fuzz/test_fuzz_scene.py) --------------------------------

@pytest.mark.parametrize("value, pattern", [
    ("~nouser_reliefops_xyz/a.exr", r"key 'file': file '~nouser_reliefops_xyz/a\.exr' starts "
                                    r"with '~' but names no known user's home folder"),
    ("x" * 300 + ".exr", r"key 'file': file 'x+\.exr' cannot be looked up \(File name too "
                         r"long\)"),
], ids=["unknown_user", "name_too_long"])
def test_file_keys_that_cannot_be_looked_up_are_scene_errors(tmp_path, value, pattern):
    _fails(tmp_path, f'[[relief]]\nfile = "{value}"\n' + CAM, r"\[\[relief\]\] #1: " + pattern)


def test_reflection_lookup_keys_reach_render_and_bad_ones_are_refused(tmp_path, relief_file):
    text = BASIC.replace('formats = ["png", "exr", "depth_png"]', 'formats = ["exr"]') + \
        '\n[render]\nshading = "reflect"\nroughness = 0.3\nenv_filter = "point"\n' \
        '\n[environment]\nbuiltin = "sky"\n'
    spec = parse_scene(_write(tmp_path, text))
    scene = load_scene(spec)
    (path,) = render_scene(scene, progress=False)
    got = load_render(path)
    _, tex, frame = scene.reliefs[0]
    cam = scene.cameras[0][1]
    expected = ro.render(tex, frame, cam, shading="reflect", env=scene.env,
                         roughness=0.3, env_filter="point")
    torch.testing.assert_close(got.color, expected.color, atol=1e-6, rtol=0)
    bad = text.replace("roughness = 0.3", "roughness = 1.5")
    with pytest.raises(SceneError, match=r"\[render\]: key 'roughness': must be in \[0, 1\], "
                                         r"but got 1.5"):
        parse_scene(_write(tmp_path, bad))
    bad = text.replace('env_filter = "point"', 'env_filter = "box"')
    with pytest.raises(SceneError, match=r"key 'env_filter'.*'box'"):
        parse_scene(_write(tmp_path, bad))
    bad = text.replace('shading = "reflect"', 'shading = "color"')
    with pytest.raises(SceneError, match=r"key 'env_filter': only applies to shading = "
                                         r"\"reflect\""):
        parse_scene(_write(tmp_path, bad))
