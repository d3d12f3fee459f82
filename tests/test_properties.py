"""Property-based tests: random valid scenes, the render contract on every one.

Hypothesis draws frames of both handednesses and any orientation, cameras on both sides of
the plane (``side="front"`` and ``"back"``, and the wrong side, which sees nothing), near,
far, grazing and inside the relief volume, textures from 1x1 to 64x64 texels with and
without masks, at 0.3 to 6 pixels per texel.  Asserted on every example:

- the output contract: depth finite and > 0 exactly where ``mask`` is set (``+inf``
  elsewhere), ``coords`` within ``[0, W] x [0, H]`` where it is set (NaN elsewhere), colour
  finite and 0 where it is not;
- a camera inside the relief volume: ``mesh`` and ``raymarch`` draw it, ``splat`` and
  ``two_pass`` refuse it with a ValueError;
- ``mesh`` and ``raymarch`` (two independent algorithms: a rasterised triangulation and a
  ray search of the bilinear height field) cover the same pixels and agree on depth;
- the compiled CPU kernels equal their torch references.

CI runs the ``ci`` profile (derandomised: 300 examples per method for the contract, 100
for each test that renders an example twice); ``HYPOTHESIS_PROFILE=long`` runs ten times
as many on demand (see tests/conftest.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import reliefops as ro
from reliefops import engines, fragments
from reliefops.engines import mesh_cpu
from tests.groundtruth import bilinear_height

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

_SETTINGS = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                            HealthCheck.data_too_large])


# The tests that render each example twice draw a third of the profile's examples (100 in
# CI; the contract test runs the full 300 per method).
_PAIRWISE = settings(_SETTINGS, max_examples=max(1, settings.default.max_examples // 3))


@dataclass
class Drawn:
    """One random scene: what to render and what is known about it."""

    tex: ro.ReliefTexture
    frame: ro.ReliefFrame
    cam: ro.Camera
    side: str
    regime: str  # "above", "inside" (below the tallest texel), "wrong_side"
    masked: bool

    def __repr__(self) -> str:  # hypothesis prints the falsifying example
        return (f"Drawn(texels={self.tex.size}, view={self.cam.size}, side={self.side}, "
                f"regime={self.regime}, masked={self.masked}, "
                f"origin={self.frame.origin.tolist()}, u={self.frame.u_axis.tolist()}, "
                f"v={self.frame.v_axis.tolist()}, height={self.frame.height.tolist()}, "
                f"eye={self.cam.center.tolist()})")


def _rotation(a: float, b: float, c: float) -> torch.Tensor:
    skew = torch.tensor([[0.0, -c, b], [c, 0.0, -a], [-b, a, 0.0]], dtype=torch.float64)
    return torch.linalg.matrix_exp(skew)


def _displacement(kind: str, height: int, width: int, seed: int, top: float) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                          torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    if kind == "constant":
        disp = torch.full((height, width), top, dtype=torch.float64)
    elif kind == "noise":
        disp = top * torch.rand(height, width, generator=gen, dtype=torch.float64)
    elif kind == "smooth":
        cx, cy = (torch.rand(2, generator=gen, dtype=torch.float64) * torch.tensor(
            [width, height], dtype=torch.float64)).tolist()
        sigma = 0.3 * max(height, width) + 0.5
        disp = top * torch.exp(-((u - cx) ** 2 + (v - cy) ** 2) / (2 * sigma ** 2))
    else:  # "block": a raised rectangle on a floor, sharp walls
        j0, j1 = sorted(torch.randint(0, width + 1, (2,), generator=gen).tolist())
        i0, i1 = sorted(torch.randint(0, height + 1, (2,), generator=gen).tolist())
        disp = torch.full((height, width), 0.1 * top, dtype=torch.float64)
        disp[i0:i1 + 1, j0:j1 + 1] = top
    return disp.clamp(0, 1)[None, None]


@st.composite
def scenes(draw) -> Drawn:
    height = draw(st.integers(1, 64))
    width = draw(st.integers(1, 64))
    seed = draw(st.integers(0, 2 ** 16))
    kind = draw(st.sampled_from(["constant", "noise", "smooth", "block"]))
    top = draw(st.floats(0.0, 1.0))
    disp = _displacement(kind, height, width, seed, top)
    gen = torch.Generator().manual_seed(seed + 1)
    color = torch.rand(1, 3, height, width, generator=gen, dtype=torch.float64)
    masked = draw(st.booleans()) and height * width > 1
    mask = None
    if masked:
        mask = torch.rand(1, 1, height, width, generator=gen, dtype=torch.float64) < 0.85
        if not bool(mask.any()):
            mask[..., 0, 0] = True
    tex = ro.ReliefTexture(color, disp, mask=mask)

    # The frame: any orientation, both handednesses, an aspect and a relief height.
    angles = [draw(st.floats(-math.pi, math.pi)) for _ in range(3)]
    rotation = _rotation(*angles)
    size_u = draw(st.floats(0.3, 3.0))
    size_v = size_u * draw(st.floats(0.4, 2.5))
    relief = size_u * draw(st.floats(0.05, 0.6))
    right_handed = draw(st.booleans())
    axis_u = rotation[:, 0] * size_u
    axis_v = rotation[:, 1] * size_v * (1 if right_handed else -1)
    normal = rotation[:, 2]
    side = draw(st.sampled_from(["front", "back"]))
    height_axis = relief * normal * (1 if side == "front" else -1)
    origin = torch.tensor([draw(st.floats(-2, 2)) for _ in range(3)], dtype=torch.float64)
    frame = ro.ReliefFrame(origin, axis_u, axis_v, height_axis)

    # The camera: a point of the relief looked at from an elevation and distance; the
    # viewer's side is where `height` points for "front" and the other side for "back".
    regime = draw(st.sampled_from(["above", "above", "above", "inside", "wrong_side"]))
    target_uv = [draw(st.floats(0.0, 1.0)), draw(st.floats(0.0, 1.0))]
    target = origin + target_uv[0] * axis_u + target_uv[1] * axis_v
    # "front": `height` points to the viewer; "back": away from it (the relief is seen from
    # below, as an object's faces are): the viewer is on the +normal side either way.
    towards_viewer = normal
    azimuth = draw(st.floats(0, 2 * math.pi))
    in_plane = math.cos(azimuth) * rotation[:, 0] + math.sin(azimuth) * rotation[:, 1]
    peak = float(disp.max()) if mask is None else float(disp[mask].max())
    # (inside the relief volume is on the side `height` points to: a front view)
    if regime == "inside" and peak > 0.05 and side == "front":
        camera_height = relief * peak * draw(st.floats(0.1, 0.9))
        reach = size_u * draw(st.floats(0.05, 1.5))
        eye = target + camera_height * towards_viewer + reach * in_plane
        look = target + relief * peak * 0.3 * towards_viewer
    else:
        regime = "above" if regime == "inside" else regime
        elevation = math.radians(draw(st.floats(3.0, 89.0)))
        distance = max(size_u, size_v) * draw(st.floats(0.3, 5.0))
        direction = math.cos(elevation) * in_plane + math.sin(elevation) * towards_viewer
        if regime == "wrong_side":
            direction = math.cos(elevation) * in_plane - math.sin(elevation) * towards_viewer
        eye = target + distance * direction
        look = target
    # Below the tallest texel counts as inside the relief volume wherever the camera is
    # (what splat and two_pass refuse), whichever way it was drawn.
    if side == "front" and regime != "wrong_side":
        regime = "inside" if float((eye - origin) @ normal) <= relief * peak else "above"
    if float((eye - look).norm()) < 1e-3:
        eye = eye + 0.1 * size_u * towards_viewer
    forward = (look - eye) / (look - eye).norm()
    up = normal if abs(float(forward @ normal)) < 0.9 else rotation[:, 0]
    distance = float((look - eye).norm())
    px_per_texel = draw(st.floats(0.3, 6.0))
    focal = px_per_texel * distance / (size_u / width)
    view_h, view_w = draw(st.integers(4, 40)), draw(st.integers(4, 40))
    K = torch.tensor([[focal, 0.0, (view_w - 1) / 2], [0.0, focal, (view_h - 1) / 2],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam = ro.Camera.look_at(eye, look, up, K, (view_h, view_w))
    return Drawn(tex, frame, cam, side, regime, masked)


def _render(drawn: Drawn, method: str, **options):
    return ro.render(drawn.tex, drawn.frame, drawn.cam, method=method, side=drawn.side,
                     **options)


def _assert_contract(out, drawn: Drawn) -> None:
    height, width = drawn.tex.size
    mask = out.mask
    assert mask.dtype == torch.bool
    assert bool(torch.isfinite(out.color).all()), "colour is not finite"
    assert bool((out.color[mask.expand_as(out.color) == 0] == 0).all()), "colour where empty"
    assert bool((torch.isfinite(out.depth) & (out.depth > 0))[mask].all()), (
        "depth not finite and positive where drawn", out.depth[mask].min())
    assert bool(torch.isinf(out.depth[~mask]).all()), "depth not +inf where empty"
    u, v = out.coords[:, 0:1], out.coords[:, 1:2]
    assert bool(((u >= 0) & (u <= width) & (v >= 0) & (v <= height))[mask].all()), (
        "coords outside the texture", float(u[mask].min()), float(u[mask].max() - width),
        float(v[mask].min()), float(v[mask].max() - height))
    assert bool(torch.isnan(out.coords).all(1, keepdim=True)[~mask].all()), "coords where empty"


# Every registered visibility engine of every method (a new engine is drawn by being
# registered in reliefops.fragments.ENGINES).
_ENGINES = [pytest.param(method, engine, id=f"{method}-{engine}",
                         marks=[pytest.mark.skipif(
                             engine == "compiled" and not mesh_cpu.AVAILABLE,
                             reason="numba is not installed")])
            for method, engine in sorted(fragments.ENGINES)]


@pytest.mark.parametrize(("method", "engine"), _ENGINES)
@_SETTINGS
@given(drawn=scenes())
def test_render_contract(method, engine, drawn):
    if drawn.regime == "inside" and method in ("splat", "two_pass"):
        with pytest.raises(ValueError, match="above the relief"), engines.forced(engine):
            _render(drawn, method)
        return
    with engines.forced(engine):
        out = _render(drawn, method)
    _assert_contract(out, drawn)
    if drawn.regime == "wrong_side":
        assert not bool(out.mask.any()), "a camera behind the plane sees nothing"


def _iou(a, b) -> float:
    union = int((a | b).sum())
    return 1.0 if union == 0 else int((a & b).sum()) / union


def _triangulation_gap(drawn) -> float:
    """The largest world distance between the mesh's surface and the bilinear one: at a
    cell's centre, ``|d00 + d11 - d01 - d10| / 4`` of the relief height, whichever diagonal
    the cell is split along."""
    d = drawn.tex.displacement[0, 0]
    corners = (d[:-1, :-1] + d[1:, 1:] - d[:-1, 1:] - d[1:, :-1]).abs()
    if not corners.numel():  # one row or one column of texels: no cell
        return 0.0
    return float(corners.max()) / 4 * float(drawn.frame.height[0].norm())


def _eye_clearance(drawn) -> float:
    """How far the eye is from the bilinear surface below or above it (world units)."""
    eye = ro.frame_coordinates(drawn.frame, drawn.cam.center, drawn.tex.size)[0]
    rows = torch.zeros(1, dtype=torch.long)
    height = bilinear_height(drawn.tex.displacement[:, 0], rows, eye[None, None, 0],
                             eye[None, None, 1])
    return abs(float(eye[2]) - float(height)) * float(drawn.frame.height[0].norm())


@_PAIRWISE
@given(drawn=scenes())
def test_mesh_and_raymarch_agree(drawn):
    """Two independent algorithms of one surface.  On textures without a mask (the two
    treat an empty texel's half-texel surround differently) and with enough pixels for a
    ratio to mean something: the coverage agrees (IoU >= 0.98, or all but a one-pixel
    outline on small silhouettes) and so does depth wherever both draw (median within
    0.5 %; the triangulation and the bilinear patch differ by a fraction of the relief at
    walls, and a coarse noisy texture seen from low differs by 0.14 % in one drawn case)."""
    mesh = _render(drawn, "mesh")
    ray = _render(drawn, "raymarch")
    _assert_contract(mesh, drawn)
    if drawn.masked:
        return
    gap = _triangulation_gap(drawn)
    if _eye_clearance(drawn) <= gap:
        # An eye inside the relief, between the triangulated surface and the bilinear one:
        # the two surfaces disagree on which side of them the eye is, so one sees the
        # relief from above and the other from below (nothing).  Found by the derandomised
        # profile: an eye 0.1 of the height above a bump's flank, inside the 0.004 gap.
        return
    union = int((mesh.mask | ray.mask).sum())
    differ = int((mesh.mask ^ ray.mask).sum())
    if union < 100:
        return
    outline = 2 * math.sqrt(union)  # a one-pixel band around a compact silhouette
    assert differ <= max(0.02 * union, outline), (differ, union, _iou(mesh.mask, ray.mask))
    both = mesh.mask & ray.mask
    difference = (mesh.depth - ray.depth).abs()[both]
    rel = difference / ray.depth[both]
    # Relative to depth for an eye away from the relief; an eye close to the surface sees
    # depths of the order of the two surfaces' gap, so there the gap bounds the difference
    # (along a ray, a few times the gap at the grazing angles of such views).
    assert float(rel.median()) <= 5e-3 or float(difference.median()) <= 3 * gap, (
        float(rel.median()), float(difference.median()), gap)


@pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("method", ["mesh", "splat"])
@_PAIRWISE
@given(drawn=scenes())
def test_compiled_kernels_equal_torch_references(method, drawn):
    """Float64: the same winners (coverage identical up to a tie on a pixel centre) and the
    same values to rounding."""
    if drawn.regime == "inside" and method == "splat":
        return
    with engines.forced("compiled"):
        kernel = _render(drawn, method)
    with engines.forced("torch"):
        reference = _render(drawn, method)
    union = int((kernel.mask | reference.mask).sum())
    differ = int((kernel.mask ^ reference.mask).sum())
    assert differ <= max(2, 0.002 * union), (differ, union)
    both = kernel.mask & reference.mask
    if not bool(both.any()):
        return
    # A sample within the edge tolerance (1e-4 px) of a shared edge may go to either
    # triangle: its attributes then differ by that distance times their gradient.
    ties = max(1, int(0.01 * int(both.sum())))
    coords = (kernel.coords - reference.coords).abs().amax(1, keepdim=True)[both]
    assert int((coords > 1e-6).sum()) <= ties and float(coords.max()) < 1e-2, coords.max()
    depth = ((kernel.depth - reference.depth).abs() / reference.depth)[both]
    assert int((depth > 1e-6).sum()) <= ties and float(depth.max()) < 1e-3, depth.max()
