"""Filtered and glossy reflections against analytic truths.

The truth (tests/groundtruth.py, ``reflection_supersampled``) ray-marches 8 x 8 sub-pixel
rays per pixel, reflects each about the normal map at its hit and looks the analytic
environment up along the mirror direction (or integrates it over the Phong lobe), then
box-filters.  The renders look up a cube map sampled from the same analytic environment.
"""

from __future__ import annotations

import math

import pytest
import torch
from groundtruth import phong_lobe, reflection_supersampled
from scenes import orbit_camera, psnr, speckle_count

import reliefops as ro
from reliefops.ops import cubemap as cm

F64 = torch.float64


def checker_environment(directions: torch.Tensor) -> torch.Tensor:
    """A high-contrast, smooth-edged checker in longitude and latitude ``(P, 3) -> (P, 3)``:
    ten cells per half turn."""
    d = directions / directions.norm(dim=-1, keepdim=True)
    longitude = torch.atan2(d[:, 0], d[:, 2])
    latitude = torch.asin(d[:, 1].clamp(-1, 1))
    value = 0.5 + 0.45 * torch.tanh(4 * torch.sin(10 * longitude) * torch.sin(10 * latitude))
    return torch.stack([value, 0.2 + 0.6 * value, 1 - 0.9 * value], dim=1)


_STARS = 200


def star_environment(directions: torch.Tensor) -> torch.Tensor:
    """A dim sky with 200 small bright stars (Gaussian spots of 1.2 degrees on a Fibonacci
    sphere) ``(P, 3) -> (P, 3)``: what a curved mirror turns into single-pixel speckles when
    each pixel looks up one direction."""
    d = directions / directions.norm(dim=-1, keepdim=True)
    k = torch.arange(_STARS, dtype=F64) + 0.5
    z = 1 - 2 * k / _STARS
    phi = k * math.pi * (3 - math.sqrt(5))
    r = torch.sqrt(1 - z * z)
    centres = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)
    width = 1 - math.cos(math.radians(1.2))
    spots = torch.cat([torch.exp((chunk @ centres.T - 1) / width).sum(1)
                       for chunk in d.split(65536)]).clamp(0, 1)
    value = 0.25 + 0.15 * d[:, 1] + 0.75 * spots
    return torch.stack([value, value, 0.9 * value + 0.1], dim=1)


def cube_of(environment, size: int) -> ro.CubeMap:
    directions = cm.face_directions(size, dtype=F64)               # (6, 3, S, S)
    points = directions.permute(0, 2, 3, 1).reshape(-1, 3)
    colours = environment(points).reshape(6, size, size, -1).permute(0, 3, 1, 2)
    return ro.CubeMap(colours[None].contiguous())


def bumpy_mirror(size: int = 48):
    """Smooth Gaussian bumps with their exact normal map (tangent frame)."""
    coords = (torch.arange(size, dtype=F64) + 0.5) / size
    y, x = torch.meshgrid(coords, coords, indexing="ij")
    height_scale = 0.25
    displacement = torch.zeros_like(x)
    d_dx = torch.zeros_like(x)
    d_dy = torch.zeros_like(x)
    for cx, cy, sigma, amp in [(0.3, 0.35, 0.12, 0.9), (0.7, 0.3, 0.08, 0.7),
                               (0.55, 0.7, 0.15, 0.8), (0.2, 0.8, 0.07, 0.5)]:
        g = amp * torch.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
        displacement = displacement + g
        d_dx = d_dx - g * (x - cx) / sigma ** 2
        d_dy = d_dy - g * (y - cy) / sigma ** 2
    # X = x u + y v + d h with unit u, v and |h| = height_scale: n ~ (-s d_x, -s d_y, 1)
    normal = torch.stack([-height_scale * d_dx, -height_scale * d_dy, torch.ones_like(x)])
    normal = normal / normal.norm(dim=0, keepdim=True)
    color = torch.full((1, 3, size, size), 0.5, dtype=F64)
    tex = ro.ReliefTexture(color, displacement.clamp(0, 1)[None, None], normal=normal[None])
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F64), (1.0, 1.0),
                                     height_scale=height_scale)
    return tex, frame


@pytest.fixture(scope="module")
def mirror_scene():
    tex, frame = bumpy_mirror()
    cam = orbit_camera(frame, tex.size, azimuth=30.0, elevation=55.0, distance=2.2,
                       magnification=1.2)
    return tex, frame, cam


@pytest.fixture(scope="module")
def star_truth(mirror_scene):
    return reflection_supersampled(*mirror_scene, star_environment)


@pytest.fixture(scope="module")
def star_cube():
    return cube_of(star_environment, 128)


def _interior(coverage, *renders):
    inside = coverage >= 1.0
    for r in renders:
        inside = inside & r.mask
    return inside


def test_filtered_reflections_have_the_truths_speckles_and_point_lookups_do_not(
        mirror_scene, star_truth, star_cube):
    tex, frame, cam = mirror_scene
    truth, coverage = star_truth
    env = star_cube
    point = ro.render(tex, frame, cam, shading="reflect", env=env, env_filter="point")
    mip = ro.render(tex, frame, cam, shading="reflect", env=env)
    inside = _interior(coverage, point, mip)
    assert int(inside.sum()) > 2000
    counts = {name: int(speckle_count(image, inside)[0])
              for name, image in (("truth", truth), ("point", point.color),
                                  ("mip", mip.color))}
    # point lookups hit or miss the minified stars: many times the truth's speckles; the
    # filtered lookup is within 2x of the truth's count
    assert counts["point"] > 4 * max(counts["truth"], 1), counts
    assert counts["mip"] <= 2 * max(counts["truth"], 1), counts
    point_db = float(psnr(point.color, truth, inside)[0])
    mip_db = float(psnr(mip.color, truth, inside)[0])
    assert mip_db > 35.0 and mip_db > point_db + 6.0, (point_db, mip_db)


def test_filtered_reflections_with_samples_keep_the_supersampled_fidelity(
        mirror_scene, star_truth):
    """With samples=16 each sample's footprint shrinks to its share of the pixel (a
    level-of-detail bias of -2): the filter must not blur what the samples resolve."""
    tex, frame, cam = mirror_scene
    truth, coverage = star_truth
    env = cube_of(star_environment, 128)
    point = ro.render(tex, frame, cam, shading="reflect", env=env, env_filter="point",
                      samples=16)
    mip = ro.render(tex, frame, cam, shading="reflect", env=env, samples=16)
    inside = _interior(coverage, point, mip)
    point_db = float(psnr(point.color, truth, inside)[0])
    mip_db = float(psnr(mip.color, truth, inside)[0])
    assert mip_db > 40.0 and mip_db > point_db - 0.25, (point_db, mip_db)
    assert int(speckle_count(mip.color, inside)[0]) <= 2 * max(
        int(speckle_count(truth, inside)[0]), 1)


def test_glossy_reflections_match_the_lobe_integrated_truth(mirror_scene):
    tex, frame, cam = mirror_scene
    env = cube_of(checker_environment, 64)
    roughness = 0.3
    lobe = phong_lobe(cm.phong_exponent(roughness), count=1024)
    truth, coverage = reflection_supersampled(tex, frame, cam, checker_environment, n=1,
                                              roughness_lobe=lobe)
    glossy = ro.render(tex, frame, cam, shading="reflect", env=env, roughness=roughness)
    mirror = ro.render(tex, frame, cam, shading="reflect", env=env)
    inside = _interior(coverage, glossy, mirror)
    figure = float(psnr(glossy.color, truth, inside)[0])
    assert figure > 35.0, figure
    assert figure > float(psnr(mirror.color, truth, inside)[0]) + 10.0
