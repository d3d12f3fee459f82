"""Both frame handednesses against the ray-traced truth.

``ReliefFrame.from_quad`` builds every frame with ``(u_axis x v_axis) . height < 0``, under
any rotation; the compiled mesh kernel once drew the other handedness wrong (samples outside
a clockwise triangle passed its inside test: 27 dB where 62 dB is due, depth 30-43 % off, a
composite with a polygon plane right on 74 % of the pixels) and no test could see it.  Here
each scene is also rendered with ``u`` and ``v`` exchanged (the texture transposed: the same
surface, the other handedness) and judged against the same truth.
"""

from __future__ import annotations

import pytest
import torch

import reliefops as ro
from tests.groundtruth import raymarch
from tests.relations import World, swap_uv
from tests.scenes import compare, scene

# (scene, method, worst view PSNR in dB): what each method reaches on its designed scenes
# (docs/methods.md), with a margin; both handednesses must reach it.
CASES = [("bumps", "mesh", 60.0), ("steps", "mesh", 45.0), ("tilted_rolled", "mesh", 50.0),
         ("bumps", "splat", 40.0), ("bumps", "raymarch", 60.0), ("bumps", "two_pass", 38.0)]


@pytest.fixture(scope="module")
def truths():
    cache = {}

    def get(name):
        if name not in cache:
            sc = scene(name, size=40)
            cache[name] = (sc, raymarch(sc.tex, sc.frame, sc.cam))
        return cache[name]

    return get


@pytest.mark.parametrize(("name", "method", "psnr_min"), CASES)
def test_both_handednesses_match_the_truth(truths, name, method, psnr_min):
    sc, truth = truths(name)
    swapped = swap_uv(World(sc.tex, sc.frame, sc.cam, []))
    a_x_b = torch.cross(swapped.frame.u_axis, swapped.frame.v_axis, dim=-1)
    assert float((a_x_b * swapped.frame.height).sum()) > 0  # the other handedness
    for tex, frame in ((sc.tex, sc.frame), (swapped.tex, swapped.frame)):
        out = ro.render(tex, frame, sc.cam, method=method)
        got = compare(out, truth)
        assert bool((got["psnr"] >= psnr_min).all()), (frame.u_axis.tolist(), got)
        assert bool((got["iou"] >= 0.99).all()), got
        assert bool((got["depth_median"] <= 5e-4).all()), got


def test_composite_with_a_polygon_plane_on_both_handednesses(truths):
    """A plane that cuts through the relief: the z-test against it picks the same winner as
    the truth's on (nearly) every pixel, whichever handedness the frame has."""
    sc, truth = truths("steps")
    cam = sc.cam.to(torch.float64)
    # The plane through the relief's mid-height, tilted: its camera depth along every pixel.
    point = sc.frame.origin[0] + 0.5 * sc.frame.u_axis[0] + 0.5 * sc.frame.v_axis[0] \
        + 0.3 * sc.frame.height[0]
    normal = torch.nn.functional.normalize(sc.frame.height[0] + 0.3 * sc.frame.u_axis[0], dim=0)
    h, w = cam.size
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                            torch.arange(w, dtype=torch.float64), indexing="ij")
    pixels = torch.stack([xs, ys, torch.ones_like(xs)], 0).reshape(3, -1)
    rays = cam.R.transpose(-1, -2) @ torch.linalg.inv(cam.K) @ pixels  # at unit depth
    depth = ((point - cam.center) @ normal)[:, None] / (normal @ rays)
    plane_depth = torch.where(depth > 0, depth, torch.full_like(depth, float("inf")))
    plane_depth = plane_depth.reshape(cam.batch, 1, h, w)
    plane_color = torch.full((cam.batch, 3, h, w), 0.5, dtype=torch.float64)
    truth_wins = truth.mask & (truth.depth < plane_depth)
    swapped = swap_uv(World(sc.tex, sc.frame, sc.cam, []))
    for tex, frame in ((sc.tex, sc.frame), (swapped.tex, swapped.frame)):
        out = ro.render(tex, frame, cam)
        composited = ro.composite(out, plane_color, plane_depth)
        relief_wins = out.mask & (out.depth < plane_depth)
        agree = (relief_wins == truth_wins).double().mean()
        assert float(agree) >= 0.995, float(agree)
        assert bool((composited.depth <= plane_depth).all())
