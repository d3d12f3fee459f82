"""End-to-end shading: ``ro.render(..., shading=...)`` with a given normal map against the
per-pixel analytic expectation at the ray-traced visible point (tests/groundtruth.py).

The expectation uses nothing of the renderer: the visible point, its colour and the incident
direction come from the ray-marcher; the normal is the normal map's analytic function at the
visible ``(u, v)`` turned into world space by the frame's unit axes; the environment is the
analytic function of direction the cube map was sampled from.
"""

from __future__ import annotations

import math

import pytest
import torch

import reliefops as ro
from reliefops.ops import cubemap as cm
from tests.groundtruth import raymarch
from tests.scenes import psnr, scene

VIEWS = ("bumps", "grazing", "nonsquare")
SIZE = 32
MAGNIFICATION = 1.5


def smooth_env(directions: torch.Tensor) -> torch.Tensor:
    """The analytic environment: a smooth RGB function of direction ``(B, 3, ...)``."""
    d = directions / directions.norm(dim=1, keepdim=True)
    x, y, z = d.unbind(1)
    return torch.stack([0.5 + 0.4 * x * y + 0.1 * z, 0.5 + 0.3 * torch.sin(2.0 * z + x),
                        0.4 + 0.2 * x + 0.25 * y * y], dim=1)


def tangent_normal(u: torch.Tensor, v: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """The normal map's analytic function of texel coordinates: ``(B, 3, ...)`` unit."""
    gx = 0.45 * torch.cos(2 * math.pi * (u / width) * 1.5 + 0.3)
    gy = 0.35 * torch.sin(2 * math.pi * (v / height) * 1.2 - 0.5)
    n = torch.stack([-gx, -gy, torch.ones_like(gx)], dim=1)
    return n / n.norm(dim=1, keepdim=True)


def world_normal(n_tangent: torch.Tensor, frame: ro.ReliefFrame) -> torch.Tensor:
    axes = [getattr(frame, a).double() for a in ("u_axis", "v_axis", "height")]
    axes = [a / a.norm(dim=-1, keepdim=True) for a in axes]
    n = sum(n_tangent[:, k:k + 1] * axes[k][:, :, None, None] for k in range(3))
    return n / n.norm(dim=1, keepdim=True)


class Case:
    def __init__(self, name: str):
        s = scene(name, size=SIZE, magnification=MAGNIFICATION, max_view=96)
        height, width = s.tex.size
        v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                              torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
        normal_map = tangent_normal(u[None], v[None], width, height)
        self.tex = ro.ReliefTexture(s.tex.color, s.tex.displacement, normal=normal_map)
        self.frame, self.cam, self.size = s.frame, s.cam, (height, width)
        self.truth = raymarch(self.tex, self.frame, self.cam)
        t = self.truth
        coords = torch.nan_to_num(t.coords)
        n_t = tangent_normal(coords[:, 0], coords[:, 1], width, height)
        self.normal = torch.where(t.mask, world_normal(n_t, self.frame.expand(self.cam.batch)),
                                  torch.zeros_like(n_t))


@pytest.fixture(scope="module")
def cases():
    return [Case(name) for name in VIEWS]


@pytest.fixture(scope="module")
def env():
    return ro.CubeMap(smooth_env(cm.face_directions(128, dtype=torch.float64))[None])


def _reflect(incident, normal):
    return incident - 2 * (normal * incident).sum(1, keepdim=True) * normal


def _score(out, expected, truth) -> torch.Tensor:
    both = out.mask & truth.mask & ~truth.below
    assert both.sum(dim=(1, 2, 3)).min() > 0.9 * truth.mask.sum(dim=(1, 2, 3)).min()
    return psnr(out.color, expected, both)


def _check(scores: list[torch.Tensor], median_db=35.0, worst_db=30.0) -> None:
    all_views = torch.cat(scores)
    assert all_views.median() >= median_db, all_views.tolist()
    assert all_views.min() >= worst_db, all_views.tolist()


@pytest.mark.parametrize("eye", ["per_pixel", "constant"])
def test_reflect_matches_the_analytic_expectation(cases, env, eye):
    scores = []
    for case in cases:
        out = ro.render(case.tex, case.frame, case.cam, shading="reflect", env=env, eye=eye)
        t = case.truth
        if eye == "per_pixel":
            incident = t.direction
        else:
            incident = case.cam.forward[:, :, None, None].expand_as(t.direction)
        expected = torch.where(t.mask, smooth_env(_reflect(incident, case.normal)),
                               torch.zeros_like(t.color))
        scores.append(_score(out, expected, t))
    _check(scores)


def test_lambert_matches_the_analytic_expectation(cases):
    lights = [ro.DirectionalLight(torch.tensor([0.3, -0.5, -1.0], dtype=torch.float64),
                                  torch.tensor([0.9, 0.8, 0.7], dtype=torch.float64)),
              ro.DirectionalLight(torch.tensor([-0.6, 0.2, -0.4], dtype=torch.float64),
                                  torch.tensor([0.2, 0.25, 0.35], dtype=torch.float64))]
    scores = []
    for case in cases:
        out = ro.render(case.tex, case.frame, case.cam, shading="lambert", lights=lights)
        t = case.truth
        irradiance = 0
        for light in lights:
            d = light.direction / light.direction.norm(dim=-1, keepdim=True)
            cos = (case.normal * d[:, :, None, None]).sum(1, keepdim=True).clamp_min(0)
            irradiance = irradiance + light.color[:, :, None, None] * cos
        scores.append(_score(out, t.color * irradiance, t))
    _check(scores)


def test_phong_matches_the_analytic_expectation(cases):
    light = ro.DirectionalLight(torch.tensor([0.2, -0.4, -1.0], dtype=torch.float64),
                                torch.ones(3, dtype=torch.float64))
    scores = []
    for case in cases:
        out = ro.render(case.tex, case.frame, case.cam, shading="phong", lights=light,
                        ambient=0.1, specular=0.3, shininess=12.0)
        t = case.truth
        d = light.direction / light.direction.norm()
        L = d[:, :, None, None]
        half = L - t.direction
        half = half / half.norm(dim=1, keepdim=True)
        n_dot_l = (case.normal * L).sum(1, keepdim=True)
        n_dot_h = (case.normal * half).sum(1, keepdim=True).clamp_min(0)
        spec = torch.where(n_dot_l > 0, n_dot_h**12, torch.zeros_like(n_dot_h))
        expected = t.color * (0.1 + n_dot_l.clamp_min(0)) + 0.3 * spec
        scores.append(_score(out, expected, t))
    _check(scores)


def test_render_gradients_reach_env_normal_map_and_albedo():
    s = scene("bumps", size=6, magnification=1.0)
    height, width = s.tex.size
    g = torch.Generator().manual_seed(0)
    faces = torch.rand(1, 6, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    normal_map = (torch.randn(1, 3, height, width, generator=g, dtype=torch.float64) * 0.3
                  + torch.tensor([0, 0, 1.0], dtype=torch.float64).view(1, 3, 1, 1))
    normal_map.requires_grad_(True)
    albedo = s.tex.color.clone().requires_grad_(True)
    cam = ro.Camera(s.cam.K[:1], s.cam.R[:1], s.cam.t[:1], s.cam.size)
    cam = cam.with_size((10, 10)) if cam.size[0] > 10 else cam

    def f(faces, normal_map, albedo):
        tex = ro.ReliefTexture(albedo, s.tex.displacement, normal=normal_map)
        return ro.render(tex, s.frame, cam, shading="reflect", env=ro.CubeMap(faces),
                         reflectivity=0.7, env_filter="point").color

    assert torch.autograd.gradcheck(f, (faces, normal_map, albedo), eps=1e-6, atol=1e-5)

    # the filtered lookup's level of detail (from the normals' differences) carries no
    # gradient, so it is checked with the normals fixed
    def filtered(faces, albedo):
        tex = ro.ReliefTexture(albedo, s.tex.displacement, normal=normal_map.detach())
        return ro.render(tex, s.frame, cam, shading="reflect", env=ro.CubeMap(faces),
                         reflectivity=0.7).color

    assert torch.autograd.gradcheck(filtered, (faces, albedo), eps=1e-6, atol=1e-5,
                                    fast_mode=True)
