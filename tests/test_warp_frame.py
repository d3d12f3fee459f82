"""ro.warp_frame: RGB-D frames re-projected as a torn, rasterised pixel grid.

Against a ray-traced truth (a relief scene rendered by tests/groundtruth.py into a source
RGB-D frame and a target view), metamorphic relations (identity pose, batch == loop, float32
== float64), engine parity, gradients in colour, the tear / cull / fill options, interop
with OpenCV and kornia, and the error paths.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.ops.raster import rasterize_grid_mesh
from reliefops.warp_frame import pose_from_kornia, rgbd_from_opencv, tear_mask
from tests.groundtruth import raymarch
from tests.scenes import color_texture, displacement_map


def _K(f=40.0, h=32, w=32, dtype=torch.float64):
    return torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=dtype)


def _pose(angle_deg=0.0, t=(0.0, 0.0, 0.0), axis=1, dtype=torch.float64):
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    T = torch.eye(4, dtype=dtype)
    i, j = [k for k in range(3) if k != axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    T[:3, 3] = torch.tensor(t, dtype=dtype)
    return T


def _frame(h=32, w=32, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    color = torch.rand(1, 3, h, w, generator=g, dtype=dtype)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype),
                            indexing="ij")
    depth = (2.0 + 0.2 * torch.sin(xs / 5) * torch.cos(ys / 7))[None, None]
    return color, depth


# -- metamorphic --------------------------------------------------------------------------------

@pytest.mark.parametrize("engine", ["auto", "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identity_pose_returns_the_source(engine, dtype):
    color, depth = _frame(dtype=dtype)
    out = ro.warp_frame(color, depth, _K(dtype=dtype), torch.eye(4, dtype=dtype), engine=engine)
    assert bool(out.mask.all())
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    tol = 1e-5 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(out.coords[0].double(), torch.stack([xs, ys]).double(),
                               atol=tol, rtol=0)
    torch.testing.assert_close(out.color, color, atol=tol, rtol=0)
    torch.testing.assert_close(out.depth, depth, atol=tol * 10, rtol=tol)
    assert out.color.dtype == dtype and out.filled is None


def test_batch_equals_loop():
    color, depth = _frame()
    color = torch.cat([color, color.flip(-1)])
    depth = torch.cat([depth, depth * 1.1])
    poses = torch.stack([_pose(5, (0.1, 0, 0)), _pose(-8, (0, 0.05, 0.1), axis=0)])
    batched = ro.warp_frame(color, depth, _K(), poses)
    for b in range(2):
        single = ro.warp_frame(color[b:b + 1], depth[b:b + 1], _K(), poses[b])
        assert torch.equal(batched.mask[b], single.mask[0])
        torch.testing.assert_close(batched.color[b], single.color[0], rtol=0, atol=0)
        torch.testing.assert_close(batched.coords[b], single.coords[0], equal_nan=True)


def test_float32_matches_float64():
    color, depth = _frame()
    T = _pose(6, (0.1, -0.05, 0.05))
    a = ro.warp_frame(color, depth, _K(), T)
    b = ro.warp_frame(color.float(), depth.float(), _K().float(), T.float())
    agree = (a.mask == b.mask).double().mean()
    assert agree > 0.995
    both = a.mask & b.mask
    err = (a.color - b.color.double()).abs()[both.expand_as(a.color)]
    assert float(err.max()) < 1e-4


@pytest.mark.parametrize("cull", ["back", "none"])
def test_engines_agree(cull):
    color, depth = _frame(seed=1)
    depth = depth.clone()
    depth[..., 10:18, 12:20] = 1.5  # a box in front: a tear around it
    depth[..., 0, 0] = 0.0  # no data
    T = _pose(10, (0.15, 0.0, 0.05))
    a = ro.warp_frame(color, depth, _K(), T, engine="numba", cull=cull)
    b = ro.warp_frame(color, depth, _K(), T, engine="torch", cull=cull)
    agree = (a.mask == b.mask).double().mean()
    assert agree > 0.995
    both = a.mask & b.mask
    err = (a.coords - b.coords).abs()[both.expand(-1, 2, -1, -1)]
    assert float(err.median()) < 1e-9 and float(err.max()) < 1e-4  # edges: tie-breaks
    assert bool(a.mask.any()) and not bool(a.mask.all())


def test_raster_drop_mask_parity():
    """rasterize_grid_mesh's per-triangle drop mask in both engines."""
    ys, xs = torch.meshgrid(torch.arange(6.0), torch.arange(6.0), indexing="ij")
    pos = torch.stack([xs, ys])[None].double() * 1.5
    weight = torch.ones(1, 1, 6, 6, dtype=torch.float64)
    valid = torch.ones(1, 1, 6, 6, dtype=torch.bool)
    drop = torch.zeros(1, 5, 5, 2, dtype=torch.bool)
    drop[0, 2, 2, :] = True
    drop[0, 1, 3, 0] = True
    outs = [rasterize_grid_mesh(pos, weight, valid, pos, (9, 9), torch.ones(1), engine=e,
                                drop=drop) for e in ("torch", "numba")]
    assert torch.equal(outs[0][2], outs[1][2])
    assert not bool(outs[0][2].all())
    full = rasterize_grid_mesh(pos, weight, valid, pos, (9, 9), torch.ones(1))[2]
    assert int(full.sum()) > int(outs[0][2].sum())


# -- against the ray-traced truth ---------------------------------------------------------------

@pytest.fixture(scope="module")
def relief_rgbd():
    """A sharp relief (terraces, a thin wall, a pit) ray-traced into a head-on source RGB-D
    frame and an oblique target view, 64x64."""
    tex = ro.ReliefTexture(color_texture(48, 48, seed=3), displacement_map("steps", 48, 48))
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=torch.float64), (1.0, 1.0),
                                     height_scale=0.2)
    K = torch.tensor([[75.0, 0, 31.5], [0, 75.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    up = [0.0, -1.0, 0.0]
    src = ro.Camera.look_at([0.0, 0.0, -1.25], [0.0, 0, 0], up, K, (64, 64))
    dst = ro.Camera.look_at([0.5, 0.35, -1.15], [0.0, 0, 0], up, K, (64, 64))
    truth_src = raymarch(tex, frame, src)
    truth_dst = raymarch(tex, frame, dst)
    return src, dst, truth_src, truth_dst


def _rigid(cam):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = cam.R[0], cam.t[0]
    return T


def test_against_raytraced_truth(relief_rgbd):
    src, dst, truth_src, truth_dst = relief_rgbd
    depth = torch.where(truth_src.mask, truth_src.depth, torch.zeros_like(truth_src.depth))
    color = truth_src.color * truth_src.mask
    T = _rigid(dst) @ torch.linalg.inv(_rigid(src))
    out = ro.warp_frame(color, depth, src.K, T)
    assert out.mask.dtype == torch.bool and bool(out.mask.any())
    # where drawn: the truth's surface, at its depth, seeing its source pixel
    both = out.mask & truth_dst.mask
    rel = ((out.depth - truth_dst.depth).abs() / truth_dst.depth)[both]
    assert float(rel.median()) < 1e-3
    # the rest: floor drawn where a wall the source only grazes hides it in the target
    assert float((rel < 0.01).double().mean()) > 0.95
    X = truth_dst.position[0].reshape(3, -1)
    proj = src.K[0] @ (src.R[0] @ X + src.t[0][:, None])
    seen = (proj[:2] / proj[2]).reshape(2, 64, 64)
    good = both[0, 0] & (rel.new_zeros(both.shape)[0, 0] == 0)
    good[both[0, 0]] = rel < 0.01
    err = (out.coords[0] - seen).norm(dim=0)[good]
    assert float(err.median()) < 0.1
    # colour: PSNR over the pixels drawn on the right surface
    mse = ((out.color - truth_dst.color) ** 2).mean(1, keepdim=True)[0, 0][good].mean()
    assert 10 * math.log10(1 / float(mse)) > 28
    # empty pixels follow the RenderResult convention
    empty = ~out.mask
    assert bool(torch.isinf(out.depth[empty]).all()) and bool(torch.isnan(
        out.coords[empty.expand(-1, 2, -1, -1)]).all())
    assert float(out.color[empty.expand(-1, 3, -1, -1)].abs().max()) == 0.0


def test_tears_leave_holes_not_sheets(relief_rgbd):
    src, dst, truth_src, truth_dst = relief_rgbd
    depth = torch.where(truth_src.mask, truth_src.depth, torch.zeros_like(truth_src.depth))
    T = _rigid(dst) @ torch.linalg.inv(_rigid(src))
    torn = ro.warp_frame(truth_src.color, depth, src.K, T)
    sheet = ro.warp_frame(truth_src.color, depth, src.K, T, max_depth_ratio=None,
                          min_angle_deg=None)
    assert bool((torn.mask <= sheet.mask).all())
    extra = sheet.mask & ~torn.mask
    assert int(extra.sum()) > 10  # the walls a sheet stretches over
    # the sheet's extra pixels are off the truth's surface (stretched), the torn ones are not
    rel_sheet = ((sheet.depth - truth_dst.depth).abs() / truth_dst.depth)[extra
                                                                          & truth_dst.mask]
    assert float((rel_sheet > 0.01).double().mean()) > 0.5


def test_tear_rule():
    depth = torch.ones(1, 1, 4, 6, dtype=torch.float64)
    depth[..., 3:] = 1.5
    K = _K(10.0, 4, 6)
    torn = tear_mask(depth, K)
    assert bool(torn[:, :, 2].all()) and not bool(torn[:, :, :2].any())
    assert not bool(tear_mask(depth, K, max_depth_ratio=0.6, min_angle_deg=None).any())
    # the step's wall runs along the rays: the angle rule alone tears it too
    by_angle = tear_mask(depth, K, max_depth_ratio=None, min_angle_deg=30)
    assert bool(by_angle[:, :, 2].all()) and not bool(by_angle[:, :, :2].any())
    assert not bool(tear_mask(depth, K, max_depth_ratio=None, min_angle_deg=None).any())


# -- options ------------------------------------------------------------------------------------

def test_back_faces_culled_or_drawn():
    """A plane seen from behind: culled by default, drawn with cull="none"; mirrored
    intrinsics keep the front faces."""
    color, _ = _frame()
    depth = torch.full((1, 1, 32, 32), 2.0, dtype=torch.float64)
    behind = _pose(180, (0.0, 0.0, 4.0))  # turned around, the plane 2 in front again
    out = ro.warp_frame(color, depth, _K(), behind)
    assert not bool(out.mask.any())
    both = ro.warp_frame(color, depth, _K(), behind, cull="none")
    assert float(both.mask.double().mean()) > 0.9
    # seen from behind, the image is mirrored: source x falls as target x grows
    assert float(both.coords[0, 0, 16, 10]) > float(both.coords[0, 0, 16, 20])
    K_m = _K().clone()
    K_m[0, 0] = -K_m[0, 0]
    mirrored = ro.warp_frame(color, depth, K_m, _pose(3, (0.05, 0, 0)))
    assert float(mirrored.mask.double().mean()) > 0.85


def test_fill_far_side():
    color = torch.zeros(1, 3, 32, 32, dtype=torch.float64)
    color[:, 0] = 1.0  # background red
    depth = torch.full((1, 1, 32, 32), 3.0, dtype=torch.float64)
    depth[..., 10:22, 10:22] = 1.5
    color[..., 10:22, 10:22] = torch.tensor([0.0, 0.0, 1.0])[:, None, None]  # box blue
    T = _pose(0, (0.2, 0, 0))
    plain = ro.warp_frame(color, depth, _K(), T)
    filled = ro.warp_frame(color, depth, _K(), T, fill="far_side")
    assert torch.equal(plain.mask, filled.mask)
    assert bool(filled.filled.any()) and not bool((filled.filled & filled.mask).any())
    hole = filled.filled[0, 0]
    # the hole takes the far side: the red background, at its depth
    assert float(filled.color[0, 0][hole].min()) > 0.99
    assert float(filled.depth[0, 0][hole].min()) > 2.9
    painted = ro.warp_frame(color, depth, _K(), T, fill="inpaint")
    assert torch.equal(painted.filled, filled.filled)
    assert float(painted.color[0, 0][hole].mean()) > 0.5


def test_vertices_behind_the_target_camera():
    color, depth = _frame()
    T = _pose(0, (0.0, 0.0, -2.05))  # the surface straddles the target's camera plane
    out = ro.warp_frame(color, depth, _K(), T)
    assert bool(torch.isfinite(out.depth[out.mask]).all())
    assert bool((out.depth[out.mask] > 0).all())


def test_gradcheck_color():
    color, depth = _frame(4, 5)
    color = color[:, :2].clone().requires_grad_(True)
    K = _K(8.0, 4, 5)
    T = _pose(4, (0.05, 0.02, 0.0))
    for engine in ("auto", "torch"):
        assert torch.autograd.gradcheck(
            lambda c, e=engine: ro.warp_frame(c, depth, K, T, engine=e).color, (color,))


def test_depth_gradient_flows_on_the_torch_path():
    color, depth = _frame(8, 8)
    depth = depth.clone().requires_grad_(True)
    out = ro.warp_frame(color, depth, _K(10.0, 8, 8), _pose(3, (0.05, 0, 0)))
    out.depth[out.mask].sum().backward()
    assert depth.grad is not None and bool(depth.grad.abs().sum() > 0)


# -- interop ------------------------------------------------------------------------------------

def test_opencv_inputs_and_warpframe_recipe():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth_mm = np.full((24, 32), 2000, np.uint16)
    depth_mm[:2] = 0
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    Rt = _pose(4, (0.05, 0, 0)).numpy()
    color, depth, K_t, T = rgbd_from_opencv(bgr, depth_mm, K, Rt)
    assert color.shape == (1, 3, 24, 32) and float(depth[0, 0, 5, 5]) == pytest.approx(2.0)
    assert float(color[0, 0, 3, 4]) == pytest.approx(bgr[3, 4, 2] / 255)  # RGB out
    assert float(depth[0, 0, 0, 0]) == 0.0
    ours = ro.warp_frame(color, depth, K_t, T)
    d_cv, _, m_cv = cv2.warpFrame(depth_mm.astype(np.float32) / 1000, bgr, None, Rt, K)
    hit = torch.from_numpy((m_cv > 0) & (d_cv > 0))[None, None] & ours.mask
    assert int(hit.sum()) > 300
    err = (ours.depth - torch.from_numpy(d_cv)[None, None]).abs()[hit]
    assert float(err.max()) < 0.02


def test_kornia_cameras():
    from kornia.geometry.camera import PinholeCamera

    K4 = torch.eye(4, dtype=torch.float64)[None]
    K4[0, :3, :3] = _K()
    E_src = torch.eye(4, dtype=torch.float64)[None]
    E_dst = _pose(5, (0.1, 0, 0))[None]
    size = (torch.tensor([32.0], dtype=torch.float64), torch.tensor([32.0], dtype=torch.float64))
    K, T, K_dst, out_size = pose_from_kornia(PinholeCamera(K4, E_src, *size),
                                             PinholeCamera(K4, E_dst, *size))
    torch.testing.assert_close(T, E_dst)
    color, depth = _frame()
    out = ro.warp_frame(color, depth, K, T, size=out_size, K_dst=K_dst)
    ref = ro.warp_frame(color, depth, _K(), E_dst[0])
    assert torch.equal(out.mask, ref.mask)


# -- errors -------------------------------------------------------------------------------------

def test_errors():
    color, depth = _frame()
    K, T = _K(), torch.eye(4, dtype=torch.float64)
    with pytest.raises(ro.ReliefValueError, match=r"warp_frame: `depth` must be of shape"):
        ro.warp_frame(color, depth.expand(1, 2, 32, 32), K, T)
    with pytest.raises(ro.ReliefValueError, match=r"`depth` must be of spatial size"):
        ro.warp_frame(color, depth[..., :16], K, T)
    with pytest.raises(ro.ReliefTypeError, match=r"`depth` must be a float32 or float64"):
        ro.warp_frame(color, depth.to(torch.int32), K, T)
    with pytest.raises(ro.ReliefTypeError, match=r"`color` must be a torch.Tensor"):
        ro.warp_frame(color.numpy(), depth, K, T)
    bad = depth.clone()
    bad[..., 3, 3] = -1.0
    with pytest.raises(ro.ReliefValueError, match=r"`depth` must be >= 0 where finite"):
        ro.warp_frame(color, bad, K, T)
    with pytest.raises(ro.ReliefValueError, match=r"`K` must be an invertible"):
        ro.warp_frame(color, depth, torch.diag(torch.tensor([0.0, 40, 1],
                                                            dtype=torch.float64)), T)
    with pytest.raises(ro.ReliefValueError, match=r"`K_dst` must be an intrinsic matrix"):
        ro.warp_frame(color, depth, K, T, K_dst=K * 2)
    scaled = T.clone()
    scaled[:3, :3] *= 1.1
    with pytest.raises(ro.ReliefValueError, match=r"`src_to_dst` must be rigid"):
        ro.warp_frame(color, depth, K, scaled)
    mirror = T.clone()
    mirror[0, 0] = -1.0
    with pytest.raises(ro.ReliefValueError, match=r"det\(R\) = \+1"):
        ro.warp_frame(color, depth, K, mirror)
    with pytest.raises(ro.ReliefValueError, match=r"`src_to_dst` must be of shape"):
        ro.warp_frame(color, depth, K, T[:3])
    projective = T.clone()
    projective[3, 0] = 0.1
    with pytest.raises(ro.ReliefValueError, match=r"last row"):
        ro.warp_frame(color, depth, K, projective)
    with pytest.raises(ro.ReliefValueError, match=r"`fill` must be one of"):
        ro.warp_frame(color, depth, K, T, fill="magic")
    with pytest.raises(ro.ReliefValueError, match=r"`method` must be one of"):
        ro.warp_frame(color, depth, K, T, method="splat")
    with pytest.raises(ro.ReliefValueError, match=r"`max_depth_ratio` must be a finite"):
        ro.warp_frame(color, depth, K, T, max_depth_ratio=-1)
    with pytest.raises(ro.ReliefValueError, match=r"`min_angle_deg` must be in \[0, 90\)"):
        ro.warp_frame(color, depth, K, T, min_angle_deg=90)
    with pytest.raises(ro.ReliefValueError, match=r"batch sizes"):
        ro.warp_frame(color.expand(2, -1, -1, -1), depth, K, torch.eye(4).double().expand(3, 4,
                                                                                          4))
    with pytest.raises(ro.ReliefValueError, match=r"`size` must be a \(height, width\)"):
        ro.warp_frame(color, depth, K, T, size=(0, 4))


@pytest.mark.parametrize("engine", ["auto", "torch"])
def test_empty_batch_and_thin_frames(engine):
    K = _K(10.0, 8, 8)
    out = ro.warp_frame(torch.rand(0, 3, 8, 8), torch.ones(0, 1, 8, 8), K, torch.eye(4),
                        engine=engine)
    assert out.color.shape == (0, 3, 8, 8)
    row = ro.warp_frame(torch.rand(1, 3, 1, 8), torch.ones(1, 1, 1, 8), K, torch.eye(4),
                        engine=engine)
    assert bool(row.mask.all())  # a single row: the extended grid still has cells


def test_no_data_is_not_drawn():
    color, depth = _frame()
    depth = depth.clone()
    depth[..., :, :8] = 0.0
    depth[..., :, 8:10] = float("nan")
    depth[..., :, 10:12] = float("inf")
    out = ro.warp_frame(color, depth, _K(), torch.eye(4, dtype=torch.float64))
    assert not bool(out.mask[..., :, :12].any()) and bool(out.mask[..., :, 12:].all())


# -- the compiled kernel's own paths ------------------------------------------------------------

def _stepped_frame(dtype=torch.float64, batch=1):
    """A frame with a box in front (tears around it), no-data pixels and a hole of NaN."""
    color, depth = _frame(dtype=dtype, seed=1)
    depth = depth.clone()
    depth[..., 10:18, 12:20] = 1.5
    depth[..., 0, 0] = 0.0
    depth[..., 20:23, 3:9] = float("nan")
    if batch > 1:
        color = torch.cat([color, color.flip(-1)])
        depth = torch.cat([depth, depth * 1.05])
    return color, depth


_KERNEL_CASES = [
    # (name, options, mirrored K)
    ("defaults", {}, False),
    ("no tears", {"max_depth_ratio": None, "min_angle_deg": None}, False),
    ("ratio only", {"min_angle_deg": None}, False),
    ("both sides", {"cull": "none"}, False),
    ("mirrored K", {}, True),
    ("mirrored K, both sides", {"cull": "none"}, True),
    ("pixel centres", {"extend": False}, False),
    ("other size", {"size": (40, 36)}, False),
]


@pytest.mark.parametrize(("name", "options", "mirrored"), _KERNEL_CASES,
                         ids=[c[0] for c in _KERNEL_CASES])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_colour_fetch_is_grid_samples(name, options, mirrored, dtype):
    """The kernel's own bilinear fetch (engine stage "warp_color") gives grid_sample's
    colour at the same coordinates; everything else is the same arrays."""
    color, depth = _stepped_frame(dtype, batch=2)
    K = _K(dtype=dtype)
    if mirrored:
        K[0, 0] = -K[0, 0]
    poses = torch.stack([_pose(10, (0.15, 0.0, 0.05)), _pose(-6, (0.0, 0.1, 0.1), axis=0)])
    fused = ro.warp_frame(color, depth, K, poses.to(dtype), **options)
    with ro.engines.forced("torch", stages=("warp_color",)):
        sampled = ro.warp_frame(color, depth, K, poses.to(dtype), **options)
    assert bool(fused.mask.any()) and not bool(fused.mask.all())
    assert torch.equal(fused.mask, sampled.mask)
    assert torch.equal(fused.depth, sampled.depth)
    torch.testing.assert_close(fused.coords, sampled.coords, rtol=0, atol=0, equal_nan=True)
    # float32: grid_sample works from a float32 grid (rounding of 1e-7 of the image size)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(fused.color, sampled.color, rtol=0, atol=tol)
    assert fused.color.dtype == dtype and fused.depth.dtype == dtype


@pytest.mark.parametrize(("name", "options", "mirrored"), _KERNEL_CASES,
                         ids=[c[0] for c in _KERNEL_CASES])
def test_kernel_matches_the_torch_path(name, options, mirrored):
    """The compiled kernel against the torch path over the options, both handednesses and a
    batch of two: the same pixels, the same source pixels (edges: tie-breaks)."""
    color, depth = _stepped_frame(batch=2)
    K = _K()
    if mirrored:
        K[0, 0] = -K[0, 0]
    poses = torch.stack([_pose(10, (0.15, 0.0, 0.05)), _pose(-6, (0.0, 0.1, 0.1), axis=0)])
    a = ro.warp_frame(color, depth, K, poses, engine="compiled", **options)
    b = ro.warp_frame(color, depth, K, poses, engine="torch", **options)
    assert float((a.mask == b.mask).double().mean()) > 0.995
    both = a.mask & b.mask
    err = (a.coords - b.coords).abs()[both.expand(-1, 2, -1, -1)]
    assert float(err.median()) < 1e-9 and float(err.max()) < 1e-4
    colour = (a.color - b.color).abs()[both.expand(-1, 3, -1, -1)]
    assert float(colour.median()) < 1e-9
    assert bool(a.mask.any())


@pytest.mark.parametrize("cull", ["back", "none"])
def test_kernel_fill_matches_the_torch_path(cull):
    color, depth = _stepped_frame()
    T = _pose(10, (0.15, 0.0, 0.05))
    a = ro.warp_frame(color, depth, _K(), T, engine="compiled", cull=cull, fill="far_side")
    b = ro.warp_frame(color, depth, _K(), T, engine="torch", cull=cull, fill="far_side")
    assert bool(a.filled.any())
    assert float((a.filled == b.filled).double().mean()) > 0.995
    assert float((a.mask == b.mask).double().mean()) > 0.995


def test_negative_depth_is_refused_by_either_engine():
    color, depth = _frame()
    depth = depth.clone()
    depth[..., 5, 7] = -0.5
    for engine in ("compiled", "torch"):
        with pytest.raises(ro.ReliefValueError, match=r"1 negative value\(s\), the lowest -0.5"):
            ro.warp_frame(color, depth, _K(), torch.eye(4, dtype=torch.float64),
                          engine=engine)
    # the kernel can stop at a vertex behind the near plane before it reads the negative
    # value: the torch path it hands the frame to checks the sign
    depth[..., 30, 30] = -0.5
    depth[..., 5, 7] = 2.0
    with pytest.raises(ro.ReliefValueError, match=r"1 negative value\(s\)"):
        ro.warp_frame(color, depth, _K(), _pose(0, (0.0, 0.0, -1.9)))


def test_scratch_z_buffer_is_clean_after_every_kind_of_call():
    """The kernel's scratch z-buffer (kept between calls) never carries a frame into the
    next: after a frame it hands to the torch path (a vertex behind the near plane), a
    refused one, one of another size and a batch, the first call's result is unchanged."""
    color, depth = _stepped_frame()
    T = _pose(10, (0.15, 0.0, 0.05))
    first = ro.warp_frame(color, depth, _K(), T)
    ro.warp_frame(color, depth, _K(), _pose(0, (0.0, 0.0, -1.9)))  # behind the near plane
    bad = depth.clone()
    bad[..., 3, 3] = -1.0
    with pytest.raises(ro.ReliefValueError):
        ro.warp_frame(color, bad, _K(), T)
    ro.warp_frame(color, depth, _K(), T, size=(20, 24))
    ro.warp_frame(color.expand(3, -1, -1, -1), depth, _K(), T)
    again = ro.warp_frame(color, depth, _K(), T)
    for field in ("color", "depth", "mask", "coords"):
        torch.testing.assert_close(getattr(again, field), getattr(first, field), rtol=0,
                                   atol=0, equal_nan=True)


def test_colour_gradient_takes_the_grid_sample_fetch():
    """A colour that asks for a gradient is fetched by grid_sample (the engine contract's
    "warp_color" refusal): the gradient reaches it, and the values are the fused fetch's."""
    color, depth = _stepped_frame()
    T = _pose(10, (0.15, 0.0, 0.05))
    plain = ro.warp_frame(color, depth, _K(), T)
    leaf = color.clone().requires_grad_(True)
    out = ro.warp_frame(leaf, depth, _K(), T)
    assert out.color.requires_grad
    out.color.sum().backward()
    assert leaf.grad is not None and float(leaf.grad.sum()) > 0
    torch.testing.assert_close(out.color.detach(), plain.color, rtol=0, atol=1e-12)
