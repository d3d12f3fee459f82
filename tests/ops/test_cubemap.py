"""Cube maps against the OpenGL face table, analytic environments and OpenImageIO."""

from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import reliefops as ro
from reliefops.ops import cubemap as cm

# The major-axis table of the OpenGL specification (4.6 table 8.19), written out literally:
# face -> (sc, tc, ma) as functions of (rx, ry, rz).
SPEC_TABLE = {
    0: lambda x, y, z: (-z, -y, x),   # +X
    1: lambda x, y, z: (z, -y, x),    # -X
    2: lambda x, y, z: (x, z, y),     # +Y
    3: lambda x, y, z: (x, -z, y),    # -Y
    4: lambda x, y, z: (x, -y, z),    # +Z
    5: lambda x, y, z: (-x, -y, z),   # -Z
}


def smooth_env(directions: torch.Tensor) -> torch.Tensor:
    """A known smooth RGB function of direction ``(B, 3, ...)`` -> ``(B, 3, ...)``."""
    d = directions / directions.norm(dim=1, keepdim=True)
    x, y, z = d.unbind(1)
    return torch.stack([0.5 + 0.4 * x * y + 0.1 * z,
                        0.5 + 0.3 * torch.sin(2.0 * z + x),
                        0.4 + 0.2 * x + 0.25 * y * y], dim=1)


def env_faces(size: int, dtype=torch.float64) -> torch.Tensor:
    """``smooth_env`` sampled at the texel centres of a cube map: ``(1, 6, 3, S, S)``."""
    dirs = cm.face_directions(size, dtype=dtype)  # (6, 3, S, S)
    return smooth_env(dirs)[None]


def random_directions(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, 3, n, generator=g, dtype=dtype)


# -- the face table ---------------------------------------------------------------------------

@pytest.mark.parametrize("face", range(6))
def test_direction_to_face_follows_the_spec_table(face):
    g = torch.Generator().manual_seed(face)
    sc, tc = (torch.rand(2, 50, generator=g, dtype=torch.float64) * 1.8 - 0.9)
    # Build directions whose major axis is this face's, then read (sc, tc, ma) off the
    # spec table and compare with the op.
    major = [0, 0, 1, 1, 2, 2][face]
    sign = 1.0 if face % 2 == 0 else -1.0
    others = torch.stack([sc, tc], 0) * 0.7
    comps = [None, None, None]
    comps[major] = torch.full_like(sc, sign * 1.3)
    rest = [k for k in range(3) if k != major]
    comps[rest[0]], comps[rest[1]] = others[0], others[1]
    d = torch.stack(comps, 0)[None]  # (1, 3, 50)
    got_face, s, t = cm.direction_to_face(d)
    ref_sc, ref_tc, ref_ma = SPEC_TABLE[face](*d[0])
    assert (got_face == face).all()
    torch.testing.assert_close(s[0], (ref_sc / ref_ma.abs() + 1) / 2)
    torch.testing.assert_close(t[0], (ref_tc / ref_ma.abs() + 1) / 2)


def test_axis_directions_hit_face_centres_and_row0_is_t0():
    axes = torch.tensor([[1., 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    face, s, t = cm.direction_to_face(axes)
    assert face.tolist() == [0, 1, 2, 3, 4, 5]
    assert torch.allclose(s, torch.full((6,), 0.5)) and torch.allclose(t, torch.full((6,), 0.5))
    # On +Z, t = 0 (row 0) is the +y side and s = 1 the +x side (tc = -ry, sc = +rx).
    _, s, t = cm.direction_to_face(torch.tensor([[0.0, 0.9, 1.0], [0.9, 0.0, 1.0]]))
    assert t[0] < 0.1 and s[1] > 0.9


def test_face_to_direction_inverts_direction_to_face():
    d = random_directions(500)
    face, s, t = cm.direction_to_face(d)
    back = cm.face_to_direction(face, s, t)
    assert back.shape == d.shape
    torch.testing.assert_close(back / back.norm(dim=1, keepdim=True),
                               d / d.norm(dim=1, keepdim=True))
    # The major component is exactly +-1 (a point of the cube).
    assert torch.allclose(back.abs().amax(dim=1), torch.ones(1, 500, dtype=torch.float64))


def test_face_directions_layout():
    dirs = cm.face_directions(4)
    assert dirs.shape == (6, 3, 4, 4)
    face, s, t = cm.direction_to_face(dirs.permute(1, 0, 2, 3)[None].reshape(1, 3, -1))
    expected_face = torch.arange(6).repeat_interleave(16)
    assert torch.equal(face[0], expected_face)
    centres = (torch.arange(4) + 0.5) / 4
    assert torch.allclose(s[0].reshape(6, 4, 4), centres.view(1, 1, 4).expand(6, 4, 4))
    assert torch.allclose(t[0].reshape(6, 4, 4), centres.view(1, 4, 1).expand(6, 4, 4))


# -- sampling ---------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_smooth_environment_reproduced_within_5e3(dtype):
    faces = env_faces(128, dtype)
    d = random_directions(20000, seed=1, dtype=dtype)
    got = cm.sample_cubemap(faces, d)
    assert got.dtype == dtype
    err = (got - smooth_env(d)).abs().max().item()
    assert err < 5e-3, err


def test_texel_centres_reproduce_the_faces_exactly():
    faces = torch.rand(1, 6, 2, 5, 5, dtype=torch.float64)
    dirs = cm.face_directions(5, dtype=torch.float64).permute(1, 0, 2, 3)[None]  # (1,3,6,5,5)
    got = cm.sample_cubemap(faces, dirs)  # (1, 2, 6, 5, 5)
    torch.testing.assert_close(got.permute(0, 2, 1, 3, 4), faces)


def _edge_paths(n_along: int = 7):
    """Directions on all 12 cube edges and 8 corners, with a crossing vector for each."""
    points, crossings = [], []
    along = torch.linspace(-0.8, 0.8, n_along, dtype=torch.float64)
    for a in range(3):
        for sa in (-1.0, 1.0):
            for b in range(a + 1, 3):
                for sb in (-1.0, 1.0):
                    c = 3 - a - b
                    p = torch.zeros(n_along, 3, dtype=torch.float64)
                    p[:, a], p[:, b], p[:, c] = sa, sb, along
                    q = torch.zeros(n_along, 3, dtype=torch.float64)
                    q[:, a], q[:, b] = sa, -sb  # moves from face b to face a
                    points.append(p)
                    crossings.append(q)
    corners = torch.tensor([[x, y, z] for x in (-1., 1) for y in (-1., 1) for z in (-1., 1)],
                           dtype=torch.float64)
    return torch.cat(points), torch.cat(crossings), corners


def test_sampling_is_continuous_across_every_edge_and_corner():
    # Random texels: continuity must come from the sampler, not from smooth content.
    faces = torch.rand(1, 6, 3, 8, 8, dtype=torch.float64,
                       generator=torch.Generator().manual_seed(3))
    p, q, corners = _edge_paths()
    eps = 1e-9
    a = cm.sample_cubemap(faces, (p + eps * q).T[None])
    b = cm.sample_cubemap(faces, (p - eps * q).T[None])
    assert (a - b).abs().max().item() < 1e-6
    # At a corner the three faces meet: approach it from inside each of them (component k
    # slightly the largest selects face +-k).
    offsets = torch.eye(3, dtype=torch.float64) * 1e-9
    values = []
    for k in range(3):
        d = (corners * (1 + offsets[k])).T[None]
        face, _, _ = cm.direction_to_face(d)
        assert ((face // 2) == k).all()
        values.append(cm.sample_cubemap(faces, d))
    for k in range(1, 3):
        assert (values[k] - values[0]).abs().max().item() < 1e-6


def test_no_jump_along_a_path_that_crosses_faces():
    # A fine great circle through four faces: neighbouring samples differ by at most the
    # bilinear slope times the step (a seam would show up as a jump of texel size).
    faces = torch.rand(1, 6, 3, 16, 16, dtype=torch.float64,
                       generator=torch.Generator().manual_seed(4))
    angle = torch.linspace(0, 2 * math.pi, 20001, dtype=torch.float64)
    axis_a = torch.tensor([1.0, 0.3, 0.2], dtype=torch.float64)
    axis_b = torch.cross(axis_a, torch.tensor([0.1, 0.2, 1.0], dtype=torch.float64), dim=0)
    axis_a, axis_b = axis_a / axis_a.norm(), axis_b / axis_b.norm()
    d = (torch.cos(angle)[:, None] * axis_a + torch.sin(angle)[:, None] * axis_b).T[None]
    v = cm.sample_cubemap(faces, d)[0]
    step = (2 * math.pi / 20000) * 16 * 3  # rad per step x texels per rad (<= 3 S/2 / 1)
    assert (v[:, 1:] - v[:, :-1]).abs().max().item() < step
    face, _, _ = cm.direction_to_face(d)
    assert len(set(face[0].tolist())) >= 4


def test_zero_and_non_finite_directions_give_zeros_and_no_gradient():
    faces = torch.rand(1, 6, 3, 4, 4, dtype=torch.float64, requires_grad=True)
    d = torch.tensor([[[0.0, 1.0, float("nan")], [0.0, 0.5, 0.0], [0.0, -0.2, 1.0]]],
                     dtype=torch.float64, requires_grad=True)
    out = cm.sample_cubemap(faces, d)
    assert torch.isfinite(out).all()
    assert torch.equal(out[..., 0], torch.zeros(1, 3, dtype=torch.float64))
    assert torch.equal(out[..., 2], torch.zeros(1, 3, dtype=torch.float64))
    out.sum().backward()
    assert torch.isfinite(d.grad).all() and torch.isfinite(faces.grad).all()
    assert torch.equal(d.grad[..., 0], torch.zeros(1, 3, dtype=torch.float64))


def test_only_the_direction_matters():
    faces = torch.rand(1, 6, 3, 8, 8)
    d = torch.randn(1, 3, 10, 10)
    scale = torch.rand(1, 1, 10, 10) * 100 + 1e-3
    torch.testing.assert_close(cm.sample_cubemap(faces, d * scale), cm.sample_cubemap(faces, d))


def test_batches_broadcast_and_match_per_item_results():
    faces = torch.rand(2, 6, 3, 6, 6)
    d = torch.randn(3, 3, 4, 5)
    one = cm.sample_cubemap(faces[:1], d)
    assert one.shape == (3, 3, 4, 5)
    for k in range(3):
        torch.testing.assert_close(one[k:k + 1], cm.sample_cubemap(faces[:1], d[k:k + 1]))
    two = cm.sample_cubemap(faces, d[:1])
    for k in range(2):
        torch.testing.assert_close(two[k:k + 1], cm.sample_cubemap(faces[k:k + 1], d[:1]))
    with pytest.raises(ValueError, match=r"sample_cubemap: `batch sizes`.*but got faces=2"):
        cm.sample_cubemap(faces, d)


def test_cubemap_dataclass_samples_like_the_op():
    faces = torch.rand(1, 6, 3, 6, 6)
    d = torch.randn(1, 3, 4, 4)
    env = ro.CubeMap(faces)
    torch.testing.assert_close(env.sample(d), cm.sample_cubemap(faces, d))


def test_gradcheck_faces_and_directions():
    g = torch.Generator().manual_seed(7)
    faces = torch.rand(1, 6, 2, 3, 3, dtype=torch.float64, generator=g, requires_grad=True)
    d = torch.randn(1, 3, 5, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(cm.sample_cubemap, (faces, d), eps=1e-6, atol=1e-5)


# -- lat-long ---------------------------------------------------------------------------------

def _write_latlong_tiff(path, image: np.ndarray) -> str:
    """A float TIFF lat-long environment written with OpenImageIO (H x W x C)."""
    h, w, c = image.shape
    spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
    spec.attribute("textureformat", "LatLong Environment")
    spec.attribute("oiio:updirection", "y")
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(image, dtype=np.float32))
    out.close()
    del out  # the file is only complete once the output is destroyed
    return str(path)


def _oiio_environment(path: str, directions: np.ndarray, channels: int) -> np.ndarray:
    ts = oiio.TextureSystem(shared=False)
    opt = oiio.TextureOpt()
    opt.interpmode = oiio.InterpMode.Bilinear
    opt.mipmode = oiio.MipMode.NoMIP
    zero = (0.0, 0.0, 0.0)
    values = [ts.environment(path, opt, tuple(float(c) for c in r), zero, zero, channels)
              for r in directions]  # reference lookups, one by one (test side only)
    assert not ts.has_error(), ts.geterror()
    return np.asarray(values)


def test_latlong_lookup_matches_openimageio_environment(tmp_path):
    g = np.random.default_rng(0)
    image = g.random((16, 32, 3)).astype(np.float32)  # random: every texel counts
    path = _write_latlong_tiff(tmp_path / "env.tif", image)
    dirs = g.normal(size=(300, 3))
    dirs[:10] = [[1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1], [0.3, 0.95, 0.1],
                 [0.2, -0.97, -0.1], [1e-3, 0.2, -1], [-1e-3, 0.2, -1], [0.7, 0.1, 0.7],
                 [-0.5, -0.5, 0.2]]
    ref = _oiio_environment(path, dirs, 3)
    lat = torch.from_numpy(image).permute(2, 0, 1)[None]
    got = cm.sample_latlong(lat, torch.from_numpy(dirs).float().T[None])[0].T.numpy()
    assert np.abs(got - ref).max() < 2e-5


def test_latlong_to_cubemap_matches_openimageio_at_texel_centres(tmp_path):
    g = np.random.default_rng(1)
    image = g.random((12, 24, 2)).astype(np.float32)
    path = _write_latlong_tiff(tmp_path / "env2.tif", image)
    # An even face size: no texel centre lies exactly on a pole, where OpenImageIO skips its
    # pole fade at t == 1 exactly (a single point; the limit from every side is ours, below).
    faces = cm.latlong_to_cubemap(torch.from_numpy(image).permute(2, 0, 1)[None], face_size=6)
    assert faces.shape == (1, 6, 2, 6, 6)
    dirs = cm.face_directions(6, dtype=torch.float64).permute(0, 2, 3, 1).reshape(-1, 3).numpy()
    ref = _oiio_environment(path, dirs, 2).reshape(6, 6, 6, 2)
    got = faces[0].permute(0, 2, 3, 1).numpy()
    assert np.abs(got - ref).max() < 2e-5
    near_poles = np.array([[1e-4, -1, 0], [0, -1, 1e-3], [0.02, -1, 0.01], [0, 1, 0],
                           [1e-3, 1, -1e-3]])
    lat = torch.from_numpy(image).permute(2, 0, 1)[None]
    got = cm.sample_latlong(lat, torch.from_numpy(near_poles).float().T[None])[0].T.numpy()
    assert np.abs(got - _oiio_environment(path, near_poles, 2)).max() < 2e-5


def test_latlong_conventions_y_up_centre_is_plus_z():
    s, t = cm.direction_to_latlong(torch.tensor([[0., 0, 1], [1., 0, 0], [-1., 0, 0],
                                                 [0., 1, 0]]).T[None])
    torch.testing.assert_close(s[0, :3], torch.tensor([0.5, 0.25, 0.75]))
    assert abs(float(t[0, 3])) < 1e-7
    r = cm.latlong_to_direction(torch.rand(1, 50), torch.rand(1, 50))
    s2, t2 = cm.direction_to_latlong(r)
    back = cm.latlong_to_direction(s2, t2)
    torch.testing.assert_close(back, r, atol=1e-5, rtol=0)


def test_smooth_environment_through_latlong_import_within_1e2():
    height = 256
    kw = {"dtype": torch.float64}
    t = (torch.arange(height, **kw) + 0.5) / height
    s = (torch.arange(2 * height, **kw) + 0.5) / (2 * height)
    tt, ss = torch.meshgrid(t, s, indexing="ij")
    latlong = smooth_env(cm.latlong_to_direction(ss[None], tt[None]))
    env = ro.CubeMap.from_latlong(latlong.float())
    assert env.face_size == 128
    d = random_directions(20000, seed=5, dtype=torch.float32)
    err = (env.sample(d) - smooth_env(d)).abs().max().item()
    assert err < 1e-2, err


def test_cubemap_to_latlong_reproduces_the_function():
    faces = env_faces(64)
    lat = cm.cubemap_to_latlong(faces)
    assert lat.shape == (1, 3, 128, 256)
    kw = {"dtype": torch.float64}
    t = (torch.arange(128, **kw) + 0.5) / 128
    s = (torch.arange(256, **kw) + 0.5) / 256
    tt, ss = torch.meshgrid(t, s, indexing="ij")
    truth = smooth_env(cm.latlong_to_direction(ss[None], tt[None]))
    assert (lat - truth).abs().max().item() < 5e-3


# -- layouts ----------------------------------------------------------------------------------

@pytest.mark.parametrize("layout,shape", [("horizontal", (3, 4)), ("vertical", (4, 3))])
def test_cross_round_trip_and_seamless_layout(layout, shape):
    S = 8
    faces = torch.rand(2, 6, 3, S, S)
    cross = cm.cubemap_to_cross(faces, layout, fill=-1.0)
    assert cross.shape == (2, 3, shape[0] * S, shape[1] * S)
    torch.testing.assert_close(cm.cross_to_cubemap(cross), faces)
    torch.testing.assert_close(cm.cross_to_cubemap(cross, layout), faces)
    # Geometry: lay out the unit direction of every texel; across every boundary between two
    # faces of the cross, neighbouring pixels look in neighbouring directions (one texel
    # apart), as they do inside a face.
    dirs = cm.face_directions(S, dtype=torch.float64)
    dirs = (dirs / dirs.norm(dim=1, keepdim=True))[None]
    img = cm.cubemap_to_cross(dirs, layout, fill=float("nan"))[0]  # (3, rows, cols)
    max_step = 2.0 / S * 1.01  # the largest texel spacing (rad), at a face's centre
    for axis in (1, 2):
        a = img.narrow(axis, 0, img.shape[axis] - 1)
        b = img.narrow(axis, 1, img.shape[axis] - 1)
        both = torch.isfinite(a).all(0) & torch.isfinite(b).all(0)
        angle = torch.arccos((a * b).sum(0).clamp(-1, 1))[both]
        assert angle.max().item() < max_step


def test_split_and_stack_faces():
    faces = torch.rand(1, 6, 3, 4, 4)
    parts = cm.split_faces(faces)
    assert len(parts) == 6 and parts[2].shape == (1, 3, 4, 4)
    torch.testing.assert_close(cm.stack_faces(parts), faces)
    with pytest.raises(ValueError, match=r"stack_faces: `images` must be six images of one shape"):
        cm.stack_faces(parts[:5] + [torch.rand(1, 3, 5, 5)])
    with pytest.raises(ValueError, match=r"stack_faces: `images` must be a sequence of six"):
        cm.stack_faces(parts[:5])


# -- reflection -------------------------------------------------------------------------------

def test_reflect_is_glsl_reflect():
    incident = torch.tensor([[1.0, -1.0, 0.0]]) / math.sqrt(2)
    normal = torch.tensor([[0.0, 1.0, 0.0]])
    torch.testing.assert_close(cm.reflect(incident, normal), torch.tensor([[1.0, 1.0, 0.0]])
                               / math.sqrt(2))
    g = torch.Generator().manual_seed(2)
    i = torch.randn(2, 3, 4, 4, generator=g)
    n = torch.randn(2, 3, 4, 4, generator=g)
    n = n / n.norm(dim=1, keepdim=True)
    r = cm.reflect(i, n)
    torch.testing.assert_close(r.norm(dim=1), i.norm(dim=1))            # a mirror keeps length
    torch.testing.assert_close((r * n).sum(1), -(i * n).sum(1))         # flips the normal part
    torch.testing.assert_close(cm.reflect(r, n), i)                     # an involution


# -- bad input --------------------------------------------------------------------------------

def test_check_faces_errors():
    with pytest.raises(ValueError, match=r"CubeMap: `faces` must be a 5-D tensor of shape "
                       r"\(B, 6, C, S, S\).*add a batch dimension.*but got shape \(6, 3, 4, 4\)"):
        ro.CubeMap(torch.rand(6, 3, 4, 4))
    with pytest.raises(ValueError, match=r"with 6 faces.*but got shape \(1, 5, 3, 4, 4\)"):
        ro.CubeMap(torch.rand(1, 5, 3, 4, 4))
    with pytest.raises(ValueError, match=r"square faces.*but got faces of 4 x 5 texels"):
        ro.CubeMap(torch.rand(1, 6, 3, 4, 5))
    with pytest.raises(TypeError, match=r"float32 or float64.*but got dtype torch.uint8"):
        ro.CubeMap(torch.zeros(1, 6, 3, 4, 4, dtype=torch.uint8))
    with pytest.raises(TypeError, match=r"`faces` must be a torch.Tensor"):
        cm.sample_cubemap(np.zeros((1, 6, 3, 4, 4)), torch.randn(1, 3, 2))


def test_direction_and_layout_errors():
    faces = torch.rand(1, 6, 3, 4, 4)
    with pytest.raises(ValueError, match=r"sample_cubemap: `directions` must be of shape "
                       r"\(B, 3, \.\.\.\).*but got shape \(1, 4, 4, 3\)"):
        cm.sample_cubemap(faces, torch.randn(1, 4, 4, 3))
    with pytest.raises(ValueError, match=r"face_to_direction: `face` must be in 0..5.*but got "
                       r"values in \[0, 6\]"):
        cm.face_to_direction(torch.tensor([0, 6]), torch.rand(2), torch.rand(2))
    with pytest.raises(TypeError, match=r"`face` must be an integer face index"):
        cm.face_to_direction(torch.tensor([0.0]), torch.rand(1), torch.rand(1))
    with pytest.raises(ValueError, match=r"cross_to_cubemap: `image` must be a cross.*but got "
                       r"10 x 10 pixels"):
        cm.cross_to_cubemap(torch.rand(1, 3, 10, 10))
    with pytest.raises(ValueError, match=r"`layout` must be one of 'horizontal', 'vertical'"):
        cm.cubemap_to_cross(faces, "diagonal")
    with pytest.raises(ValueError, match=r"latlong_to_cubemap: `face_size` must be a positive"):
        cm.latlong_to_cubemap(torch.rand(1, 3, 8, 16), face_size=0)
    with pytest.raises(ValueError, match=r"cubemap_to_latlong: `height` must be a positive"):
        cm.cubemap_to_latlong(faces, height=-2)


def test_cached_atlas_follows_in_place_edits():
    faces = torch.rand(1, 6, 3, 4, 4)
    d = torch.randn(1, 3, 50)
    before = cm.sample_cubemap(faces, d)
    faces.mul_(2.0)  # bumps the version counter: the cached padded atlas must not be reused
    torch.testing.assert_close(cm.sample_cubemap(faces, d), 2 * before)


# -- placing an environment in the world ----------------------------------------------------

def _random_rotation(seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed),
                                       dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.linalg.det(q) > 0 else -q


@pytest.mark.parametrize("up", [(0, -1, 0), (0, 1, 0), (1, 0, 0), (0.3, -2, 0.5),
                                (0, 0, -1), (0, 0, 1)])
@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, -90.0])
def test_environment_rotation_takes_the_environment_up_to_up(up, yaw_deg):
    R = cm.environment_rotation(up, yaw_deg)
    up_unit = torch.tensor(up, dtype=torch.float64)
    up_unit = up_unit / up_unit.norm()
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert float(torch.linalg.det(R)) == pytest.approx(1.0)
    assert torch.allclose(R @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), up_unit,
                          atol=1e-12)
    # The yaw turns about up, right-handed: the yawed frame's forward is the unyawed one
    # turned by yaw_deg about up.
    forward0 = cm.environment_rotation(up, 0.0)[:, 2]
    forward = R[:, 2]
    cos = float(forward0 @ forward)
    sin = float(torch.linalg.cross(forward0, forward) @ up_unit)
    assert math.degrees(math.atan2(sin, cos)) == pytest.approx(yaw_deg, abs=1e-9)


def test_environment_rotation_opposite_up_keeps_looking_along_plus_z():
    R = cm.environment_rotation((0, -1, 0))
    assert torch.equal(R, torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)))
    assert torch.equal(cm.environment_rotation((0, -1, 0), native_up=(0, -1, 0)),
                       torch.eye(3, dtype=torch.float64))


@pytest.mark.parametrize("seed", range(3))
def test_rotated_cubemap_shows_the_analytic_environment_turned(seed):
    """new(d) = env(R^T d) for an analytic environment, to its resampling error."""
    R = _random_rotation(seed)
    rotated = ro.CubeMap(env_faces(48)).rotated(R)
    d = random_directions(500, seed)
    truth = smooth_env(torch.einsum("ji,bjn->bin", R, d))
    assert (rotated.sample(d) - truth).abs().max() < 1e-2
    # ... and close to one lookup of the unrotated cube map along R^T d.
    direct = ro.CubeMap(env_faces(48)).sample(torch.einsum("ji,bjn->bin", R, d))
    assert (rotated.sample(d) - direct).abs().max() < 1e-2


def test_quarter_turns_move_texels_exactly_and_a_batch_of_rotations_gives_a_batch():
    faces = torch.rand(1, 6, 3, 5, 5, dtype=torch.float64)
    quarter = cm.environment_rotation((1, 0, 0))
    assert torch.allclose(cm.rotate_cubemap(faces, quarter),
                          cm.rotate_cubemap(faces, quarter).round(decimals=12), atol=0)
    back = cm.rotate_cubemap(cm.rotate_cubemap(faces, quarter), quarter.T)
    assert (back - faces).abs().max() < 1e-12
    rotations = torch.stack([torch.eye(3, dtype=torch.float64), quarter])
    both = ro.CubeMap(faces).rotated(rotations)
    assert both.batch == 2
    assert torch.allclose(both.faces[0], faces[0], atol=1e-12)
    assert torch.allclose(both.faces[1], cm.rotate_cubemap(faces, quarter)[0])


def test_latlong_import_with_rotation_samples_the_map_once():
    """from_latlong(rotation=R) equals the lat-long sampled along R^T d, and agrees with
    importing first and rotating after (which resamples twice)."""
    height = 32
    i, j = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(2 * height, dtype=torch.float64), indexing="ij")
    dirs = cm.latlong_to_direction(((j + 0.5) / (2 * height))[None],
                                   ((i + 0.5) / height)[None])
    image = smooth_env(dirs)
    R = _random_rotation(7)
    once = ro.CubeMap.from_latlong(image, 24, rotation=R)
    world = cm.face_directions(24, dtype=torch.float64).permute(1, 0, 2, 3)[None]
    expected = cm.sample_latlong(image, torch.einsum("ji,bjfhw->bifhw", R, world))
    assert torch.allclose(once.faces, expected.permute(0, 2, 1, 3, 4), atol=1e-12)
    twice = ro.CubeMap.from_latlong(image, 24).rotated(R)
    assert (once.faces - twice.faces).abs().max() < 2e-2


def test_environment_rotation_errors():
    with pytest.raises(ValueError, match=r"environment_rotation: `up` must be a finite "
                       r"non-zero 3-vector, but got \(0, 0, 0\)"):
        cm.environment_rotation((0, 0, 0))
    with pytest.raises(ValueError, match=r"environment_rotation: `yaw_deg` must be a finite"):
        cm.environment_rotation((0, 1, 0), float("nan"))
    with pytest.raises(ValueError, match=r"rotate_cubemap: `rotation` must be a rotation"):
        cm.rotate_cubemap(torch.rand(1, 6, 3, 4, 4), torch.diag(torch.tensor([1.0, 1, -1])))
    with pytest.raises(ValueError, match=r"rotate_cubemap: `rotation` must be of shape"):
        cm.rotate_cubemap(torch.rand(1, 6, 3, 4, 4), torch.eye(4))
