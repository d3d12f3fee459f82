"""The compiled CPU reflection (reliefops/engines/shade_cpu.py) against render's torch ops path.

``render(shading="reflect")`` runs the compiled kernel on the CPU when no gradient is asked
for; the torch path (switched on here by disabling the kernel) is the reference, itself
tested against the analytic truth in tests/test_render_shading.py.
"""

from __future__ import annotations

import importlib

import pytest
import torch

import reliefops as ro
from reliefops import engines, fragments
from reliefops.engines import shade_cpu

render_module = importlib.import_module("reliefops.render")

pytestmark = pytest.mark.skipif(not shade_cpu.AVAILABLE, reason="numba is not installed")


def _scene(dtype, normal_map: bool):
    torch.manual_seed(3)
    height, width = 20, 28
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype) + 0.5,
                          torch.arange(width, dtype=dtype) + 0.5, indexing="ij")
    displacement = (0.6 * torch.exp(-((u - 10) ** 2 + (v - 9) ** 2) / 25.0)
                    + 0.4 * ((u > 17) & (u < 23) & (v > 5) & (v < 14)).to(dtype))
    color = torch.stack([u / width, v / height, 0.5 + 0.5 * torch.sin(u / 3)])[None]
    normal = None
    if normal_map:
        n = torch.stack([0.3 * torch.cos(u / 4), 0.2 * torch.sin(v / 3), torch.ones_like(u)])
        normal = (n / n.norm(dim=0, keepdim=True))[None]
    tex = ro.ReliefTexture(color, displacement[None, None], normal=normal)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.2, 0.9), height_scale=0.3)
    K = torch.tensor([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], dtype=dtype)
    eyes = torch.tensor([[0.4, -0.6, -1.3], [-1.0, 0.3, -0.7], [0.0, 0.1, -1.8]], dtype=dtype)
    cam = ro.Camera.look_at(eyes, torch.zeros(3, dtype=dtype),
                            torch.tensor([0.0, -1, 0], dtype=dtype), K, (48, 64))
    # a high-frequency environment: any lookup error shows
    env = ro.CubeMap(torch.rand(1, 6, 3, 16, 16, dtype=dtype))
    return tex, frame, cam, env


def _torch_path(monkeypatch, *args, **kwargs):
    """The torch shading on the same (compiled) fragments."""
    with engines.forced("torch", stages=("reflect",)):
        return ro.render(*args, **kwargs)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("normal_map", [True, False], ids=["normal_map", "from_height"])
@pytest.mark.parametrize("eye", ["per_pixel", "constant"])
@pytest.mark.parametrize("options", [{}, {"reflectivity": 0.6},
                                     {"reflectivity": 0.9, "fresnel": 0.04}],
                         ids=["mirror", "blend", "fresnel"])
@pytest.mark.parametrize("method", ["mesh", "splat"])
def test_compiled_reflection_matches_the_torch_path(monkeypatch, dtype, normal_map, eye,
                                                    options, method):
    """The default lookup (``env_filter="mip"``): R from the kernel, filtered in torch."""
    _compare_paths(monkeypatch, dtype, normal_map, eye, options, method)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("options", [{}, {"reflectivity": 0.9, "fresnel": 0.04}],
                         ids=["mirror", "fresnel"])
@pytest.mark.parametrize("lookup", [{"env_filter": "point"},
                                    {"roughness": 0.4, "env_lod_bias": 0.5},
                                    {"env_filter": "point", "roughness": 0.7}],
                         ids=["point", "glossy-mip", "glossy-point"])
def test_compiled_lookups_match_the_torch_path(monkeypatch, dtype, options, lookup):
    """The point lookup inside the kernel, and glossy (prefiltered) environments."""
    _compare_paths(monkeypatch, dtype, True, "per_pixel", {**options, **lookup}, "mesh")


def _compare_paths(monkeypatch, dtype, normal_map, eye, options, method):
    tex, frame, cam, env = _scene(dtype, normal_map)
    call = fragments.make_call("render", tex, frame, cam, method, "auto", "front", "back")
    choice, _ = render_module._reflect_choice(call, env, None, "torch", "reflect", options)
    assert choice.compiled
    fused = ro.render(tex, frame, cam, method=method, shading="reflect", env=env, eye=eye,
                      **options)
    reference = _torch_path(monkeypatch, tex, frame, cam, method=method, shading="reflect",
                            env=env, eye=eye, **options)
    assert torch.equal(fused.mask, reference.mask)
    assert fused.mask.sum() > 1500
    assert torch.equal(fused.depth, reference.depth)
    assert fused.color.dtype == dtype and fused.normal.dtype == dtype
    # float32: the torch path computes the cube-atlas coordinate (~100 texels) in float32,
    # the kernel in float64; on a random 16-texel face that moves a lookup by ~1e-5.
    atol = 2e-4 if dtype == torch.float32 else 1e-9
    if dtype == torch.float32 and options.get("env_filter", "mip") == "mip":
        # the filtered lookup's choices are discrete (which one-sided difference, how many
        # anisotropic taps): float32 rounding of R flips them at a pixel or two in 10^4
        off = (fused.color - reference.color).abs()
        assert float((off > atol).double().mean()) < 1e-3
        assert float(off.max()) < 5e-3
    else:
        torch.testing.assert_close(fused.color, reference.color, atol=atol, rtol=0)
    torch.testing.assert_close(fused.normal, reference.normal, atol=atol, rtol=0)
    empty = ~fused.mask.expand_as(fused.color)
    assert bool((fused.color[empty] == 0).all())


def test_what_the_compiled_path_leaves_to_torch():
    tex, frame, cam, env = _scene(torch.float32, True)

    def engine(tex=tex, env=env, lights=None, backend="torch", method="mesh", margin="auto",
               options=None):
        call = fragments.make_call("render", tex, frame, cam, method, margin, "front", "back")
        choice, _ = render_module._reflect_choice(call, env, lights, backend, "reflect",
                                                  options or {})
        return choice.engine

    # lights (a Lambert base), tensor reflectivity, another backend or method, gradients
    light = ro.DirectionalLight([0.0, 0, 1.0], [1.0, 1, 1])
    assert engine(lights=light) == "torch"
    assert engine(options={"reflectivity": torch.tensor(0.5)}) == "torch"
    assert engine(backend="opencv") == "torch"
    assert engine(method="two_pass") == "torch"
    assert engine(margin=0) == "torch"
    faces = env.faces.clone().requires_grad_(True)
    assert engine(env=ro.CubeMap(faces)) == "torch"
    with torch.no_grad():
        assert engine(env=ro.CubeMap(faces)) == "compiled"
    assert engine() == "compiled"
    # every lookup option is the kernel's (point, or mip/glossy filtered after it)
    assert engine(options={"env_filter": "point", "roughness": 0.3}) == "compiled"
    assert engine(options={"env_lod_bias": torch.tensor(1.0)}) == "torch"


def test_a_gradient_request_takes_the_differentiable_path():
    tex, frame, cam, env = _scene(torch.float64, True)
    faces = env.faces.clone().requires_grad_(True)
    out = ro.render(tex, frame, cam, shading="reflect", env=ro.CubeMap(faces))
    out.color.sum().backward()
    assert faces.grad is not None and float(faces.grad.abs().sum()) > 0


def test_bad_reflectivity_gets_the_same_error_on_both_paths(monkeypatch):
    tex, frame, cam, env = _scene(torch.float32, True)
    with pytest.raises(ValueError, match=r"reflectivity.*in \[0, 1\].*but got 1.5"):
        ro.render(tex, frame, cam, shading="reflect", env=env, reflectivity=1.5)
    with pytest.raises(ValueError, match=r"reflectivity.*in \[0, 1\].*but got 1.5"):
        _torch_path(monkeypatch, tex, frame, cam, shading="reflect", env=env,
                    reflectivity=1.5)
    with pytest.raises(ValueError, match=r"fresnel.*in \[0, 1\].*but got -0.1"):
        ro.render(tex, frame, cam, shading="reflect", env=env, fresnel=-0.1)
