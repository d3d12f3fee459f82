"""Cube maps on disk: cross layouts, six face files, lat-long through OpenImageIO."""

from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from reliefops.io import ReliefIOError, load_cubemap, save_cubemap, write_image
from reliefops.types import CubeMap


def _env(size=8, channels=3):
    g = torch.Generator().manual_seed(0)
    return CubeMap(torch.rand(1, 6, channels, size, size, generator=g))


@pytest.mark.parametrize("layout,shape", [("hcross", (24, 32)), ("vcross", (32, 24))])
def test_cross_round_trip_exact_and_auto_layout(tmp_path, layout, shape):
    env = _env()
    (path,) = save_cubemap(tmp_path / f"{layout}.exr", env, layout=layout)
    assert oiio.ImageInput.open(str(path)).spec().height == shape[0]
    assert torch.equal(load_cubemap(path).faces, env.faces)  # layout from the aspect ratio
    assert torch.equal(load_cubemap(path, layout=layout).faces, env.faces)


def test_cross_is_seamless_on_disk(tmp_path):
    """The +Z face's right column and the +X face's left column are the same cube edge: a
    smooth function of direction is continuous across the cell border in the file."""
    from reliefops.ops.cubemap import face_directions

    dirs = face_directions(16)  # (6, 3, S, S) texel-centre directions
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    env = CubeMap((0.5 + 0.5 * dirs)[None])
    (path,) = save_cubemap(tmp_path / "c.exr", env)
    cross = torch.from_numpy(oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT))
    row = cross[16:32]  # middle band: -X +Z +X -Z
    jump = (row[:, 32] - row[:, 31]).abs().max()  # across the +Z | +X border
    inside = (row[:, 30] - row[:, 29]).abs().max()
    assert float(jump) < 2 * float(inside) + 1e-6


def test_six_face_files_round_trip(tmp_path):
    env = _env()
    paths = save_cubemap(tmp_path / "env_{face}.png", env, layout="faces", bits=16)
    assert [p.name for p in paths] == [f"env_{n}.png" for n in ("px", "nx", "py", "ny", "pz",
                                                                  "nz")]
    got = load_cubemap(tmp_path / "env_{face}.png")
    assert (got.faces - env.faces).abs().max() <= 0.5 / 65535 + 1e-7


def test_latlong_file_matches_openimageio_environment(tmp_path):
    """A smooth lat-long file: our cube map sampled along random directions agrees with
    OpenImageIO's own TextureSystem.environment lookup of the same file."""
    h = 64
    i, j = np.meshgrid(np.arange(h) + 0.5, np.arange(2 * h) + 0.5, indexing="ij")
    s, t = j / (2 * h), i / h
    image = np.stack([0.5 + 0.4 * np.sin(2 * math.pi * s), t, 0.5 + 0.3 * np.cos(math.pi * t)],
                     axis=-1).astype(np.float32)
    path = write_image(tmp_path / "ll.exr", image)
    env = load_cubemap(path, face_size=96)
    g = torch.Generator().manual_seed(3)
    dirs = torch.nn.functional.normalize(torch.randn(40, 3, generator=g, dtype=torch.float64),
                                         dim=1)
    dirs = dirs[dirs[:, 1].abs() < 0.9]  # away from the poles, where lat-long is singular
    ours = env.sample(dirs.float().T.reshape(1, 3, 1, -1))[0, :, 0].T
    ts = oiio.TextureSystem(shared=False)
    opt = oiio.TextureOpt()
    opt.mipmode = oiio.MipMode.NoMIP
    opt.interpmode = oiio.InterpMode.Bilinear
    theirs = torch.tensor([ts.environment(str(path), opt, tuple(d), (0, 0, 0), (0, 0, 0), 3)
                           for d in dirs.tolist()])
    assert float((ours - theirs).abs().max()) < 1e-2


def test_latlong_save(tmp_path):
    env = _env(16)
    (path,) = save_cubemap(tmp_path / "ll.exr", env, layout="latlong", latlong_height=32)
    spec = oiio.ImageInput.open(str(path)).spec()
    assert (spec.width, spec.height) == (64, 32)
    assert load_cubemap(path).face_size > 0


def test_cubemap_io_errors(tmp_path):
    odd = write_image(tmp_path / "odd.png", np.zeros((10, 13, 3), np.uint8))
    with pytest.raises(ReliefIOError, match=r"odd\.png: is 13x10, which is no cube-map layout"):
        load_cubemap(odd)
    with pytest.raises(ReliefIOError, match=r"odd\.png: is 13x10, not a hcross"):
        load_cubemap(odd, layout="hcross")
    with pytest.raises(ReliefIOError, match=r"odd\.png: is 13x10; a lat-long map is 2H x H"):
        load_cubemap(odd, layout="latlong")
    with pytest.raises(ValueError, match=r"load_cubemap: `layout` must be one of 'auto', "
                                         r"'hcross'.*but got 'sphere'"):
        load_cubemap(odd, layout="sphere")
    with pytest.raises(ValueError, match=r"`path` must be a pattern containing '\{face\}'"):
        load_cubemap(odd, layout="faces")
    env = _env()
    save_cubemap(tmp_path / "f_{face}.png", env, layout="faces")
    write_image(tmp_path / "f_ny.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ReliefIOError, match=r"f_ny\.png: is 4x4x3 but the px face is 8x8x3"):
        load_cubemap(tmp_path / "f_{face}.png")
    write_image(tmp_path / "f_px.png", np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(ReliefIOError, match=r"f_px\.png: is 5x4; cube faces must be square"):
        load_cubemap(tmp_path / "f_{face}.png")
    (tmp_path / "g_px.png").unlink(missing_ok=True)
    with pytest.raises(ReliefIOError, match=r"g_px\.png: no such file"):
        load_cubemap(tmp_path / "g_{face}.png")
    with pytest.raises(ValueError, match=r"save_cubemap: `path` must be a pattern"):
        save_cubemap(tmp_path / "x.png", env, layout="faces")
    with pytest.raises(TypeError, match=r"`env` must be a CubeMap, but got Tensor"):
        save_cubemap(tmp_path / "x.png", env.faces)
    with pytest.raises(ValueError, match=r"`index` must be a batch index in \[0, 1\), but got 3"):
        save_cubemap(tmp_path / "x.png", env, index=3)
