"""render(samples=S): sub-pixel patterns, the resolve, and fidelity against a supersampled
ray-traced truth (8 x 8 sub-pixel rays per pixel, box filtered: tests/groundtruth.py)."""

from __future__ import annotations

import pytest
import torch
from groundtruth import supersampled
from scenes import SCENES, scene

import reliefops as ro
from reliefops.ops import antialias

F64 = torch.float64


@pytest.mark.parametrize("samples", antialias.SAMPLES)
def test_patterns_are_n_rooks_inside_the_pixel(samples):
    offsets = antialias.sample_offsets(samples)
    assert offsets.shape == (samples, 2)
    assert bool((offsets.abs() < 0.5).all())
    for axis in range(2):  # one sample per 1/S strip in x and in y
        strips = torch.floor((offsets[:, axis] + 0.5) * samples)
        assert sorted(strips.tolist()) == list(range(samples))
    torch.testing.assert_close(offsets.mean(0), torch.zeros(2, dtype=F64), atol=1 / 32,
                               rtol=0)


def test_bad_sample_counts_are_refused():
    sc = scene("bumps", size=8)
    with pytest.raises(ValueError, match=r"render: `samples` must be one of 1, 4, 16, "
                                         r"but got 8"):
        ro.render(sc.tex, sc.frame, sc.cam, samples=8)


def _one_view(name, view=0, size=24):
    sc = scene(name, size=size)
    cam = ro.Camera(sc.cam.K[view:view + 1], sc.cam.R[view:view + 1], sc.cam.t[view:view + 1],
                    sc.cam.size)
    return sc.tex.to(F64), sc.frame.to(F64), cam.to(F64)


@pytest.mark.parametrize("method", ["mesh", "raymarch"])
def test_the_resolve_of_the_sub_pixel_renders(method):
    """samples=4 is the resolve of the four sub-pixel cameras' plain renders."""
    tex, frame, cam = _one_view("pillars")
    light = ro.DirectionalLight(torch.tensor([0.2, -0.3, -1.0], dtype=F64),
                                torch.ones(3, dtype=F64))
    out = ro.render(tex, frame, cam, method=method, shading="lambert", lights=light, samples=4)
    views = antialias.subpixel_cameras(cam, 1, 4)
    each = ro.render(tex, frame, views, method=method, shading="lambert", lights=light)
    torch.testing.assert_close(out.color, each.color.mean(0, keepdim=True))
    torch.testing.assert_close(out.alpha, each.mask.to(F64).mean(0, keepdim=True))
    assert torch.equal(out.mask, each.mask.any(0, keepdim=True))
    assert torch.equal(out.depth, each.depth.amin(0, keepdim=True))
    # coords and normals: the drawn sample nearest the centre (all four RGSS samples are at
    # the same distance: the first drawn in the pattern's order)
    first = torch.where(each.mask, torch.arange(4).reshape(4, 1, 1, 1), 4).amin(0)
    for name in ("coords", "normal"):
        picked = getattr(out, name)[0]
        expected = getattr(each, name).gather(0, first.clamp(max=3)[None].expand(
            1, picked.shape[0], -1, -1))[0]
        drawn = out.mask[0, 0]
        torch.testing.assert_close(picked[:, drawn], expected[:, drawn])
    assert bool(torch.isnan(out.coords[0, :, ~out.mask[0, 0]]).all())
    # a batch: item b is the render of view b alone
    batch = ro.Camera(torch.cat([cam.K, cam.K]), torch.cat([cam.R, cam.R]),
                      torch.cat([cam.t, cam.t + 0.01]), cam.size)
    both = ro.render(tex, frame, batch, method=method, samples=4)
    alone = ro.render(tex, frame, ro.Camera(cam.K, cam.R, cam.t + 0.01, cam.size),
                      method=method, samples=4)
    torch.testing.assert_close(both.color[1:], alone.color)
    torch.testing.assert_close(both.alpha[1:], alone.alpha)


def test_samples_1_is_the_point_sampled_render():
    tex, frame, cam = _one_view("bumps")
    one = ro.render(tex, frame, cam, samples=1)
    plain = ro.render(tex, frame, cam)
    for name in ("color", "depth", "mask"):
        assert torch.equal(getattr(one, name), getattr(plain, name))
    assert torch.equal(one.alpha, plain.mask.to(F64))


def test_sixteen_samples_reach_the_supersampled_truth():
    """Every scene, first view, against the 8 x 8 box-filtered ray-traced truth: colour PSNR
    over the whole image (silhouettes included) >= 35 dB with 16 samples and better with
    more samples; coverage within 0.1 of the truth's on >= 97 % of the edge pixels (the
    truth's coverage strictly between 0 and 1)."""
    good = total = 0
    for name in SCENES:
        tex, frame, cam = _one_view(name)
        truth_color, truth_alpha = supersampled(tex, frame, cam)
        edge = (truth_alpha > 0) & (truth_alpha < 1)
        psnr = {}
        for samples in antialias.SAMPLES:
            out = ro.render(tex, frame, cam, samples=samples)
            mse = ((out.color - truth_color) ** 2).mean()
            psnr[samples] = float(10 * torch.log10(1 / mse))
            if samples == 16:
                close = ((out.alpha - truth_alpha).abs() <= 0.1)[edge]
                good, total = good + int(close.sum()), total + close.numel()
        assert psnr[16] >= 35.0, (name, psnr)
        assert psnr[1] < psnr[4] < psnr[16], (name, psnr)
    assert total > 500
    assert good / total >= 0.97, good / total


def test_composite_lays_an_antialiased_silhouette_over_the_scene():
    """Against a far, constant scene the composite is the premultiplied "over": the relief's
    colour plus the scene's through the uncovered part of each pixel; point sampled, it is
    the z-test's colour."""
    tex, frame, cam = _one_view("bumps")
    background = torch.tensor([0.2, 0.5, 0.9], dtype=F64).reshape(1, 3, 1, 1)
    scene_color = background.expand(1, 3, *cam.size)
    scene_depth = torch.full((1, 1, *cam.size), 1e3, dtype=F64)
    soft = ro.render(tex, frame, cam, samples=16)
    out = ro.composite(soft, scene_color, scene_depth)
    inside = soft.mask
    expected = soft.color + (1 - soft.alpha) * scene_color
    torch.testing.assert_close(out.color[inside.expand_as(out.color)],
                               expected[inside.expand_as(expected)])
    torch.testing.assert_close(out.color[~inside.expand_as(out.color)],
                               scene_color[~inside.expand_as(scene_color)])
    edge = (soft.alpha > 0) & (soft.alpha < 1)
    assert int(edge.sum()) > 20  # the blend happens somewhere
    hard = ro.render(tex, frame, cam)
    plain = ro.composite(hard, scene_color, scene_depth)
    assert torch.equal(plain.color, torch.where(hard.mask, hard.color, scene_color))


def test_render_object_antialiases_its_silhouette():
    """A cube's silhouette: 16 samples give fractional coverage on its outline, the resolve
    of the sixteen sub-pixel object renders, and the point-sampled render for samples=1."""
    faces = [ro.ReliefTexture(torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(k),
                                         dtype=F64), torch.full((1, 1, 8, 8), 0.2, dtype=F64))
             for k in range(6)]
    obj = ro.ReliefObject(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64),
                          torch.eye(3, dtype=F64), faces)
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 23.5], [0, 0, 1]], dtype=F64)
    cam = ro.Camera.look_at(torch.tensor([2.5, 1.5, 4.0], dtype=F64), torch.zeros(3, dtype=F64),
                            torch.tensor([0.0, -1, 0], dtype=F64), K, (48, 48))
    soft = ro.render_object(obj, cam, samples=16)
    each = ro.render_object(obj, antialias.subpixel_cameras(cam, 1, 16))
    torch.testing.assert_close(soft.alpha, each.mask.to(F64).mean(0, keepdim=True))
    torch.testing.assert_close(soft.color, each.color.mean(0, keepdim=True))
    assert int(((soft.alpha > 0) & (soft.alpha < 1)).sum()) > 40
    assert soft.face.shape == (1, 1, 48, 48)
    assert bool((soft.face[soft.mask] >= 0).all()) and bool((soft.face[~soft.mask] == -1).all())
    hard = ro.render_object(obj, cam, samples=1)
    assert torch.equal(hard.color, ro.render_object(obj, cam).color)
