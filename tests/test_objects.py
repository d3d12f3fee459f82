"""Relief objects (six relief textures on a box) against analytic ray-traced truth.

Objects are built from implicit functions (sphere, rotated superellipsoid, two overlapping
spheres) and from a triangle mesh, rendered from 16 views all around in ONE batched call,
and compared with a direct ray trace of the same analytic shape (tests/analytic.py):
silhouette IoU, camera depth and colour PSNR. Plus the face layout of DESIGN.md, shading
pass-through, saving/loading and every bad-input path.
"""

from __future__ import annotations

import math

import pytest
import torch

import reliefops.objects as ob
from reliefops._validation import ReliefTypeError, ReliefValueError
from reliefops.io import ReliefIOError
from reliefops.io.objects import load_object, save_object
from reliefops.objects import (
    ReliefObject,
    face_directions,
    face_frames,
    face_points,
    object_from_mesh,
    object_from_sdf,
    render_object,
    visible_faces,
)
from reliefops.objects.box import _AXIS_OF_FACE
from reliefops.types import Camera, DirectionalLight, ReliefTexture
from tests.analytic import (
    compare,
    depth_edges,
    iou,
    psnr,
    ring_cameras,
    rotation_matrix,
    sphere_sdf,
    spheres_sdf,
    superellipsoid_fn,
    trace_spheres,
    trace_superellipsoid,
)
from tests.scenes import stack_objects

FACE_RES = 48
VIEW = (72, 72)
FOCAL = 72.0
DISTANCE = 3.5


def color_fn(points: torch.Tensor) -> torch.Tensor:
    """A smooth 3D colour field (values in [0.1, 0.9])."""
    p = points.double()
    return 0.5 + 0.4 * torch.stack([torch.sin(3 * p[:, 0] + 0.5), torch.cos(2.5 * p[:, 1]),
                                    torch.sin(2 * p[:, 2] + 1)], dim=-1)


def truth_color(hit) -> torch.Tensor:
    b, _, h, w = hit.points.shape
    pts = torch.nan_to_num(hit.points).permute(0, 2, 3, 1).reshape(-1, 3)
    c = color_fn(pts).reshape(b, h, w, 3).permute(0, 3, 1, 2)
    return torch.where(hit.mask, c, torch.zeros_like(c))


SUPER_R = rotation_matrix([1.0, 2.0, 0.5], 0.6)
TWO_CENTERS = [[-0.35, 0.0, 0.0], [0.35, 0.1, 0.0]]
TWO_RADII = [0.55, 0.5]

CASES = {
    "sphere": dict(
        sdf=sphere_sdf([0.1, 0.0, 0.0], 0.8), box=dict(center=[0.1, 0.0, 0.0],
                                                        half_extents=[0.85, 0.85, 0.85]),
        trace=lambda cam: trace_spheres(cam, [[0.1, 0.0, 0.0]], [0.8]), target=[0.1, 0, 0]),
    "superellipsoid": dict(
        sdf=superellipsoid_fn([0, 0, 0], [0.9, 0.6, 0.5], 4, SUPER_R),
        box=dict(center=[0.0, 0.0, 0.0], half_extents=[0.92, 0.62, 0.52], rotation=SUPER_R),
        trace=lambda cam: trace_superellipsoid(cam, [0, 0, 0], [0.9, 0.6, 0.5], 4, SUPER_R),
        target=[0, 0, 0]),
    "two_spheres": dict(
        sdf=spheres_sdf(TWO_CENTERS, TWO_RADII),
        box=dict(center=[0.0, 0.05, 0.0], half_extents=[0.92, 0.62, 0.57]),
        trace=lambda cam: trace_spheres(cam, TWO_CENTERS, TWO_RADII), target=[0, 0.05, 0]),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def sdf_case(request):
    case = CASES[request.param]
    obj = object_from_sdf(case["sdf"], resolution=FACE_RES, color_fn=color_fn, **case["box"])
    cam = ring_cameras(case["target"], DISTANCE, VIEW, FOCAL, elevations=(-55.0, 5.0, 70.0))
    return request.param, obj, cam, case["trace"](cam)


def test_fidelity_against_analytic_ray_trace(sdf_case):
    """Views all around, one batched call: IoU >= 0.98, depth within 0.5 %, PSNR >= 28 dB."""
    name, obj, cam, truth = sdf_case
    out = render_object(obj, cam)
    assert out.color.shape == (cam.batch, 3, *VIEW)
    m = compare(out, truth, truth_color(truth))
    assert float(m["iou"].min()) >= 0.98, (name, m["iou"])
    # Depth over pixels both cover: away from silhouettes and occlusion boundaries (pixels
    # that straddle two surfaces) >= 99.5 % are within 0.5 % of the truth in every view,
    # >= 97 % of all pixels both cover, and the median error is far below.
    assert float(m["depth_within_interior"].min()) >= 0.995, (name, m["depth_within_interior"])
    assert float(m["depth_within"].min()) >= 0.97, (name, m["depth_within"])
    assert float(m["depth_median"].max()) <= 0.001, (name, m["depth_median"])
    assert float(m["psnr"].median()) >= 28.0, (name, m["psnr"])
    assert float(m["psnr"].min()) >= 28.0, (name, m["psnr"])
    # Every visible face contributes somewhere, and face ids are consistent with the mask.
    assert bool(((out.face >= 0) == out.mask).all())
    assert bool(torch.isnan(out.coords).all(dim=1, keepdim=True).eq(~out.mask).all())


def test_nearest_face_selection_also_meets_the_bar(sdf_case):
    """The plain z-min over faces (face_select="nearest") is within the targets too; the
    default sampling-aware choice is at least as good in colour."""
    name, obj, cam, truth = sdf_case
    near = compare(render_object(obj, cam, face_select="nearest"), truth, truth_color(truth))
    best = compare(render_object(obj, cam), truth, truth_color(truth))
    assert float(near["iou"].min()) >= 0.98, name
    assert float(near["psnr"].median()) >= 28.0, name
    assert float(best["psnr"].median()) >= float(near["psnr"].median()) - 0.5, name


def uv_sphere(rings: int, center, radius):
    """A closed UV-sphere mesh (poles included)."""
    th = torch.linspace(0, math.pi, rings + 1, dtype=torch.float64)[1:-1, None]
    ph = (torch.arange(2 * rings, dtype=torch.float64) * math.pi / rings)[None]
    ring = torch.stack([torch.sin(th) * torch.cos(ph), torch.sin(th) * torch.sin(ph),
                        torch.cos(th).expand(-1, 2 * rings)], dim=-1).reshape(-1, 3)
    verts = torch.cat([ring, torch.tensor([[0, 0, 1.0], [0, 0, -1.0]], dtype=torch.float64)])
    w, rows = 2 * rings, rings - 1
    i, j = torch.meshgrid(torch.arange(rows - 1), torch.arange(w), indexing="ij")
    a, b = i * w + j, i * w + (j + 1) % w
    c, d = (i + 1) * w + j, (i + 1) * w + (j + 1) % w
    quads = torch.cat([torch.stack([a, b, c], -1).reshape(-1, 3),
                       torch.stack([b, d, c], -1).reshape(-1, 3)])
    top, bot = rows * w, rows * w + 1
    jj = torch.arange(w)
    caps = torch.cat([torch.stack([torch.full_like(jj, top), jj, (jj + 1) % w], -1),
                      torch.stack([torch.full_like(jj, bot), (rows - 1) * w + (jj + 1) % w,
                                   (rows - 1) * w + jj], -1)])
    center = torch.as_tensor(center, dtype=torch.float64)
    return verts * radius + center, torch.cat([quads, caps])


def test_mesh_object_against_analytic_sphere():
    verts, tris = uv_sphere(48, [0.1, 0.0, 0.0], 0.8)
    obj = object_from_mesh(verts, tris, resolution=FACE_RES, color_fn=color_fn)
    cam = ring_cameras([0.1, 0, 0], DISTANCE, VIEW, FOCAL)
    truth = trace_spheres(cam, [[0.1, 0.0, 0.0]], [0.8])
    m = compare(render_object(obj, cam), truth, truth_color(truth))
    assert float(m["iou"].min()) >= 0.98, m["iou"]
    assert float(m["depth_within_interior"].min()) >= 0.995, m["depth_within_interior"]
    assert float(m["psnr"].median()) >= 28.0, m["psnr"]


def test_mesh_and_sdf_faces_agree():
    """The orthographic rasteriser and the SDF depth search see the same sphere."""
    verts, tris = uv_sphere(64, [0.0, 0.0, 0.0], 0.7)
    box = dict(center=[0.0, 0.0, 0.0], half_extents=[0.8, 0.75, 0.9])
    mesh = object_from_mesh(verts, tris, resolution=32, vertex_colors=(verts + 1) / 2, **box)
    sdf = object_from_sdf(sphere_sdf([0, 0, 0], 0.7), resolution=32, extend_rim=False,
                          color_fn=lambda p: (p + 1) / 2, **box)
    frontal = ob.face_sampling(sdf)[0] > 0.5  # surface within 60 degrees of the face axis
    for k in range(6):
        both = mesh.faces[k].mask & sdf.faces[k].mask
        inner = both.sum() / sdf.faces[k].mask.sum()
        assert float(inner) > 0.97
        full = 2 * torch.tensor(box["half_extents"])[_AXIS_OF_FACE[k]]
        err = ((mesh.faces[k].displacement - sdf.faces[k].displacement) * full).abs()
        # Chordal error of a 64-ring sphere of radius 0.7 is 0.7 (1 - cos(pi / 64)) = 8.4e-4
        # radially; along the face axis it grows as 1 / cos toward the rim.
        assert float(err[both & frontal[k]].max()) < 2e-3
        sel = (both & frontal[k]).expand(-1, 3, -1, -1)
        col_err = (mesh.faces[k].color - sdf.faces[k].color)[sel].abs()
        assert float(col_err.max()) < 5e-3


# -- layout ------------------------------------------------------------------------------------

def test_face_table_matches_the_cubemap_module():
    """Two independent implementations of OpenGL's table agree (objects vs ops.cubemap)."""
    from reliefops.ops.cubemap import face_to_direction

    s, t = torch.rand(50, dtype=torch.float64), torch.rand(50, dtype=torch.float64)
    ours = face_directions(s, t)  # (6, 3, 50)
    for k in range(6):
        theirs = face_to_direction(torch.full((50,), k), s, t)  # (50, 3)
        torch.testing.assert_close(ours[k].T, theirs)


def small_object(disp, rotation=None, center=(0.2, -0.1, 0.3), half=(0.5, 0.7, 0.6),
                 res=16, dtype=torch.float64):
    faces = [ReliefTexture(torch.rand(1, 3, res, res, dtype=dtype),
                           torch.full((1, 1, res, res), disp, dtype=dtype)) for _ in range(6)]
    rot = torch.eye(3, dtype=dtype) if rotation is None else rotation.to(dtype)
    return ReliefObject(torch.tensor(center, dtype=dtype), torch.tensor(half, dtype=dtype),
                        rot, faces)


def test_face_points_follow_design_layout():
    """Displacement 0 puts texel (u, v) of face k at center + R (half * d_k(u/W, v/H))."""
    rot = rotation_matrix([0.3, 1.0, -0.2], 0.9)
    obj = small_object(0.0, rot, res=8)
    pts = face_points(obj)[0]  # (6, 3, 8, 8)
    s = (torch.arange(8, dtype=torch.float64) + 0.5) / 8
    dirs = face_directions(s[None, :], s[:, None])  # (6, 3, 8, 8)
    local = dirs * obj.half_extents[0][None, :, None, None]
    expected = torch.einsum("ij,kjhw->kihw", rot, local) + obj.center[0][None, :, None, None]
    torch.testing.assert_close(pts, expected)
    # Displacement 1 reaches the opposite face: +X texel at d = 1 lies on the plane x = -hx.
    far = face_points(small_object(1.0, res=8))[0]
    torch.testing.assert_close(far[0, 0], torch.full((8, 8), 0.2 - 0.5, dtype=torch.float64))
    frames = face_frames(obj)
    assert len(frames) == 6
    normal_in = -(rot @ torch.tensor([2 * 0.5, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(frames[0].height[0], normal_in)


def box_truth(cam, center, half):
    """Analytic ray trace of an axis-aligned box (slab method)."""
    from tests.analytic import pixel_rays

    eye, rays = pixel_rays(cam)
    lo = (torch.tensor(center) - torch.tensor(half)).double()[None, :, None, None]
    hi = (torch.tensor(center) + torch.tensor(half)).double()[None, :, None, None]
    o = eye[:, :, None, None]
    with torch.no_grad():
        t1, t2 = (lo - o) / rays, (hi - o) / rays
        tnear = torch.minimum(t1, t2).amax(1, keepdim=True)
        tfar = torch.maximum(t1, t2).amin(1, keepdim=True)
    hit = (tnear <= tfar) & (tnear > 0)
    return torch.where(hit, tnear, torch.full_like(tnear, float("inf"))), hit


def box_sdf(center, half):
    center = torch.tensor(center, dtype=torch.float64)
    half = torch.tensor(half, dtype=torch.float64)

    def fn(p):
        q = (p.double() - center).abs() - half
        return q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)

    return fn


def test_box_object_is_exact_on_its_planes():
    """A box from its SDF: depth on its planes is exact to float precision.

    Known limitation, measured here: where two box faces meet at a sharp edge, each face's
    texture ends at the edge (rim vertices on the silhouette) and no other face overlaps it
    (docs/objects.md); the silhouette IoU of a 48-texel box in 64-px views is 0.95-1.00
    (with rims at texel centres, extend_rim=True, seams up to a texel wide: 0.91-0.97).
    """
    center, half = [0.2, -0.1, 0.3], [0.25, 0.35, 0.3]
    obj = object_from_sdf(box_sdf(center, half), center, [0.5, 0.7, 0.6], resolution=FACE_RES,
                          dtype=torch.float64)
    cam = ring_cameras(center, 3.0, (64, 64), 70.0, elevations=(-40.0, 25.0),
                       dtype=torch.float64)
    out = render_object(obj, cam)
    depth, hit = box_truth(cam, center, half)
    assert float(iou(out.mask, hit).min()) >= 0.94
    from tests.analytic import Hit

    edges = depth_edges(Hit(depth, depth.expand(-1, 3, -1, -1), hit))
    interior = out.mask & hit & ~edges
    rel = ((out.depth - depth) / depth).abs()[interior]
    assert float(rel.median()) < 1e-6  # the planes are exact
    assert float((rel <= 0.005).double().mean()) >= 0.99  # rim texels at the edges differ


def test_coords_and_face_map_back_to_the_ray_hit():
    """Each pixel's (face, coords, displacement) maps back through the face frame to the
    3D point its camera ray hits: checks the mirrored cube-map layout end to end."""
    obj = small_object(0.25)
    cam = ring_cameras([0.2, -0.1, 0.3], 3.0, (64, 64), 70.0, dtype=torch.float64)
    out = render_object(obj, cam)
    assert set(out.face[out.mask].unique().tolist()) == set(range(6))
    frames = face_frames(obj)
    origin = torch.stack([f.origin[0] for f in frames])  # (6, 3)
    u_axis = torch.stack([f.u_axis[0] for f in frames])
    v_axis = torch.stack([f.v_axis[0] for f in frames])
    height = torch.stack([f.height[0] for f in frames])
    k = out.face.clamp_min(0)[:, 0]  # (B, h, w)
    u, v = out.coords[:, 0] / 16, out.coords[:, 1] / 16
    x = (origin[k] + u[..., None] * u_axis[k] + v[..., None] * v_axis[k] + 0.25 * height[k])
    from tests.analytic import pixel_rays

    eye, rays = pixel_rays(cam)
    ray_pts = eye[:, None, None, :] + out.depth[:, 0, ..., None] * rays.permute(0, 2, 3, 1)
    err = (x - ray_pts).norm(dim=-1)[out.mask[:, 0]]
    assert float(err.max()) < 1e-6
    # The +X face plate (displacement 0.25) lies on x = 0.2 + 0.5 * 0.5.
    on_px = out.mask[:, 0] & (out.face[:, 0] == 0)
    torch.testing.assert_close(ray_pts[on_px][:, 0], torch.full_like(ray_pts[on_px][:, 0], 0.45))


def test_visible_faces_and_only_those_render():
    obj = small_object(0.5, center=(0.0, 0.0, 0.0), half=(1.0, 1.0, 1.0))
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    eyes = torch.tensor([[4.0, 0.2, 0.1], [-3.0, 3.0, 0.0], [2.0, -2.5, 3.0]],
                        dtype=torch.float64)
    cam = Camera.look_at(eyes, torch.zeros(3, 3, dtype=torch.float64),
                         torch.tensor([0.1, 0.2, 1.0], dtype=torch.float64).expand(3, 3), K,
                         (64, 64))
    seen = visible_faces(obj, cam)
    assert seen.tolist() == [[True, False, False, False, False, False],
                             [False, True, True, False, False, False],
                             [True, False, False, True, True, False]]
    out = render_object(obj, cam)
    for b in range(3):
        used = set(out.face[b][out.mask[b]].unique().tolist())
        assert used <= set(seen[b].nonzero()[:, 0].tolist()) and used


def test_batched_objects_and_float32_float64():
    """B objects with B cameras give exactly the per-item results; dtype follows the input."""
    a = object_from_sdf(sphere_sdf([0, 0, 0], 0.7), [0, 0, 0], [0.8] * 3, resolution=24,
                        color_fn=color_fn)
    b = object_from_sdf(sphere_sdf([0.1, 0, 0], 0.5), [0.1, 0, 0], [0.6] * 3, resolution=24,
                        color_fn=color_fn)
    both = stack_objects([a, b])
    cam = ring_cameras([0, 0, 0], 3.0, (48, 48), 50.0, elevations=(20.0,), azimuths=2)
    cam = cam.expand(cam.batch)
    batched = render_object(both, cam)
    for i, single in enumerate((a, b)):
        one = render_object(single, Camera(cam.K[i:i + 1], cam.R[i:i + 1], cam.t[i:i + 1],
                                           cam.size))
        torch.testing.assert_close(batched.color[i:i + 1], one.color)
        torch.testing.assert_close(batched.depth[i:i + 1], one.depth)
        assert torch.equal(batched.face[i:i + 1], one.face)
    out64 = render_object(a.to(torch.float64), cam.to(torch.float64))
    assert out64.color.dtype == torch.float64 and out64.depth.dtype == torch.float64
    assert batched.color.dtype == torch.float32


def test_lambert_shading_passes_through_with_normal_maps():
    """shading/lights reach render: Lambert of the object against the analytic sphere's
    albedo * max(0, N . L), with per-face normal maps from the SDF."""
    center = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)
    obj = object_from_sdf(sphere_sdf(center, 0.8), center, [0.85] * 3, resolution=FACE_RES,
                          color_fn=color_fn, normals=True)
    cam = ring_cameras([0, 0, 0], DISTANCE, VIEW, FOCAL, elevations=(-30.0, 40.0))
    light_dir = torch.tensor([0.3, 0.8, 0.5])
    sun = DirectionalLight(light_dir, torch.ones(3))
    out = render_object(obj, cam, shading="lambert", lights=sun)
    truth = trace_spheres(cam, [[0.0, 0.0, 0.0]], [0.8])
    normal = torch.nan_to_num(truth.points) / 0.8
    lam = (normal * (light_dir / light_dir.norm()).double()[None, :, None, None]).sum(1, True)
    expected = truth_color(truth) * lam.clamp_min(0)
    both = out.mask & truth.mask
    assert float(psnr(out.color, expected, both).median()) >= 28.0
    assert out.normal is not None
    # World normals of the render point outward (the face normal maps' z is along the
    # inward height, negated when rendered from outside).
    radial = (out.normal.double() * normal).sum(1, keepdim=True)[both]
    assert float(radial.median()) > 0.99


# -- saving / loading --------------------------------------------------------------------------

def test_save_load_round_trip_bit_exact(tmp_path):
    obj = object_from_sdf(spheres_sdf(TWO_CENTERS, TWO_RADII), [0.0, 0.05, 0.0],
                          [0.92, 0.62, 0.57], SUPER_R, resolution=16, color_fn=color_fn,
                          normals=True)
    path = save_object(tmp_path / "two.exr", obj)
    back = load_object(path)
    for a, b in zip(obj.faces, back.faces, strict=True):
        assert torch.equal(a.color, b.color) and torch.equal(a.displacement, b.displacement)
        assert torch.equal(a.mask, b.mask) and torch.equal(a.normal, b.normal)
        assert a.offset is not None and torch.equal(a.offset, b.offset)
    for name in ("center", "half_extents", "rotation"):
        assert torch.equal(getattr(obj, name), getattr(back, name))
    # Every part is also a framed relief texture for the relief reader.
    from reliefops.io import load_relief

    tex, frame = load_relief(path)
    torch.testing.assert_close(frame.height, face_frames(obj)[0].height)


def test_io_errors(tmp_path):
    obj = small_object(0.3, dtype=torch.float32)
    with pytest.raises(ReliefValueError, match=r"save_object: `path` must be an \.exr"):
        save_object(tmp_path / "o.png", obj)
    with pytest.raises(ReliefIOError, match="does not exist"):
        save_object(tmp_path / "missing" / "o.exr", obj)
    with pytest.raises(ReliefIOError, match="no such file"):
        load_object(tmp_path / "nothing.exr")
    from reliefops.io import save_relief

    single = save_relief(tmp_path / "relief.exr", obj.faces[0])
    with pytest.raises(ReliefIOError, match="not a relief-object file"):
        load_object(single)
    good = save_object(tmp_path / "o.exr", obj)
    data = good.read_bytes()
    bad = tmp_path / "cut.exr"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReliefIOError):
        load_object(bad)
    two = ReliefObject(torch.zeros(2, 3), torch.ones(3), torch.eye(3), list(obj.faces))
    with pytest.raises(ReliefValueError, match="a batch of 1"):
        save_object(tmp_path / "b.exr", two)


# -- bad input ---------------------------------------------------------------------------------

def faces_of(res=8, n=6, channels=3):
    return [ReliefTexture(torch.rand(1, channels, res, res), torch.rand(1, 1, res, res))
            for _ in range(n)]


def test_wrong_number_of_faces():
    with pytest.raises(ReliefValueError, match=r"`faces` must be six ReliefTexture.*but got 5"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces_of(n=5))
    with pytest.raises(ReliefTypeError, match="`faces` must be a sequence of six"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces_of()[0])
    bad = faces_of()
    bad[3] = torch.rand(1, 3, 8, 8)
    with pytest.raises(ReliefTypeError, match=r"`faces\[3\]` must be a ReliefTexture"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), bad)


def test_faces_of_different_sizes_channels_or_normals():
    faces = faces_of()
    faces[2] = faces_of(res=9)[0]
    with pytest.raises(ReliefValueError, match=r"faces\[2\] \(\+Y\).*size \(8, 8\).*but got "
                                               r"size \(9, 9\)"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
    faces = faces_of()
    faces[5] = faces_of(channels=4)[0]
    with pytest.raises(ReliefValueError, match="3 colour channels"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
    faces = faces_of()
    faces[1] = ReliefTexture(faces[1].color, faces[1].displacement,
                             torch.zeros(1, 3, 8, 8) + torch.tensor([0, 0, 1.0])[:, None, None])
    with pytest.raises(ReliefValueError, match="normal map if and only if"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)


def test_bad_box():
    with pytest.raises(ReliefValueError, match="`half_extents` must be positive"):
        ReliefObject(torch.zeros(3), torch.tensor([1.0, 0.0, 1.0]), torch.eye(3), faces_of())
    with pytest.raises(ReliefValueError, match="`rotation` must be a rotation matrix"):
        ReliefObject(torch.zeros(3), torch.ones(3), torch.diag(torch.tensor([1.0, 1, -1])),
                     faces_of())
    with pytest.raises(ReliefValueError, match="batch sizes"):
        ReliefObject(torch.zeros(2, 3), torch.ones(3, 3), torch.eye(3), faces_of())


def test_camera_inside_the_box():
    obj = small_object(0.3, center=(0.0, 0.0, 0.0), half=(1.0, 1.0, 1.0), dtype=torch.float32)
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    eyes = torch.tensor([[4.0, 0.0, 0.0], [0.5, 0.2, -0.9]])
    cam = Camera.look_at(eyes, torch.zeros(2, 3), torch.tensor([0.0, 1.0, 0.1]).expand(2, 3), K,
                         (64, 64))
    with pytest.raises(ReliefValueError, match=r"render_object: `cam` must be outside the "
                                               r"object's box.*but got camera 1 at box-local"):
        render_object(obj, cam)
    with pytest.raises(ReliefValueError, match="face_select"):
        render_object(obj, Camera(cam.K[:1], cam.R[:1], cam.t[:1], cam.size), face_select="x")
    with pytest.raises(ReliefTypeError, match="`obj` must be a ReliefObject"):
        render_object(obj.faces[0], cam)


def test_empty_masks_render_empty_without_nan():
    """Documented: empty texels are never drawn; an all-empty object renders empty."""
    faces = [ReliefTexture(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8),
                           mask=torch.zeros(1, 1, 8, 8, dtype=torch.bool)) for _ in range(6)]
    obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
    cam = ring_cameras([0, 0, 0], 4.0, (32, 32), 30.0, elevations=(10.0,), azimuths=3)
    out = render_object(obj, cam)
    assert not bool(out.mask.any())
    assert bool(torch.isposinf(out.depth).all()) and bool((out.face == -1).all())
    assert bool((out.color == 0).all()) and bool(torch.isnan(out.coords).all())
    # One face empty: the others still draw, that face never appears.
    full = small_object(0.4, dtype=torch.float32)
    faces = list(full.faces)
    faces[0] = ReliefTexture(faces[0].color, faces[0].displacement,
                             mask=torch.zeros(1, 1, 16, 16, dtype=torch.bool))
    part = ReliefObject(full.center, full.half_extents, full.rotation, faces)
    out = render_object(part, ring_cameras(full.center[0].tolist(), 3.0, (32, 32), 30.0,
                                           elevations=(10.0,), azimuths=3))
    assert bool(out.mask.any()) and not bool((out.face == 0).any())


def test_object_builders_reject_bad_input():
    with pytest.raises(ReliefValueError, match="no face ray meets"):
        object_from_sdf(sphere_sdf([5.0, 0, 0], 0.5), [0, 0, 0], [1, 1, 1], resolution=8)
    with pytest.raises(ReliefTypeError, match="`sdf` must be a callable"):
        object_from_sdf(3.0, [0, 0, 0], [1, 1, 1])
    with pytest.raises(ReliefValueError, match=r"`sdf` must be a callable returning shape"):
        object_from_sdf(lambda p: p, [0, 0, 0], [1, 1, 1], resolution=4)
    with pytest.raises(ReliefValueError, match="`resolution` must be a"):
        object_from_sdf(sphere_sdf([0, 0, 0], 0.5), [0, 0, 0], [1, 1, 1], resolution=0)
    verts, tris = uv_sphere(8, [0, 0, 0], 0.5)
    with pytest.raises(ReliefTypeError, match="`faces_idx` must be an integer array"):
        object_from_mesh(verts, tris.double())
    with pytest.raises(ReliefValueError, match=r"`faces_idx` must be indices in"):
        object_from_mesh(verts, tris + 1000)
    with pytest.raises(ReliefValueError, match=r"`vertex_colors` must be of shape"):
        object_from_mesh(verts, tris, vertex_colors=torch.rand(3, 3))
