"""Normals, lighting, self-shadowing and reflection against analytic truth."""

from __future__ import annotations

import math

import kornia
import pytest
import torch

import reliefops as ro
from reliefops.ops import cubemap as cm
from reliefops.ops import shading as sh
from reliefops.ops.shading import SurfaceSample

DTYPE = torch.float64


def smooth_env(directions: torch.Tensor) -> torch.Tensor:
    d = directions / directions.norm(dim=1, keepdim=True)
    x, y, z = d.unbind(1)
    return torch.stack([0.5 + 0.4 * x * y + 0.1 * z, 0.5 + 0.3 * torch.sin(2.0 * z + x),
                        0.4 + 0.2 * x + 0.25 * y * y], dim=1)


def env_map(size: int = 64, dtype=DTYPE) -> ro.CubeMap:
    return ro.CubeMap(smooth_env(cm.face_directions(size, dtype=dtype))[None])


def unit(v: torch.Tensor, dim: int = 1) -> torch.Tensor:
    return v / v.norm(dim=dim, keepdim=True)


def axis_frame(size=(2.0, 1.0), height=0.3) -> ro.ReliefFrame:
    """u along +x (length size[0]), v along +y, relief toward +z."""
    return ro.ReliefFrame(torch.zeros(3, dtype=DTYPE), torch.tensor([size[0], 0, 0], dtype=DTYPE),
                          torch.tensor([0, size[1], 0], dtype=DTYPE),
                          torch.tensor([0, 0, height], dtype=DTYPE))


def make_surface(h=6, w=7, batch=1, seed=0, albedo_channels=3, mask=None) -> SurfaceSample:
    """Random visible points above the plane z = 0, seen from a camera at z = 3."""
    g = torch.Generator().manual_seed(seed)
    frame = axis_frame().expand(batch)
    coords = torch.stack([torch.rand(batch, h, w, generator=g, dtype=DTYPE) * 32,
                          torch.rand(batch, h, w, generator=g, dtype=DTYPE) * 16], dim=1)
    position = torch.cat([coords[:, :1] / 16, coords[:, 1:] / 16,
                          torch.rand(batch, 1, h, w, generator=g, dtype=DTYPE) * 0.3], dim=1)
    normal = unit(torch.randn(batch, 3, h, w, generator=g, dtype=DTYPE) * 0.3
                  + torch.tensor([0, 0, 1.0], dtype=DTYPE).view(1, 3, 1, 1))
    albedo = torch.rand(batch, albedo_channels, h, w, generator=g, dtype=DTYPE)
    if mask is None:
        mask = torch.ones(batch, 1, h, w, dtype=torch.bool)
    center = torch.tensor([[0.8, 0.4, 3.0]], dtype=DTYPE).expand(batch, 3)
    view_axis = unit(torch.tensor([[0.1, 0.0, -1.0]], dtype=DTYPE), -1).expand(batch, 3)
    return SurfaceSample(albedo=albedo, normal=normal, position=position, mask=mask,
                         coords=coords, camera_center=center, view_axis=view_axis,
                         displacement=torch.zeros(batch, 1, 16, 32, dtype=DTYPE), frame=frame)


def sun(direction=(0.3, -0.2, 1.0), color=(1.0, 0.8, 0.6)) -> ro.DirectionalLight:
    return ro.DirectionalLight(torch.tensor(direction, dtype=DTYPE),
                               torch.tensor(color, dtype=DTYPE))


# -- normals ----------------------------------------------------------------------------------

def test_tangent_to_world_maps_the_tangent_frame_onto_the_axes():
    theta = 0.7
    c, s_ = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]], dtype=DTYPE)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=DTYPE), (2.0, 0.5), 0.3, rotation=rot)
    basis = torch.eye(3, dtype=DTYPE)[None, :, None, :]  # (1, 3, 1, 3): three tangent normals
    world = sh.tangent_to_world(basis, frame)[0, :, 0].T  # (3 normals, xyz)
    torch.testing.assert_close(world[0], unit(frame.u_axis, -1)[0])
    torch.testing.assert_close(world[1], unit(frame.v_axis, -1)[0])
    torch.testing.assert_close(world[2], unit(frame.height, -1)[0])


def test_tangent_to_world_normalises_and_keeps_zeros_without_nan_gradient():
    frame = axis_frame()
    n = torch.tensor([[0.0, 0.0, 5.0], [0.0, 0.0, 0.0], [3.0, 0.0, 4.0]],
                     dtype=DTYPE).T.reshape(1, 3, 1, 3).requires_grad_(True)
    world = sh.tangent_to_world(n, frame)
    torch.testing.assert_close(world[0, :, 0, 0], torch.tensor([0, 0, 1.0], dtype=DTYPE))
    torch.testing.assert_close(world[0, :, 0, 2], torch.tensor([0.6, 0, 0.8], dtype=DTYPE))
    assert torch.equal(world[0, :, 0, 1], torch.zeros(3, dtype=DTYPE))
    world.sum().backward()
    assert torch.isfinite(n.grad).all()
    assert torch.equal(n.grad[0, :, 0, 1], torch.zeros(3, dtype=DTYPE))


def test_normals_from_displacement_of_a_plane_are_exact():
    # d = alpha u / W + beta v / H on an axis frame: z = hz d, x = Lx u / W, y = Ly v / H, so
    # the surface z = hz (alpha x / Lx + beta y / Ly) has normal ~ (-hz alpha / Lx,
    # -hz beta / Ly, 1).
    H, W, Lx, Ly, hz, alpha, beta = 9, 12, 2.0, 1.0, 0.3, 0.8, -0.5
    u = torch.arange(W, dtype=DTYPE) + 0.5
    v = torch.arange(H, dtype=DTYPE) + 0.5
    disp = (alpha * u[None, :] / W + beta * v[:, None] / H + 0.5)[None, None] * 0.6
    frame = axis_frame((Lx, Ly), hz)
    n = sh.normals_from_displacement(disp, frame)
    expected = unit(torch.tensor([-hz * 0.6 * alpha / Lx, -hz * 0.6 * beta / Ly, 1.0],
                                 dtype=DTYPE), 0)
    torch.testing.assert_close(n[0, :, 1:-1, 1:-1], expected.view(3, 1, 1).expand(3, H - 2, W - 2))


def test_normals_from_displacement_face_the_height_side_for_any_handedness():
    disp = torch.rand(1, 1, 8, 8, dtype=DTYPE) * 0.5
    for height in (0.3, -0.3):  # right- and left-handed (u, v, height)
        frame = axis_frame(height=height)
        n = sh.normals_from_displacement(disp, frame)
        assert ((n[:, 2] * math.copysign(1, height)) > 0).all()
        torch.testing.assert_close(n.norm(dim=1), torch.ones(1, 8, 8, dtype=DTYPE))
    # Mirroring the height flips z and keeps the tangential parts (the same surface seen
    # from the other side of the frame).
    up = sh.normals_from_displacement(disp, axis_frame(height=0.3))
    down = sh.normals_from_displacement(disp, axis_frame(height=-0.3))
    torch.testing.assert_close(down[:, :2], up[:, :2])
    torch.testing.assert_close(down[:, 2], -up[:, 2])


def test_normals_from_displacement_use_kornia_central_differences():
    g = torch.Generator().manual_seed(1)
    disp = torch.rand(2, 1, 7, 9, generator=g, dtype=DTYPE)
    frame = axis_frame((1.5, 2.0), 0.4)
    grad = kornia.filters.spatial_gradient(disp, mode="diff", order=1)  # (B, 1, 2, H, W)
    d_u, d_v = grad[:, 0, 0], grad[:, 0, 1]
    # Axis frame: n ~ (-hz d_u W / Lx, -hz d_v H / Ly, 1).
    expected = unit(torch.stack([-0.4 * d_u * 9 / 1.5, -0.4 * d_v * 7 / 2.0,
                                 torch.ones_like(d_u)], dim=1))
    torch.testing.assert_close(sh.normals_from_displacement(disp, frame), expected)


def test_texel_normals_chooses_the_normal_map_when_given():
    frame = axis_frame()
    disp = torch.rand(1, 1, 4, 4, dtype=DTYPE) * 0.5
    up = torch.tensor([0, 0, 2.0], dtype=DTYPE).view(1, 3, 1, 1)
    normal = unit(torch.randn(1, 3, 4, 4, dtype=DTYPE) + up)
    with_map = ro.ReliefTexture(torch.rand(1, 3, 4, 4, dtype=DTYPE), disp, normal=normal)
    without = ro.ReliefTexture(torch.rand(1, 3, 4, 4, dtype=DTYPE), disp)
    torch.testing.assert_close(sh.texel_normals(with_map, frame),
                               sh.tangent_to_world(normal, frame))
    torch.testing.assert_close(sh.texel_normals(without, frame),
                               sh.normals_from_displacement(disp, frame))


def test_normal_map_decode_encode_and_directx_green():
    g = torch.Generator().manual_seed(2)
    n = unit(torch.randn(1, 3, 5, 5, generator=g, dtype=DTYPE)
             + torch.tensor([0, 0, 1.5], dtype=DTYPE).view(1, 3, 1, 1))
    for convention in ("opengl", "directx"):
        rgb = sh.encode_normal_map(n, convention)
        assert rgb.min() >= 0 and rgb.max() <= 1
        torch.testing.assert_close(sh.decode_normal_map(rgb, convention), n)
    gl = sh.encode_normal_map(n, "opengl")
    dx = sh.encode_normal_map(n, "directx")
    torch.testing.assert_close(dx[:, 1], 1 - gl[:, 1])
    torch.testing.assert_close(dx[:, [0, 2]], gl[:, [0, 2]])
    torch.testing.assert_close(gl, 0.5 * n + 0.5)
    # 8-bit files: n = 2 rgb - 1 is not unit after quantisation; decoding normalises.
    quantised = torch.round(gl * 255) / 255
    decoded = sh.decode_normal_map(quantised)
    torch.testing.assert_close(decoded.norm(dim=1), torch.ones(1, 5, 5, dtype=DTYPE))
    assert (decoded - n).abs().max() < 1e-2


# -- lighting ---------------------------------------------------------------------------------

def test_lambert_with_one_directional_light_is_exactly_the_formula():
    s = make_surface()
    light = sun(direction=(0.6, -0.3, 2.0))
    got = sh.shade("lambert", s, lights=light)
    d = light.direction / light.direction.norm()
    n_dot_l = (s.normal * d.view(1, 3, 1, 1)).sum(1, keepdim=True)
    expected = s.albedo * light.color.view(1, 3, 1, 1) * n_dot_l.clamp_min(0)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=0)


def test_lambert_sums_lights_with_ambient_and_point_falloff():
    s = make_surface(seed=3)
    lights = [sun(), ro.PointLight(torch.tensor([0.2, 0.9, 1.5], dtype=DTYPE),
                                   torch.tensor([0.5, 0.5, 1.0], dtype=DTYPE), attenuation=0.7)]
    got = sh.shade("lambert", s, lights=lights, ambient=0.1)
    d = unit(lights[0].direction, -1).view(1, 3, 1, 1)
    to_light = lights[1].position.view(1, 3, 1, 1) - s.position
    dist2 = (to_light**2).sum(1, keepdim=True)
    L = to_light / dist2.sqrt()
    irr = (0.1 + lights[0].color.view(1, 3, 1, 1) * (s.normal * d).sum(1, keepdim=True).clamp_min(0)
           + lights[1].color.view(1, 3, 1, 1) / (1 + 0.7 * dist2)
           * (s.normal * L).sum(1, keepdim=True).clamp_min(0))
    torch.testing.assert_close(got, s.albedo * irr)


def test_blinn_phong_against_hand_computed_values():
    # One pixel: N = z, light at 60 degrees in the xz plane, eye straight above.
    normal = torch.tensor([0, 0, 1.0], dtype=DTYPE).view(1, 3, 1, 1)
    albedo = torch.tensor([0.5, 0.2, 0.1], dtype=DTYPE).view(1, 3, 1, 1)
    light = ro.DirectionalLight(torch.tensor([math.sin(math.pi / 3), 0, math.cos(math.pi / 3)],
                                             dtype=DTYPE), torch.ones(3, dtype=DTYPE))
    view = torch.tensor([[0, 0, 1.0]], dtype=DTYPE)
    got = sh.blinn_phong(albedo, normal, light, view, ambient=0.05, specular=0.4, shininess=8)
    n_dot_l = 0.5
    n_dot_h = math.cos(math.pi / 6)  # the half vector bisects 0 and 60 degrees
    expected = albedo * (0.05 + n_dot_l) + 0.4 * n_dot_h**8
    torch.testing.assert_close(got, expected)
    # A light behind the surface gives neither diffuse nor specular light.
    behind = ro.DirectionalLight(torch.tensor([0.3, 0, -1.0], dtype=DTYPE),
                                 torch.ones(3, dtype=DTYPE))
    assert torch.equal(sh.blinn_phong(albedo, normal, behind, view), torch.zeros_like(albedo))


def test_phong_view_vector_follows_the_eye_mode():
    s = make_surface(seed=4)
    light = sun()
    got = sh.shade("phong", s, lights=light, eye="per_pixel", specular=0.3, shininess=5.0)
    view = unit(s.camera_center.view(1, 3, 1, 1) - s.position)
    torch.testing.assert_close(got, sh.blinn_phong(s.albedo, s.normal, light, view,
                                                   specular=0.3, shininess=5.0))
    got_c = sh.shade("phong", s, lights=light, eye="constant", specular=0.3, shininess=5.0)
    torch.testing.assert_close(got_c, sh.blinn_phong(s.albedo, s.normal, light, -s.view_axis,
                                                     specular=0.3, shininess=5.0))


# -- reflection -------------------------------------------------------------------------------

def test_reflect_shading_matches_the_analytic_environment_per_pixel():
    s = make_surface(h=16, w=16, seed=5)
    # random normals: neighbouring pixels reflect far apart, so the filtered lookup blurs;
    # the point lookup is the formula itself
    got = sh.shade("reflect", s, env=env_map(64), env_filter="point")
    incident = unit(s.position - s.camera_center.view(1, 3, 1, 1))
    r = incident - 2 * (s.normal * incident).sum(1, keepdim=True) * s.normal
    assert (got - smooth_env(r)).abs().max() < 5e-3


def test_reflect_shading_constant_eye_uses_the_view_axis():
    s = make_surface(h=8, w=8, seed=6)
    got = sh.shade("reflect", s, env=env_map(64), eye="constant", env_filter="point")
    incident = s.view_axis.view(1, 3, 1, 1)
    r = incident - 2 * (s.normal * incident).sum(1, keepdim=True) * s.normal
    assert (got - smooth_env(r)).abs().max() < 5e-3
    per_pixel = sh.shade("reflect", s, env=env_map(64), eye="per_pixel", env_filter="point")
    assert (got - per_pixel).abs().max() > 1e-2  # the two modes differ for a near camera


def test_reflectivity_blend_and_schlick_fresnel():
    s = make_surface(seed=7)
    env = env_map(16)
    mirror = sh.shade("reflect", s, env=env)
    half = sh.shade("reflect", s, env=env, reflectivity=0.25)
    torch.testing.assert_close(half, 0.25 * mirror + 0.75 * s.albedo)
    lit = sh.shade("reflect", s, env=env, reflectivity=0.25, lights=sun())
    torch.testing.assert_close(lit, 0.25 * mirror + 0.75 * sh.shade("lambert", s, lights=sun()))
    fres = sh.shade("reflect", s, env=env, fresnel=0.04)
    incident = unit(s.position - s.camera_center.view(1, 3, 1, 1))
    cos = (-(s.normal * incident).sum(1, keepdim=True)).clamp(0, 1)
    weight = 0.04 + 0.96 * (1 - cos) ** 5
    torch.testing.assert_close(fres, weight * mirror + (1 - weight) * s.albedo)
    assert sh.schlick_fresnel(torch.tensor(1.0), 0.04) == pytest.approx(0.04)
    assert sh.schlick_fresnel(torch.tensor(0.0), 0.04) == pytest.approx(1.0)


def test_output_is_zero_where_the_mask_is_false_and_batches_broadcast():
    mask = torch.zeros(2, 1, 6, 7, dtype=torch.bool)
    mask[:, :, 2:5, 1:4] = True
    s = make_surface(batch=2, mask=mask)
    for shading in ("lambert", "phong", "reflect"):
        out = sh.shade(shading, s, lights=sun(), env=env_map(8))
        assert out.shape == (2, 3, 6, 7)
        assert torch.equal(out[~mask.expand_as(out)], torch.zeros_like(out[~mask.expand_as(out)]))
        assert out[mask.expand_as(out)].abs().sum() > 0
    # A batch-2 light against a batch-2 surface gives per-item results.
    light2 = ro.DirectionalLight(torch.tensor([[0, 0, 1.0], [1.0, 0, 1.0]], dtype=DTYPE),
                                 torch.ones(2, 3, dtype=DTYPE))
    both = sh.shade("lambert", s, lights=light2)
    for k in range(2):
        one = ro.DirectionalLight(light2.direction[k], light2.color[k])
        single = SurfaceSample(**{f: (getattr(s, f)[k:k + 1] if f != "frame" else s.frame)
                                  for f in s.__dataclass_fields__})
        torch.testing.assert_close(both[k:k + 1], sh.shade("lambert", single, lights=one))


# -- self-shadowing ---------------------------------------------------------------------------

def test_self_shadow_of_a_wall_has_the_analytic_length():
    # A plateau d = 1 for u < 20 (texel columns 0..19) and floor d = 0 beyond, on a frame of
    # 1 world unit per 16 texels and height 0.25: the wall's top edge (bilinear: u = 20.5 at
    # d = 0 ... u = 19.5 at d = 1) casts a shadow of length h / tan(elevation) on the floor.
    H, W = 8, 64
    disp = torch.zeros(1, 1, H, W, dtype=DTYPE)
    disp[..., :20] = 1.0
    frame = ro.ReliefFrame(torch.zeros(3, dtype=DTYPE), torch.tensor([4.0, 0, 0], dtype=DTYPE),
                           torch.tensor([0, 0.5, 0], dtype=DTYPE),
                           torch.tensor([0, 0, 0.25], dtype=DTYPE))
    elevation = math.radians(20)
    direction = torch.tensor([[-math.cos(elevation), 0.0, math.sin(elevation)]], dtype=DTYPE)
    u = torch.linspace(21.0, 60.0, 157, dtype=DTYPE)
    coords = torch.stack([u, torch.full_like(u, 4.0)], 0).reshape(1, 2, 1, -1)
    vis = sh.self_shadow(disp, frame, coords, direction)[0, 0, 0]
    # The shadow ends where the ray from the floor meets the wall's top edge at u = 19.5.
    length_texels = 0.25 / math.tan(elevation) * 16
    end = 19.5 + length_texels
    assert (vis[u < end - 0.6] == 0).all()
    assert (vis[u > end + 0.6] == 1).all()
    # The plateau itself and a light from the other side are unshadowed.
    top = torch.tensor([[[[5.0]], [[4.0]]]], dtype=DTYPE)
    assert sh.self_shadow(disp, frame, top, direction).item() == 1.0
    other = torch.tensor([[math.cos(elevation), 0.0, math.sin(elevation)]], dtype=DTYPE)
    assert (sh.self_shadow(disp, frame, coords[..., u > 22], other) == 1).all()


def test_shadows_option_darkens_lambert_only_in_shadow():
    H, W = 8, 32
    disp = torch.zeros(1, 1, H, W, dtype=DTYPE)
    disp[..., :8] = 1.0
    frame = ro.ReliefFrame(torch.zeros(3, dtype=DTYPE), torch.tensor([2.0, 0, 0], dtype=DTYPE),
                           torch.tensor([0, 0.5, 0], dtype=DTYPE),
                           torch.tensor([0, 0, 0.25], dtype=DTYPE))
    u = torch.tensor([10.0, 14.0, 30.0], dtype=DTYPE)
    coords = torch.stack([u, torch.full_like(u, 4.0)], 0).reshape(1, 2, 1, 3)
    position = torch.stack([u / 16, torch.full_like(u, 0.25), torch.zeros_like(u)], 0)
    up = torch.tensor([0, 0, 1.0], dtype=DTYPE).view(1, 3, 1, 1).expand(1, 3, 1, 3)
    s = SurfaceSample(albedo=torch.ones(1, 3, 1, 3, dtype=DTYPE), normal=up,
                      position=position.reshape(1, 3, 1, 3),
                      mask=torch.ones(1, 1, 1, 3, dtype=torch.bool),
                      coords=coords, camera_center=torch.tensor([[1.0, 0.25, 2.0]], dtype=DTYPE),
                      view_axis=torch.tensor([[0, 0, -1.0]], dtype=DTYPE), displacement=disp,
                      frame=frame)
    light = ro.DirectionalLight(torch.tensor([-1.0, 0.0, 0.5], dtype=DTYPE),
                                torch.ones(3, dtype=DTYPE))
    plain = sh.shade("lambert", s, lights=light)
    shadowed = sh.shade("lambert", s, lights=light, shadows=True)
    # Shadow length: 0.25 / 0.5 = 0.5 world = 8 texels from u = 8.5: u = 10, 14 dark, 30 lit.
    assert torch.equal(shadowed[..., :2], torch.zeros_like(shadowed[..., :2]))
    torch.testing.assert_close(shadowed[..., 2], plain[..., 2])
    assert (plain[..., :2] > 0).all()


# -- gradients --------------------------------------------------------------------------------

def test_gradcheck_reflect_to_env_normal_map_and_albedo():
    g = torch.Generator().manual_seed(9)
    frame = axis_frame()
    faces = torch.rand(1, 6, 3, 3, 3, generator=g, dtype=DTYPE, requires_grad=True)
    normal_map = (torch.randn(1, 3, 2, 3, generator=g, dtype=DTYPE) * 0.3
                  + torch.tensor([0, 0, 1.0], dtype=DTYPE).view(1, 3, 1, 1)).requires_grad_(True)
    albedo = torch.rand(1, 3, 2, 3, generator=g, dtype=DTYPE, requires_grad=True)
    base = make_surface(h=2, w=3, seed=9)

    def f(faces, normal_map, albedo):
        s = SurfaceSample(albedo=albedo, normal=sh.tangent_to_world(normal_map, frame),
                          position=base.position, mask=base.mask, coords=base.coords,
                          camera_center=base.camera_center, view_axis=base.view_axis,
                          displacement=base.displacement, frame=base.frame)
        return sh.shade("reflect", s, env=ro.CubeMap(faces), reflectivity=0.6, lights=sun(),
                        fresnel=0.1, env_filter="point")

    assert torch.autograd.gradcheck(f, (faces, normal_map, albedo), eps=1e-6, atol=1e-5)

    # the filtered lookup: its level of detail carries no gradient (as on GPUs), so with the
    # geometry fixed it is differentiable in the environment and the albedo
    def filtered(faces, albedo):
        s = SurfaceSample(albedo=albedo, normal=sh.tangent_to_world(normal_map.detach(), frame),
                          position=base.position, mask=base.mask, coords=base.coords,
                          camera_center=base.camera_center, view_axis=base.view_axis,
                          displacement=base.displacement, frame=base.frame)
        return sh.shade("reflect", s, env=ro.CubeMap(faces), reflectivity=0.6, fresnel=0.1,
                        roughness=0.5)

    assert torch.autograd.gradcheck(filtered, (faces, albedo), eps=1e-6, atol=1e-5,
                                    fast_mode=True)


def test_gradcheck_phong_and_normals_from_displacement():
    g = torch.Generator().manual_seed(10)
    disp = (torch.rand(1, 1, 3, 4, generator=g, dtype=DTYPE) * 0.5).requires_grad_(True)
    albedo = torch.rand(1, 3, 3, 4, generator=g, dtype=DTYPE, requires_grad=True)
    base = make_surface(h=3, w=4, seed=10)

    def f(disp, albedo):
        s = SurfaceSample(albedo=albedo, normal=sh.normals_from_displacement(disp, axis_frame()),
                          position=base.position, mask=base.mask, coords=base.coords,
                          camera_center=base.camera_center, view_axis=base.view_axis,
                          displacement=base.displacement, frame=base.frame)
        return sh.shade("phong", s, lights=[sun(), sun((-0.5, 0.2, 1.0))], shininess=6.0)

    assert torch.autograd.gradcheck(f, (disp, albedo), eps=1e-6, atol=1e-5)


# -- bad input --------------------------------------------------------------------------------

def test_shade_errors():
    s = make_surface()
    with pytest.raises(ValueError, match=r"shade: `shading` must be one of 'lambert', 'phong', "
                       r"'reflect', but got 'toon'"):
        sh.shade("toon", s, lights=sun())
    with pytest.raises(ValueError, match=r"shade: `env` must be a reliefops.CubeMap for "
                       r"shading=\"reflect\".*but got None"):
        sh.shade("reflect", s)
    with pytest.raises(TypeError, match=r"shade: `env` must be a reliefops.CubeMap.*but got "
                       r"Tensor"):
        sh.shade("reflect", s, env=torch.rand(1, 6, 3, 4, 4))
    with pytest.raises(ValueError, match=r"shade: `lights` must be at least one light for "
                       r"shading='lambert'.*but got None"):
        sh.shade("lambert", s)
    with pytest.raises(TypeError, match=r"shade: `lights\[1\]` must be a reliefops.DirectionalLight"
                       r" or PointLight.*but got Tensor"):
        sh.shade("lambert", s, lights=[sun(), torch.ones(3)])
    light3 = ro.DirectionalLight(torch.ones(3, 3, dtype=DTYPE), torch.ones(3, 3, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"shade: `lights\[0\].direction` must be of batch 1 or 1 "
                       r"\(the surface's\), but got shape \(3, 3\)"):
        sh.shade("lambert", s, lights=light3)
    with pytest.raises(ValueError, match=r"shade: `reflectivity` must be in \[0, 1\], but got 1.5"):
        sh.shade("reflect", s, env=env_map(4), reflectivity=1.5)
    with pytest.raises(ValueError, match=r"shade: `eye` must be one of 'per_pixel', 'constant'"):
        sh.shade("reflect", s, env=env_map(4), eye="orthographic")
    with pytest.raises(ValueError, match=r"shade: `env` must be a cube map with 3 channels like the"
                       r" albedo.*but got 1 channels"):
        sh.shade("reflect", s, env=ro.CubeMap(torch.rand(1, 6, 1, 4, 4, dtype=DTYPE)),
                 reflectivity=0.5)
    with pytest.raises(TypeError, match=r"shade: `surface` must be a reliefops.ops.shading."
                       r"SurfaceSample"):
        sh.shade("lambert", {"albedo": 1}, lights=sun())
    grey = make_surface(albedo_channels=1)
    with pytest.raises(ValueError, match=r"lambert: `albedo` must be an RGB image"):
        sh.shade("lambert", grey, lights=sun())
    with pytest.raises(ValueError, match=r"blinn_phong: `shininess` must be a positive float"):
        sh.shade("phong", s, lights=sun(), shininess=0.0)
    with pytest.raises(TypeError, match=r"shade: `shadows` must be True or False"):
        sh.shade("lambert", s, lights=sun(), shadows="yes")


def test_normal_and_light_errors():
    frame = axis_frame()
    with pytest.raises(ValueError, match=r"tangent_to_world: `normal_tangent` must be of shape "
                       r"\(B, 3, H, W\), but got shape \(1, 2, 4, 4\)"):
        sh.tangent_to_world(torch.rand(1, 2, 4, 4), frame)
    with pytest.raises(TypeError, match=r"normals_from_displacement: `frame` must be a "
                       r"reliefops.ReliefFrame"):
        sh.normals_from_displacement(torch.rand(1, 1, 4, 4), "frame")
    with pytest.raises(ValueError, match=r"decode_normal_map: `convention` must be one of "
                       r"'opengl', 'directx', but got 'vulkan'"):
        sh.decode_normal_map(torch.rand(1, 3, 2, 2), "vulkan")
    with pytest.raises(ValueError, match=r"DirectionalLight: `direction` must be of shape "
                       r"\(B, 3\)"):
        ro.DirectionalLight(torch.ones(4), torch.ones(3))
    with pytest.raises(ValueError, match=r"DirectionalLight: `direction` must be a non-zero"):
        ro.DirectionalLight(torch.zeros(3), torch.ones(3))
    point = ro.PointLight(torch.ones(3, dtype=DTYPE), torch.ones(3, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"light_vectors: `position` must be given for a "
                       r"PointLight"):
        sh.lambert(torch.rand(1, 3, 2, 2, dtype=DTYPE), torch.rand(1, 3, 2, 2, dtype=DTYPE), point)


def test_texel_normals_cache_follows_in_place_edits_and_frames():
    frame = axis_frame()
    normal = unit(torch.randn(1, 3, 4, 4, dtype=DTYPE)
                  + torch.tensor([0, 0, 2.0], dtype=DTYPE).view(1, 3, 1, 1))
    tex = ro.ReliefTexture(torch.rand(1, 3, 4, 4, dtype=DTYPE), torch.zeros(1, 1, 4, 4,
                                                                         dtype=DTYPE), normal)
    first = sh.texel_normals(tex, frame).clone()
    assert torch.equal(sh.texel_normals(tex, frame), first)        # served from the cache
    tex.normal[:, :, 0, 0] = torch.tensor([1.0, 0.0, 0.0], dtype=DTYPE)  # in-place edit
    edited = sh.texel_normals(tex, frame)
    torch.testing.assert_close(edited[0, :, 0, 0], torch.tensor([1.0, 0, 0], dtype=DTYPE))
    torch.testing.assert_close(edited[..., 1:, :], first[..., 1:, :])
    flipped = sh.texel_normals(tex, axis_frame(height=-0.3))          # another frame's values
    torch.testing.assert_close(flipped[:, 2], -edited[:, 2])
