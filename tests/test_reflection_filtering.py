"""Filtered and glossy reflections against analytic truths.

The truth (tests/groundtruth.py, ``reflection_supersampled``) ray-marches 8 x 8 sub-pixel
rays per pixel, reflects each about the normal map at its hit and looks the analytic
environment up along the mirror direction (or integrates it over the Phong lobe), then
box-filters.  The renders look up a cube map sampled from the same analytic environment.
"""

from __future__ import annotations

import pytest
import torch
from environments import (
    bumpy_mirror,
    checker_environment,
    cube_of,
    openimageio_comparison,
    star_environment,
)
from groundtruth import phong_lobe, reflection_supersampled
from scenes import orbit_camera, psnr, speckle_count

import reliefops as ro
from reliefops.ops import cubemap as cm

F64 = torch.float64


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


def test_filtered_lookups_against_openimageio_texture_system(tmp_path):
    """OpenImageIO's ``TextureSystem.environment`` (lat-long, mip-mapped by ``make_texture``,
    given the same R, dR/dx, dR/dy) and the filtered cube-map lookup, both against the
    box-filtered truth of a mirror sphere in an analytic checker."""
    oiio = pytest.importorskip("OpenImageIO")
    figures = openimageio_comparison(tmp_path, oiio)
    # both filters remove the minified checker's aliasing; ours is the closer to the box
    # filter (OpenImageIO's filter is wider), and the two agree on what they keep
    assert figures["filtered"] > figures["point"] + 4.0, figures
    assert figures["filtered"] >= figures["oiio"], figures
    assert figures["filtered_vs_oiio"] > 20.0, figures


def test_narrow_glossy_lobes_against_the_lobe_integrated_truth(mirror_scene):
    """roughness 0.1 (a 4-degree lobe) is the dense prefilter at 32 texels a face; 0.05 (2
    degrees, under one of its texels) the pyramid at twice the lobe's width.  Both
    approximate the lobe (coarse texels, the pyramid's filter): 31.9 and 26.0 dB here,
    against the mirror's 18.4 and 24.8 dB."""
    tex, frame, cam = mirror_scene
    env = cube_of(checker_environment, 64)
    assert cm.glossy_is_prefiltered(0.1) and not cm.glossy_is_prefiltered(0.05)
    mirror = ro.render(tex, frame, cam, shading="reflect", env=env)
    # (roughness, least PSNR, least gain over the mirror): at 0.05 the lobe is about a
    # pixel's footprint here, so the mirror's filtered lookup is already close
    for roughness, bound, gain in ((0.1, 30.0, 10.0), (0.05, 25.0, 0.5)):
        # a lobe this narrow is comparable to a pixel's footprint: the truth samples 2 x 2
        lobe = phong_lobe(cm.phong_exponent(roughness), count=512)
        truth, coverage = reflection_supersampled(tex, frame, cam, checker_environment, n=2,
                                                  roughness_lobe=lobe)
        glossy = ro.render(tex, frame, cam, shading="reflect", env=env, roughness=roughness)
        inside = _interior(coverage, glossy, mirror)
        figure = float(psnr(glossy.color, truth, inside)[0])
        mirrored = float(psnr(mirror.color, truth, inside)[0])
        assert figure > bound and figure > mirrored + gain, (roughness, figure, mirrored)
