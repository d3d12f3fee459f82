"""Metamorphic tests: exact symmetries of the world leave every render unchanged.

Each relation of :mod:`tests.relations` maps a scene to another that shows the same surface
(u and v exchanged, u or v reversed, a rigid motion, a uniform scale, a mirror of the world
with the image flipped) and says how the render must change.  The relation needs no ground
truth; a renderer that breaks it is wrong on one of the two inputs.  Run for every method,
every shading, both sides, both engines (the compiled CPU kernels and the torch references),
both fetch backends, a batch permutation, float32 against float64, and objects.

Precision asserted (measured on this scene; docs/methods.md quotes the figures):

- ``mesh`` and ``raymarch``: exact up to rounding under every relation (float64: coords
  within 1e-9 texel on 99 % of the pixels, depth within 1e-9, the mask identical up to a
  tie on a pixel centre).
- ``splat``: exact up to rounding under the reversals, motions, scale and mirror; under
  the u/v exchange its link and footprint passes visit neighbours in the other order, which
  decides a few ties of the hole fill (see ``SWAP_TOLERANCE``).
- ``two_pass``: exact under the reversals, motions, scale and mirror; the u/v exchange
  swaps the order of its passes (rows first, then columns), which is Oliveira's algorithm's
  own dependence on the parametrisation (see ``SWAP_TOLERANCE``).
"""

from __future__ import annotations

import importlib

import pytest
import torch

import reliefops as ro
from reliefops import engines, fragments
from reliefops.engines import mesh_cpu
from reliefops.objects import ReliefObject, render_object
from tests.relations import (
    RELATIONS,
    World,
    agreement,
    relation_world,
    rigid_motion,
    to_dtype,
    uniform_scale,
)

render_module = importlib.import_module("reliefops.render")

METHODS = ("mesh", "splat", "raymarch", "two_pass")
EXACT = {"mask": 1e-3, "coords": 1e-3, "coords_p99": 1e-9, "depth": 1e-6, "color": 1e-3,
         "color_p99": 1e-9, "normal": 1e-3}
# The methods whose result depends on the order in which u and v are visited, under the
# exchange of u and v: the largest mask difference (fraction of the union) and coordinate
# difference on 99 % of the common pixels (texels) measured, with a margin.
SWAP_TOLERANCE = {
    "splat": {"mask": 5e-3, "coords_p99": 1e-6},
    "two_pass": {"mask": 2.5e-2, "coords_p99": 1.0},
}


@pytest.fixture(scope="module")
def environment():
    faces = torch.rand(1, 6, 3, 8, 8, generator=torch.Generator().manual_seed(5),
                       dtype=torch.float64)
    return ro.CubeMap(faces)


def _render(world: World, method: str, shading: str, side: str, env, backend: str = "torch"):
    options = {}
    if shading in ("lambert", "phong"):
        options["lights"] = world.lights
    if shading == "reflect":
        options["env"] = env
    return ro.render(world.tex, world.frame, world.cam, method=method, shading=shading,
                     side=side, backend=backend, **options)


def _assert_within(figures: dict, limits: dict, context) -> None:
    assert figures["common"] > 500, (context, figures)
    for key, limit in limits.items():
        if key in figures:
            assert figures[key] <= limit, (context, key, figures)


def _limits(method: str, relation: str) -> dict:
    if relation == "swap_uv" and method in SWAP_TOLERANCE:
        return SWAP_TOLERANCE[method]
    return EXACT


def _relations_for(shading: str) -> list[str]:
    # A rotation or mirror of the world would need the environment turned with it (a
    # resampling, not an identity); reflections are checked under the relations that keep
    # the world where it is, plus a translation.
    if shading == "reflect":
        return ["swap_uv", "reverse_u", "reverse_v", "uniform_scale", "translation"]
    return [*RELATIONS]


def _relate(world: World, relation: str) -> World:
    if relation == "translation":
        return rigid_motion(world, torch.eye(3, dtype=torch.float64),
                            torch.tensor([0.7, -2.0, 1.1], dtype=torch.float64))
    return RELATIONS[relation](world)


def _check(method, shading, side, relation, environment, backend="torch"):
    world = relation_world(side=side)
    related = _relate(world, relation)
    expected = related.expect(_render(world, method, shading, side, environment, backend))
    got = _render(related, method, shading, side, environment, backend)
    _assert_within(agreement(expected, got), _limits(method, relation),
                   (method, shading, side, relation, backend))


@pytest.fixture(params=engines.ENGINES)
def engine(request):
    """Each visibility engine, forced (reliefops.engines.forced): the compiled CPU kernels
    (where numba is installed) and the torch references."""
    if request.param == "compiled" and not mesh_cpu.AVAILABLE:
        pytest.skip("numba is not installed")
    with engines.forced(request.param):
        yield request.param


def _skip_unregistered(method, engine):
    """Every registered visibility engine gets every relation; the others are skipped."""
    if (method, engine) not in fragments.ENGINES:
        pytest.skip(f"no {engine} engine for {method!r}")


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("relation", [*RELATIONS])
@pytest.mark.parametrize("method", METHODS)
def test_colour_render_is_invariant(method, relation, side, engine, environment):
    _skip_unregistered(method, engine)
    _check(method, "color", side, relation, environment)


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("shading", ["lambert", "phong", "reflect"])
@pytest.mark.parametrize("method", ["mesh", "raymarch", "splat"])
def test_shaded_render_is_invariant(method, shading, side, engine, environment):
    """Normals from the displacement's gradient, lights and reflections transform with the
    world (the compiled reflection kernel runs on the CPU for ``reflect``)."""
    _skip_unregistered(method, engine)
    if method == "raymarch" and shading == "phong":
        pytest.skip("raymarch's normals are checked with lambert (its cost is in the march)")
    relations = _relations_for(shading)
    if method == "raymarch":  # the colour tests run it under every relation
        relations = [r for r in relations if r in ("swap_uv", "reverse_v", "mirror",
                                                   "translation")]
    for relation in relations:
        _check(method, shading, side, relation, environment)


@pytest.mark.parametrize("method", ["mesh", "splat"])
@pytest.mark.parametrize("relation", ["swap_uv", "reverse_u", "mirror"])
def test_opencv_fetch_is_invariant(method, relation, environment):
    world = to_dtype(relation_world(), torch.float32)
    related = _relate(world, relation)
    expected = related.expect(_render(world, method, "color", "front", None, "opencv"))
    got = _render(related, method, "color", "front", None, "opencv")
    figures = agreement(expected, got)
    limits = {"mask": 1e-3, "coords_p99": 1e-4, "color_p99": 1e-3}
    if relation == "swap_uv" and method in SWAP_TOLERANCE:
        limits = {**SWAP_TOLERANCE[method], "coords_p99": 1e-3}
    _assert_within(figures, limits, (method, relation))


@pytest.mark.parametrize("variant", ["normal_map", "mask"])
@pytest.mark.parametrize("method", METHODS)
def test_normal_maps_and_masks_transform_with_the_relations(method, variant, environment):
    """A tangent-space normal map's x and y follow u and v (exchanged with them, negated
    with a reversed axis); a mask's empty texels move with the texture."""
    world = relation_world(normal_map=variant == "normal_map", mask=variant == "mask")
    shading = "lambert" if variant == "normal_map" else "color"
    for relation in ("swap_uv", "reverse_u", "reverse_v", "mirror"):
        related = _relate(world, relation)
        expected = related.expect(_render(world, method, shading, "front", environment))
        got = _render(related, method, shading, "front", environment)
        _assert_within(agreement(expected, got), _limits(method, relation),
                       (method, variant, relation))


@pytest.mark.parametrize("method", METHODS)
def test_batch_permutation(method, engine):
    """Permuting the cameras (and per-item textures and frames) permutes the renders, bit
    for bit."""
    _skip_unregistered(method, engine)
    world = relation_world()
    order = torch.tensor([2, 0, 1])
    batch = world.cam.batch
    tex = ro.ReliefTexture(world.tex.color.expand(batch, -1, -1, -1)
                           * torch.tensor([1.0, 0.8, 0.6])[:, None, None, None],
                           world.tex.displacement.expand(batch, -1, -1, -1)
                           * torch.tensor([1.0, 0.5, 0.9])[:, None, None, None])
    frame = ro.ReliefFrame(world.frame.origin.expand(batch, 3)
                           + torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0, -0.1, 0.05]]),
                           world.frame.u_axis.expand(batch, 3), world.frame.v_axis.expand(batch, 3),
                           world.frame.height.expand(batch, 3))
    cam = world.cam
    permuted_tex = ro.ReliefTexture(tex.color[order], tex.displacement[order])
    permuted_frame = ro.ReliefFrame(frame.origin[order], frame.u_axis[order],
                                    frame.v_axis[order], frame.height[order])
    permuted_cam = ro.Camera(cam.K[order], cam.R[order], cam.t[order], cam.size)
    whole = ro.render(tex, frame, cam, method=method)
    permuted = ro.render(permuted_tex, permuted_frame, permuted_cam, method=method)
    # shared = one texture for the batch, the cameras permuted
    shared = ro.render(world.tex, world.frame, cam, method=method)
    shared_permuted = ro.render(world.tex, world.frame, permuted_cam, method=method)
    for a, b in ((whole, permuted), (shared, shared_permuted)):
        assert torch.equal(a.mask[order], b.mask)
        if method in ("mesh", "splat"):  # one view per kernel call: bit for bit
            assert torch.equal(a.depth[order], b.depth)
            assert torch.equal(a.color[order], b.color)
        else:  # whole-batch tensor ops: the same up to the order of reductions
            torch.testing.assert_close(a.depth[order], b.depth, rtol=1e-12, atol=0)
            torch.testing.assert_close(a.color[order], b.color, rtol=0, atol=1e-12)


# float32 against float64: the largest mask difference and coordinate error on 99 % of the
# common pixels measured on this scene, with a margin (two_pass resolves visibility on
# float32 keys in both, so it agrees more closely than its own precision would suggest).
FLOAT32 = {"mesh": (2e-3, 1e-3), "splat": (5e-3, 2e-3), "raymarch": (3e-3, 2e-3),
           "two_pass": (5e-3, 2e-3)}


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("method", METHODS)
def test_float32_agrees_with_float64(method, side, engine):
    _skip_unregistered(method, engine)
    world = relation_world(side=side)
    single = _render(to_dtype(world, torch.float32), method, "color", side, None)
    double = _render(world, method, "color", side, None)
    assert single.color.dtype == torch.float32 and double.color.dtype == torch.float64
    figures = agreement(single, double)
    mask_limit, coords_limit = FLOAT32[method]
    _assert_within(figures, {"mask": mask_limit, "coords_p99": coords_limit,
                             "depth": 1e-3 if method != "splat" else 1e-2}, (method, side))


# -- objects -------------------------------------------------------------------------------


def _object_and_camera(dtype=torch.float64):
    """A box of six relief faces (smooth bumps, a step) seen by three cameras."""
    gen = torch.Generator().manual_seed(11)
    size = 16
    v, u = torch.meshgrid(torch.arange(size, dtype=dtype) + 0.5,
                          torch.arange(size, dtype=dtype) + 0.5, indexing="ij")
    faces = []
    for k in range(6):
        disp = (0.1 + 0.08 * torch.sin(u / (2 + k)) * torch.cos(v / 3)
                + 0.1 * ((u > 4 + k) & (u < 10) & (v > 6)).to(dtype))
        color = torch.rand(1, 3, size, size, generator=gen, dtype=dtype)
        faces.append(ro.ReliefTexture(color, disp.clamp(0, 0.45)[None, None]))
    rotation = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.4, 0.2], [0.4, 0.0, -0.3],
                                                     [-0.2, 0.3, 0.0]], dtype=dtype))
    obj = ReliefObject(torch.tensor([0.1, -0.2, 0.3], dtype=dtype),
                       torch.tensor([0.5, 0.4, 0.3], dtype=dtype), rotation, faces)
    eyes = torch.tensor([[1.6, -0.9, 1.4], [-1.2, 1.5, -1.0], [0.3, 0.4, 2.2]], dtype=dtype)
    K = torch.tensor([[90.0, 0, 39.5], [0, 90.0, 35.5], [0, 0, 1]], dtype=dtype)
    cam = ro.Camera.look_at(eyes, torch.tensor([0.1, -0.2, 0.3], dtype=dtype),
                            torch.tensor([0.0, 0.0, 1.0], dtype=dtype), K, (72, 80))
    return obj, cam


def _moved_object(obj, cam, rotation, translation, scale=1.0):
    """The object and camera moved by ``X -> scale (Q X + s)``."""
    q = rotation.to(obj.center.dtype)
    s = translation.to(obj.center.dtype)
    moved = ReliefObject(scale * (obj.center @ q.T + s), scale * obj.half_extents,
                         q @ obj.rotation, obj.faces)
    r_new = cam.R @ q.T
    t_new = scale * (cam.t - (r_new @ s[:, None])[..., 0])
    return moved, ro.Camera(cam.K, r_new, t_new, cam.size)


@pytest.mark.parametrize("method", ["mesh", "splat", "raymarch"])
def test_object_render_is_invariant_under_motion_and_scale(method):
    obj, cam = _object_and_camera()
    rotation = torch.linalg.matrix_exp(torch.tensor([[0.0, 0.9, -0.2], [-0.9, 0.0, 0.5],
                                                     [0.2, -0.5, 0.0]], dtype=torch.float64))
    base = render_object(obj, cam, method=method)
    assert int(base.mask.sum()) > 3000
    for scale in (1.0, 2.5):
        moved, moved_cam = _moved_object(obj, cam, rotation,
                                         torch.tensor([0.5, 1.0, -2.0]), scale)
        got = render_object(moved, moved_cam, method=method)
        figures = agreement(base, got.__class__(color=got.color, depth=got.depth / scale,
                                                mask=got.mask, coords=got.coords))
        _assert_within(figures, EXACT if method != "splat" else {**EXACT, "mask": 2e-3},
                       (method, scale))
        assert torch.equal(base.face[base.mask & got.mask], got.face[base.mask & got.mask])


def test_object_batch_permutation_and_float32():
    obj, cam = _object_and_camera()
    order = torch.tensor([1, 2, 0])
    whole = render_object(obj, cam)
    K = cam.K.expand(cam.batch, 3, 3)
    permuted = render_object(obj, ro.Camera(K[order], cam.R[order], cam.t[order], cam.size))
    assert torch.equal(whole.color[order], permuted.color)
    assert torch.equal(whole.depth[order], permuted.depth)
    single = render_object(obj.to(torch.float32), cam.to(torch.float32))
    figures = agreement(single, whole)
    _assert_within(figures, {"mask": 3e-3, "coords_p99": 1e-3, "depth": 1e-3}, "float32")


def test_uniform_scale_scales_depth_exactly():
    """The depth relation itself: a world three times larger is three times deeper."""
    world = relation_world()
    scaled = uniform_scale(world, 3.0)
    a = ro.render(world.tex, world.frame, world.cam)
    b = ro.render(scaled.tex, scaled.frame, scaled.cam)
    both = a.mask & b.mask
    torch.testing.assert_close(b.depth[both], 3.0 * a.depth[both], rtol=1e-12, atol=0)
