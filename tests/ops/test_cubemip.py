"""Filtered cube-map lookups (reliefops/_cubemip.py) against exact expectations: the
pyramid's levels, OpenGL's level of detail of a pinhole's directions, each level seamless,
the anisotropic lookup's reductions, batches, and glossy prefiltering of a linear
environment (whose Phong-lobe average is analytic)."""

from __future__ import annotations

import math

import pytest
import torch

import reliefops as ro
from reliefops.ops import cubemap as cm

F64 = torch.float64


def _pinhole_directions(focal: float, size: int = 16, dtype=F64):
    """Directions of a pinhole camera looking along +z, ``(1, 3, size, size)``."""
    centre = (size - 1) / 2
    ys, xs = torch.meshgrid(torch.arange(size, dtype=dtype) - centre,
                            torch.arange(size, dtype=dtype) - centre, indexing="ij")
    return torch.stack([xs, ys, torch.full_like(xs, focal)])[None]


def test_the_pyramid_halves_down_to_one_texel_by_area_averages():
    faces = torch.rand(2, 6, 3, 8, 8, dtype=F64)
    levels = cm.mip_levels(faces)
    assert [level.shape[-1] for level in levels] == [8, 4, 2, 1]
    assert levels[0] is faces
    torch.testing.assert_close(levels[1][:, :, :, 0, 0], faces[:, :, :, :2, :2].mean((-1, -2)))
    torch.testing.assert_close(levels[-1][..., 0, 0], faces.mean((-1, -2)))
    assert [level.shape[-1] for level in cm.mip_levels(torch.rand(1, 6, 1, 6, 6))] == [6, 3, 1]


@pytest.mark.parametrize("size,focal,expected", [(128, 64.0, 0.0), (512, 64.0, 2.0),
                                                 (512, 16.0, 4.0), (64, 256.0, 0.0)])
def test_level_of_detail_of_a_pinhole_follows_opengls_rule(size, focal, expected):
    """At the image centre a pixel spans 1 / focal of the +Z face's [-1, 1] coordinate:
    rho = (S / 2) / focal texels, lod = log2(rho) clamped at 0."""
    lod = cm.environment_lod(_pinhole_directions(focal), size)
    assert float(lod[0, 8, 8]) == pytest.approx(expected, abs=1e-6)
    assert float(cm.environment_lod(_pinhole_directions(focal), size, bias=-1.0)[0, 8, 8]) \
        == pytest.approx(max(expected - 1, 0.0), abs=1e-6)


def test_a_lone_pixel_or_invalid_neighbours_lend_no_derivative():
    d = _pinhole_directions(4.0, 5)
    valid = torch.zeros(1, 1, 5, 5, dtype=torch.bool)
    valid[0, 0, 2, 2] = True
    dx, dy = cm.direction_derivatives(d, valid)
    assert float(dx.abs().max()) == 0 and float(dy.abs().max()) == 0
    valid[0, 0, 2, 3] = True  # one neighbour to the right: the forward difference
    dx, _ = cm.direction_derivatives(d, valid)
    torch.testing.assert_close(dx[0, :, 2, 2], d[0, :, 2, 3] - d[0, :, 2, 2])


def test_a_crease_does_not_widen_the_footprint_beside_it():
    """Directions jump between columns 3 and 4 (a crease): each side takes the difference
    toward its own side."""
    d = _pinhole_directions(32.0, 8)
    d[:, 0, :, 4:] = d[:, 0, :, 4:] + 20.0  # ~30 degrees to the side
    dx, _ = cm.direction_derivatives(d)
    torch.testing.assert_close(dx[0, :, 3, 3], d[0, :, 3, 3] - d[0, :, 3, 2])
    torch.testing.assert_close(dx[0, :, 3, 4], d[0, :, 3, 5] - d[0, :, 3, 4])


@pytest.mark.parametrize("level", [0, 1, 2, 3, 4])
def test_each_level_is_the_bilinear_lookup_of_that_pyramid_level(level):
    faces = torch.rand(1, 6, 3, 16, 16, dtype=F64)
    d = torch.randn(1, 3, 20, 20, dtype=F64)
    got = cm.sample_cubemap_lod(faces, d, torch.full((1, 20, 20), float(level), dtype=F64))
    torch.testing.assert_close(got, cm.sample_cubemap(cm.mip_levels(faces)[level], d))
    half = cm.sample_cubemap_lod(faces, d, torch.full((1, 20, 20), level + 0.25, dtype=F64))
    if level < 4:
        upper = cm.sample_cubemap(cm.mip_levels(faces)[level + 1], d)
        torch.testing.assert_close(half, 0.75 * got + 0.25 * upper)


@pytest.mark.parametrize("level", [0.0, 1.5, 3.0])
def test_every_level_is_seamless_across_face_edges_and_corners(level):
    faces = torch.rand(1, 6, 3, 8, 8, dtype=F64)
    eps = 1e-7
    points = []
    for edge in ([1.0, 1.0, 0.3], [1.0, -0.2, 1.0], [-0.4, 1.0, -1.0], [1.0, 1.0, 1.0],
                 [-1.0, -1.0, 1.0]):
        e = torch.tensor(edge, dtype=F64)
        for axis in range(3):  # nudge each component: crosses to the neighbouring face
            for sign in (-1, 1):
                nudged = e.clone()
                nudged[axis] += sign * eps
                points.append(nudged)
    d = torch.stack(points).T.reshape(1, 3, -1, 6)
    got = cm.sample_cubemap_lod(faces, d, torch.full((1, d.shape[2], 6), level, dtype=F64))
    spread = got.amax(-1) - got.amin(-1)
    assert float(spread.max()) < 1e-5


def test_the_anisotropic_lookup_reduces_to_trilinear_and_averages_along_the_major_axis():
    faces = torch.rand(1, 6, 3, 32, 32, dtype=F64)
    d = _pinhole_directions(20.0, 6)
    dx, dy = cm.direction_derivatives(d)
    iso = cm.sample_cubemap_grad(faces, d, dx, dy)  # a pinhole's footprint is ~square
    torch.testing.assert_close(iso, cm.sample_cubemap_lod(faces, d, cm.environment_lod(d, 32)),
                               atol=0.02, rtol=0)
    trilinear = cm.sample_cubemap_grad(faces, d, 4 * dx, dy, max_anisotropy=1)
    torch.testing.assert_close(trilinear, cm.sample_cubemap_lod(
        faces, d, cm.environment_lod(d, 32, bias=2.0)), atol=1e-3, rtol=0)
    # a footprint 4x longer along x: four lookups spread along dR/dx at the minor's level
    aniso = cm.sample_cubemap_grad(faces, d, 4 * dx, dy, max_anisotropy=4)
    lod = cm.environment_lod(d, 32)
    expected = sum(cm.sample_cubemap_lod(faces, d + ((k + 0.5) / 4 - 0.5) * 4 * dx, lod)
                   for k in range(4)) / 4
    torch.testing.assert_close(aniso[..., 1:-1, 1:-1], expected[..., 1:-1, 1:-1], atol=0.03,
                               rtol=0)


def test_batches_broadcast_and_equal_the_loop():
    faces = torch.rand(3, 6, 2, 8, 8, dtype=F64)
    d = torch.randn(3, 3, 5, 7, dtype=F64)
    together = cm.sample_cubemap_filtered(faces, d)
    for b in range(3):
        torch.testing.assert_close(together[b:b + 1],
                                   cm.sample_cubemap_filtered(faces[b:b + 1], d[b:b + 1]))
    one_env = cm.sample_cubemap_filtered(faces[:1], d)
    for b in range(3):
        torch.testing.assert_close(one_env[b:b + 1],
                                   cm.sample_cubemap_filtered(faces[:1], d[b:b + 1]))
    assert together.dtype == F64
    assert cm.sample_cubemap_filtered(faces.float(), d.float()).dtype == torch.float32
    empty = cm.sample_cubemap_filtered(faces[:1], torch.zeros(0, 3, 5, 7, dtype=F64))
    assert empty.shape == (0, 2, 5, 7)


def test_zero_and_non_finite_directions_give_zero_and_no_nan_gradient():
    faces = torch.rand(1, 6, 3, 8, 8, dtype=F64, requires_grad=True)
    d = torch.randn(1, 3, 4, 4, dtype=F64)
    d[0, :, 0, 0] = 0.0
    d[0, 0, 1, 1] = math.nan
    d.requires_grad_(True)
    out = cm.sample_cubemap_filtered(faces, d)
    assert float(out[0, :, 0, 0].detach().abs().max()) == 0
    assert float(out[0, :, 1, 1].detach().abs().max()) == 0
    out.sum().backward()
    assert bool(torch.isfinite(faces.grad).all()) and bool(torch.isfinite(d.grad).all())


def test_gradcheck_of_the_filtered_lookup_in_faces_and_directions():
    """The level of detail (and the anisotropic count) carries no gradient: in the faces the
    filtered lookup is linear; in the directions the trilinear lookup at a fixed level is
    what differentiates."""
    faces = torch.rand(1, 6, 1, 4, 4, dtype=F64, requires_grad=True)
    d = torch.randn(1, 3, 2, 3, dtype=F64)
    dx, dy = cm.direction_derivatives(d)
    assert torch.autograd.gradcheck(
        lambda f: cm.sample_cubemap_grad(f, d, dx, dy), (faces,), eps=1e-6, atol=1e-5,
        fast_mode=True)
    lod = torch.full((1, 2, 3), 0.6, dtype=F64)
    assert torch.autograd.gradcheck(lambda f, r: cm.sample_cubemap_lod(f, r, lod),
                                    (faces, d.clone().requires_grad_(True)), eps=1e-6,
                                    atol=1e-5)


@pytest.mark.parametrize("roughness", [0.35, 0.6, 1.0])
def test_prefiltering_a_linear_environment_scales_it_by_the_lobes_mean_cosine(roughness):
    """For c(d) = a . d + b the normalised Phong lobe gives a . e (n + 1) / (n + 2) + b."""
    size = 16
    directions = cm.face_directions(size, dtype=F64)
    directions = directions / directions.norm(dim=1, keepdim=True)
    a = torch.tensor([0.3, -0.2, 0.4], dtype=F64)
    linear = 0.5 + (a.view(1, 3, 1, 1) * directions).sum(1)
    faces = linear[None, :, None].expand(1, 6, 2, size, size).contiguous()
    out = cm.prefilter_cubemap(faces, roughness)
    n = cm.phong_exponent(roughness)
    out_dirs = cm.face_directions(out.shape[-1], dtype=F64)
    out_dirs = out_dirs / out_dirs.norm(dim=1, keepdim=True)
    expected = 0.5 + (a.view(1, 3, 1, 1) * out_dirs).sum(1) * (n + 1) / (n + 2)
    tolerance = 0.002 if roughness < 1 else 0.01  # the hemisphere's edge on coarse texels
    torch.testing.assert_close(out[0, :, 0], expected, atol=tolerance, rtol=0)
    torch.testing.assert_close(out[0, :, 1], out[0, :, 0])


def test_prefiltering_keeps_constants_and_a_mirror_is_the_map_itself():
    faces = torch.full((2, 6, 3, 8, 8), 0.7, dtype=F64)
    torch.testing.assert_close(cm.prefilter_cubemap(faces, 0.5),
                               torch.full_like(cm.prefilter_cubemap(faces, 0.5), 0.7))
    assert cm.prefilter_cubemap(faces, 0.0) is faces
    env = ro.CubeMap(faces)
    assert env.prefiltered(0.5).faces.shape[:3] == (2, 6, 3)


def test_bad_arguments_name_the_op_and_what_was_expected():
    faces = torch.rand(1, 6, 3, 8, 8)
    d = torch.randn(1, 3, 4, 4)
    with pytest.raises(ValueError, match=r"prefilter_cubemap: `roughness` must be in \[0, 1\], "
                                         r"but got 1.5"):
        cm.prefilter_cubemap(faces, 1.5)
    with pytest.raises(ValueError, match=r"prefilter_cubemap: `face_size` must be at most "
                                         r"the cube map's face size 8"):
        cm.prefilter_cubemap(faces, 0.5, face_size=16)
    with pytest.raises(TypeError, match=r"environment_lod: `face_size` must be a positive int"):
        cm.environment_lod(d, 8.0)
    with pytest.raises(ValueError, match=r"environment_lod: `directions` must be of shape "
                                         r"\(B, 3, h, w\)"):
        cm.environment_lod(torch.randn(1, 3, 4), 8)
    with pytest.raises(ValueError, match=r"sample_cubemap_grad: `max_anisotropy` must be one "
                                         r"of 1, 2, 4, 8, 16, but got 3"):
        cm.sample_cubemap_grad(faces, d, d, d, max_anisotropy=3)
    with pytest.raises(ValueError, match=r"sample_cubemap_grad: `dRdx` must be shaped like "
                                         r"directions"):
        cm.sample_cubemap_grad(faces, d, d[..., :2], d)
    with pytest.raises(ValueError, match=r"sample_cubemap_lod: `lod` must be a tensor "
                                         r"broadcasting to"):
        cm.sample_cubemap_lod(faces, d, torch.zeros(2, 5))


def test_render_refuses_bad_lookup_options():
    tex = ro.ReliefTexture(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8))
    frame = ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0))
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    cam = ro.Camera.look_at([0.3, -0.4, -2.0], [0.0, 0, 0], [0.0, -1, 0], K, (16, 16))
    env = ro.CubeMap(torch.rand(1, 6, 3, 8, 8))
    light = ro.DirectionalLight([0.0, 0, -1.0], [1.0, 1, 1])
    with pytest.raises(ValueError, match=r"shade: `env_filter` must be one of 'mip', 'point', "
                                         r"but got 'box'"):
        ro.render(tex, frame, cam, shading="reflect", env=env, env_filter="box")
    with pytest.raises(ValueError, match=r"shade: `roughness` must be in \[0, 1\], but got 2"):
        ro.render(tex, frame, cam, shading="reflect", env=env, roughness=2.0)
    with pytest.raises(ValueError, match=r"shade: `roughness` must be a shading=\"reflect\" "
                                         r"option"):
        ro.render(tex, frame, cam, shading="lambert", lights=light, roughness=0.5)
    with pytest.raises(TypeError, match=r"shade: `env_lod_bias` must be a real number"):
        ro.render(tex, frame, cam, shading="reflect", env=env, env_lod_bias="sharp")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("batches", [(1, 1), (1, 3), (3, 3), (3, 1)], ids=str)
@pytest.mark.parametrize("options", [{}, {"bias": -1.5}, {"max_anisotropy": 1},
                                     {"bias": 0.7, "max_anisotropy": 16},
                                     {"min_footprint": 3.0}], ids=str)
def test_the_compiled_lookup_is_the_torch_reference(dtype, batches, options):
    """reliefops/engines/envmap_cpu.py against the torch ops, with masks, zero and
    non-finite directions, creases, both batch broadcasts, every anisotropy limit."""
    from reliefops import engines
    from reliefops.engines import envmap_cpu
    if not envmap_cpu.AVAILABLE:
        pytest.skip("numba is not installed")
    faces_batch, directions_batch = batches
    g = torch.Generator().manual_seed(11)
    faces = torch.rand(faces_batch, 6, 3, 16, 16, generator=g, dtype=dtype)
    d = _pinhole_directions(9.0, 12, dtype).expand(directions_batch, -1, -1, -1).clone()
    d = d + 0.3 * torch.randn(d.shape, generator=g, dtype=dtype)
    d[:, 0, :, 7:] += 6.0                      # a crease
    d[:, :, 2, 2] = 0.0                        # a zero direction
    d[:, 1, 5, 5] = math.nan                   # a non-finite one
    d[:, 2, 9, 1] = math.inf
    valid = torch.rand(directions_batch, 1, 12, 12, generator=g) > 0.15
    assert engines.select("env_lookup", device="cpu").compiled
    compiled = cm.sample_cubemap_filtered(faces, d, valid, **options)
    with engines.forced("torch", stages=("env_lookup",)):
        reference = cm.sample_cubemap_filtered(faces, d, valid, **options)
    assert compiled.dtype == dtype and compiled.shape == reference.shape
    atol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(compiled, reference, atol=atol, rtol=0)
    grad_faces = faces.clone().requires_grad_(True)
    assert not engines.select("env_lookup", device="cpu", needs_grad=True).compiled
    cm.sample_cubemap_filtered(grad_faces, d, valid, **options).sum().backward()
    assert grad_faces.grad is not None
