"""Non-convex relief objects against analytic ray traces, judged where the six faces can hold
the surface.

A box of six height fields holds a surface point when some face's inward orthographic ray
reaches it before anything else (``tests.analytic.held_by_faces``, traced independently of
the object code); these tests judge silhouettes and colours on the pixels whose true surface
is held, from views all around (below, level, above; close and far), in one batched call.

Before this fix (faces chosen only by which plane the camera is outside of, gaps cut where a
chord left the surface by half a texel) the torus lost its inner wall below the equator
(held only by the face across the axis, whose plane the camera is behind), and the window
box and slot block had their walls cut open; figures at ``BARS``.
"""

from __future__ import annotations

import pytest
import torch

import reliefops.objects as ob
from reliefops import engines
from reliefops._validation import ReliefValueError
from reliefops.objects import object_from_sdf, render_object
from reliefops.objects.box import _frame_tensors
from reliefops.objects.rendering import (
    _FACING_COSINE,
    _HOLD_QUALITY,
    _faces_holding,
    _texel_normals,
)
from reliefops.render import render
from reliefops.types import Camera, ReliefFrame, ReliefTexture
from tests import analytic as A

FACE_RES = 48
VIEW = (64, 64)


def color_fn(points: torch.Tensor) -> torch.Tensor:
    """A smooth 3D colour field (values in [0.1, 0.9])."""
    p = points.double()
    return 0.5 + 0.4 * torch.stack([torch.sin(3 * p[:, 0] + 0.5), torch.cos(2.5 * p[:, 1]),
                                    torch.sin(2 * p[:, 2] + 1)], dim=-1)


def truth_color(hit) -> torch.Tensor:
    b, _, h, w = hit.points.shape
    c = color_fn(torch.nan_to_num(hit.points).permute(0, 2, 3, 1).reshape(-1, 3))
    c = c.reshape(b, h, w, 3).permute(0, 3, 1, 2)
    return torch.where(hit.mask, c, torch.zeros_like(c))


def views(target) -> Camera:
    """Ten views: eight far (3.4 from the target, below to above) and two close (2.1)."""
    far = A.ring_cameras(target, 3.4, VIEW, 64.0, elevations=(-65.0, -25.0, 20.0, 62.0),
                         azimuths=2)
    near = A.ring_cameras(target, 2.1, VIEW, 38.0, elevations=(-40.0, 45.0), azimuths=1)
    far, near = far.expand(far.batch), near.expand(near.batch)
    return Camera(torch.cat([far.K, near.K]), torch.cat([far.R, near.R]),
                  torch.cat([far.t, near.t]), VIEW)


@pytest.fixture(scope="module")
def built():
    cache = {}

    def get(name):
        if name not in cache:
            shape = A.nonconvex_shapes()[name]
            obj = object_from_sdf(shape["sdf"], resolution=FACE_RES, color_fn=color_fn,
                                  **shape["box"])
            cam = views(shape["target"])
            truth = A.trace_rays(cam, shape["rays"])
            held = A.held_by_faces(truth, shape["rays"], **shape["box"])
            cache[name] = (obj, cam, truth, held)
        return cache[name]

    return get


# name: (IoU min, PSNR min over views, IoU min outside the half-texel rim band). Measured
# with rim vertices on the silhouette (object_from_sdf(extend_rim="subtexel"), the default),
# IoU min / outside the band / PSNR min: two_spheres 0.9947 / 1.0000 / 60.2 dB, tilted
# 0.9944 / 1.0000 / 43.5, torus 0.9945 / 0.9977 / 39.3, slot_block 0.9966 / 0.9965 / 39.4,
# window_box 1.0000 / 1.0000 / 42.0. With rims at texel centres (extend_rim=True, before):
# 0.9873 / 0.9942, 0.9848 / 0.9961, 0.9564 / 0.9711, 0.9494 / 0.9774, 1.0000 / 1.0000; and
# before the held-surface fix: 0.9868, 0.9654, 0.9359, 0.8867, 0.9727.
BARS = {"two_spheres": (0.99, 30.0, 0.995), "two_spheres_tilted": (0.99, 30.0, 0.995),
        "torus": (0.99, 30.0, 0.995), "slot_block": (0.99, 30.0, 0.99),
        "window_box": (0.995, 30.0, 0.995)}


@pytest.mark.parametrize("name", sorted(BARS))
def test_nonconvex_objects_on_the_held_surface(built, name):
    obj, cam, truth, held = built(name)
    out = render_object(obj, cam)
    m = A.held_metrics(out, truth, held, truth_color(truth))
    iou_bar, psnr_bar, band_bar = BARS[name]
    assert float(m["iou"].min()) >= iou_bar, (name, m["iou"])
    assert float(m["psnr"].min()) >= psnr_bar, (name, m["psnr"])
    # Where a pixel's coverage is decided by the rim's quantisation to the texel grid (its
    # centre within half a texel of the held silhouette), either answer is the
    # representation's; away from it the bar is tighter.
    shape = A.nonconvex_shapes()[name]
    texel = 2 * max(shape["box"]["half_extents"]) / FACE_RES
    band = A.rim_band(cam, shape["rays"], texel=texel, **shape["box"])
    banded = A.held_metrics(out, truth, held, truth_color(truth), exclude=band)
    assert float(banded["iou"].min()) >= band_bar, (name, banded["iou"])
    # With rims on the silhouette the few errors left are no longer concentrated in the
    # band: leaving it out may lower a view's IoU a little (slot_block: 0.9966 -> 0.9965).
    assert bool((banded["iou"] >= m["iou"] - 2e-3).all()), (banded["iou"], m["iou"])


def test_rim_band_is_the_silhouette_within_half_a_texel():
    """The band holds the pixels next to the held silhouette and no others: for a sphere
    seen head-on its pixels lie within half a projected texel (plus half a pixel's
    diagonal) of the analytic outline, and it grows with the texel."""
    import math

    cam = A.ring_cameras([0.0, 0.0, 0.0], 3.0, (48, 48), 40.0, elevations=(10.0,), azimuths=1)
    rays = lambda o, d: A.rays_spheres(o, d, [[0.0, 0.0, 0.0]], [0.6])  # noqa: E731
    box = dict(center=[0.0, 0.0, 0.0], half_extents=[0.65] * 3)
    small = A.rim_band(cam, rays, texel=0.03, **box)
    large = A.rim_band(cam, rays, texel=0.12, **box)
    assert int(small.sum()) > 5 and int(large.sum()) > 2 * int(small.sum())
    # Distance of each pixel centre from the outline (a circle of radius r_px about the
    # image centre, up to perspective: the sphere's angular radius asin(0.6 / 3)).
    r_px = 40.0 * math.tan(math.asin(0.6 / 3.0))
    ys, xs = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    off = ((xs - 23.5) ** 2 + (ys - 23.5) ** 2).sqrt() - r_px
    half_texel_px = 0.5 * 0.03 * 40.0 / 3.0
    assert float(off[small[0, 0]].abs().max()) <= half_texel_px + 0.05
    assert float(off.abs()[~small[0, 0]].min()) >= 0.0


def test_torus_inner_wall_comes_from_the_face_across_the_axis(built):
    """Seen from above through the hole, the inner wall below the equator is held only by
    the bottom face, whose plane the camera is behind: render_object chooses that face too
    and draws it from the object's outside (cull="front" in its own frame)."""
    obj, cam, truth, held = built("torus")
    front = ob.visible_faces(obj, cam)
    chosen = ob.chosen_faces(obj, cam)
    only_behind = (held & ~front[:, :, None, None]).any(1) & ~(
        held & front[:, :, None, None]).any(1)
    assert int(only_behind.sum()) > 50  # the case exists in these views
    out = render_object(obj, cam)
    tc = truth_color(truth)
    right = out.mask[:, 0] & ((out.color.double() - tc).abs().amax(1) < 0.1)
    assert float(right[only_behind].double().mean()) >= 0.6
    assert bool((chosen & ~front).any())
    # Faces behind the camera's plane appear in the composite only where chosen.
    used = torch.zeros_like(chosen)
    used.scatter_(1, out.face.clamp_min(0).flatten(1), out.mask.flatten(1))
    assert bool((used <= chosen).all())


def test_convex_objects_draw_only_the_faces_in_front():
    """A sphere: every point a camera sees is held well by a face it is in front of, so no
    extra face is drawn (the render costs what it did)."""
    obj = object_from_sdf(A.sphere_sdf([0.1, 0.0, 0.0], 0.8), [0.1, 0.0, 0.0], [0.85] * 3,
                          resolution=32)
    cam = A.ring_cameras([0.1, 0, 0], 3.5, (48, 48), 48.0, elevations=(-55.0, 5.0, 70.0))
    assert torch.equal(ob.chosen_faces(obj, cam), ob.visible_faces(obj, cam))


def test_cull_front_draws_the_triangles_facing_away():
    """render(cull="front") draws exactly the wall triangles the default culls: a ridge seen
    from above shows its near slope by default and its far slope with cull="front"."""
    u = torch.linspace(-1, 1, 32, dtype=torch.float64)
    ridge = (0.8 - 0.7 * u.abs())[None, :].expand(32, 32)[None, None].contiguous()
    tex = ReliefTexture(torch.rand(1, 3, 32, 32, dtype=torch.float64), ridge)
    frame = ReliefFrame.from_quad([0.0, 0.0, 0.0], (1.0, 1.0), height_scale=1.0).to(
        torch.float64)
    K = torch.tensor([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    cam = Camera.look_at([[2.0, 0.1, -1.2]], [[0.0, 0.0, -0.4]], [[0.0, -1.0, 0.0]], K,
                         (64, 64))
    back = render(tex, frame, cam)
    front = render(tex, frame, cam, cull="front")
    assert int(back.mask.sum()) > 200 and int(front.mask.sum()) > 50
    # Where both draw, the default shows the nearer slope.
    both = back.mask & front.mask
    assert bool((back.depth[both] <= front.depth[both] + 1e-9).all())
    with pytest.raises(ReliefValueError, match="cull"):
        render(tex, frame, cam, method="splat", cull="front")
    with pytest.raises(ReliefValueError, match="cull"):
        render(tex, frame, cam, cull="sideways")


def _chosen_uncached(obj, cam):
    """chosen_faces as first written (everything recomputed per call, the facing test on
    (B, 6, 3, H, W) differences): the reference for the cached, matrix-product version."""
    front = ob.visible_faces(obj, cam)
    batch = front.shape[0]
    points = ob.face_points(obj)
    quality = ob.face_sampling(obj).to(points.dtype)
    normal = _texel_normals(points, _frame_tensors(obj)[3].to(points.dtype))
    offset = obj.stacked_offsets()
    if offset is not None:  # rim vertices on the silhouette never call for their face
        rim = (offset != 0).any(dim=2, keepdim=True)
        normal = torch.where(rim, torch.full_like(normal, float("nan")), normal)
    held = _faces_holding(obj, points, quality, _HOLD_QUALITY)
    eye = cam.center.to(points.dtype).expand(batch, 3)
    to_eye = eye[:, None, :, None, None] - points
    facing = (to_eye * normal).sum(2) > _FACING_COSINE * to_eye.norm(dim=2)
    covered = (held & front[:, None, :, None, None]).any(dim=2)
    return front | (facing & ~covered).flatten(2).any(dim=2)


def test_face_choice_cache_matches_recomputation_and_follows_edits(built):
    """The per-object part of the face choice is cached: the choice equals the one
    recomputed from scratch, for a batch-1 and a batch-2 object, and an in-place edit of a
    face's mask is seen (the cache is keyed on the tensors' versions)."""
    obj, cam, _, _ = built("torus")
    chosen = ob.chosen_faces(obj, cam)
    assert torch.equal(chosen, _chosen_uncached(obj, cam))
    assert bool((chosen[:, 3] & ~ob.visible_faces(obj, cam)[:, 3]).any())  # an extra face
    faces = [ReliefTexture(f.color.clone(), f.displacement.clone(), None, f.mask.clone(),
                           f.offset.clone()) for f in obj.faces]
    copy = ob.ReliefObject(obj.center.clone(), obj.half_extents.clone(), obj.rotation.clone(),
                           faces)
    assert torch.equal(ob.chosen_faces(copy, cam), chosen)
    faces[3].mask.zero_()  # the bottom face empties in place: never an extra face now
    edited = ob.chosen_faces(copy, cam)
    assert torch.equal(edited[:, 3], ob.visible_faces(obj, cam)[:, 3])
    assert torch.equal(edited, _chosen_uncached(copy, cam))
    # A batch of two objects (the torus and the edited copy), one camera each.
    two = ob.ReliefObject(obj.center, obj.half_extents, obj.rotation, [
        ReliefTexture(torch.cat([a.color, b.color]), torch.cat([a.displacement, b.displacement]),
                      None, torch.cat([a.mask, b.mask]), torch.cat([a.offset, b.offset]))
        for a, b in zip(obj.faces, faces, strict=True)])
    one = cam.expand(cam.batch)
    pair = Camera(one.K[7:9], one.R[7:9], one.t[7:9], cam.size)
    assert torch.equal(ob.chosen_faces(two, pair), _chosen_uncached(two, pair))


def test_subtexel_rim_vertices_lie_on_the_silhouette():
    """``extend_rim="subtexel"``: every empty texel beside a hit becomes a rim vertex moved
    (less than a texel, toward its hit neighbours) onto the surface, and the faces end there:
    the rendered silhouettes lose the half-texel overshoot of rims at texel centres."""
    shape = A.nonconvex_shapes()["torus"]
    obj = object_from_sdf(shape["sdf"], resolution=32, dtype=torch.float64, **shape["box"])
    texel = 2 * max(shape["box"]["half_extents"]) / 32
    points = ob.face_points(obj)  # the vertices, offsets included
    offset = obj.stacked_offsets()
    mask = obj.stacked()[3]
    rim = mask[:, :, 0] & (offset != 0).any(dim=2)
    assert int(rim.sum()) > 200 and float(offset.abs().max()) <= 1.0
    assert not bool((offset != 0).any(dim=2)[~mask[:, :, 0]].any())
    on_rim = points.permute(0, 1, 3, 4, 2)[rim]
    dist = shape["sdf"](on_rim.reshape(-1, 3)).abs()
    assert float(dist.max()) < 0.01 * texel
    # rim vertices are where the face's ray grazes the surface: sampling quality 0
    assert float(ob.face_sampling(obj)[rim[:, :, None]].max()) == 0.0
    # without offsets (rims at texel centres) the same vertices would lie up to a texel off
    centred = object_from_sdf(shape["sdf"], resolution=32, dtype=torch.float64,
                              extend_rim=True, **shape["box"])
    assert centred.faces[0].offset is None
    with pytest.raises(ReliefValueError, match="extend_rim"):
        object_from_sdf(shape["sdf"], resolution=8, extend_rim="yes", **shape["box"])


def test_vertex_offsets_move_the_mesh_and_the_ring_follows_a_rim():
    """A flat relief whose first row is a rim vertex moved 0.6 texel inward: the mesh starts
    there (the border ring sits on that vertex instead of the quad's border), in the fused
    kernel and the torch mesh alike; coords (attributes) stay the texels'."""


    h = w = 8
    color = torch.rand(1, 3, h, w, dtype=torch.float64)
    disp = torch.full((1, 1, h, w), 0.5, dtype=torch.float64)
    offset = torch.zeros(1, 2, h, w, dtype=torch.float64)
    offset[:, 1, 0] = 0.6
    frame = ReliefFrame.from_quad([0.0, 0.0, 0.0], (1.0, 1.0), height_scale=0.2).to(
        torch.float64)
    K = torch.tensor([[200.0, 0, 99.5], [0, 200.0, 99.5], [0, 0, 1]], dtype=torch.float64)
    cam = Camera.look_at([[0.0, 0.0, -3.0]], [[0.0, 0.0, 0.0]], [[0.0, -1.0, 0.0]], K,
                         (200, 200))
    plain = render(ReliefTexture(color, disp), frame, cam)
    moved = render(ReliefTexture(color, disp, offset=offset), frame, cam)
    with engines.forced("torch"):
        moved_torch = render(ReliefTexture(color, disp, offset=offset), frame, cam)
    assert torch.equal(moved.mask, moved_torch.mask)
    # the quad's v = 0 .. 1.1 texels (the first row's vertex at 0.5 + 0.6) are not drawn
    rows = moved.mask[0, 0].any(dim=1).nonzero()[:, 0]
    rows_plain = plain.mask[0, 0].any(dim=1).nonzero()[:, 0]
    texel_px = float(plain.mask[0, 0].any(dim=1).sum()) / h
    lost = float(rows.numel() - rows_plain.numel())
    assert abs(-lost - 1.1 * texel_px) <= 1.5, (lost, texel_px)
    with pytest.raises(ReliefValueError, match="offset"):
        ReliefTexture(color, disp, offset=offset * 2)
    with pytest.raises(ReliefValueError, match="offset"):
        ReliefTexture(color, disp, offset=offset[:, :1])
