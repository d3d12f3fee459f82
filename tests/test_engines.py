"""The compiled CPU kernels agree with their vectorised torch references (the any-device
paths): the mesh rasteriser, and the view-space splat (``splat_cpu`` against
``_splat.splat_warp`` on pixels, step for step: the same winners, so float64 agrees to
rounding)."""

import importlib

import pytest
import torch

import reliefops as ro
from reliefops.engines import mesh_cpu
from reliefops.ops import _splat
from reliefops.ops.raster import rasterize_grid_mesh

render_module = importlib.import_module("reliefops.render")

pytestmark = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")


def _scene(dtype=torch.float64, mask=False):
    height, width = 24, 32
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype) + 0.5,
                          torch.arange(width, dtype=dtype) + 0.5, indexing="ij")
    displacement = (0.7 * torch.exp(-((u - 12) ** 2 + (v - 10) ** 2) / 30.0)
                    + 0.5 * ((u > 20) & (u < 26) & (v > 6) & (v < 16)).to(dtype))
    color = torch.stack([torch.sin(u / 3) * 0.5 + 0.5, torch.cos(v / 4) * 0.5 + 0.5,
                         (u + v) / (height + width)])[None]
    tex_mask = ((u - 16) ** 2 + (v - 12) ** 2 < 120)[None, None] if mask else None
    tex = ro.ReliefTexture(color, displacement.clamp(0, 1)[None, None], mask=tex_mask)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.3, 1.0), height_scale=0.3)
    K = torch.tensor([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]], dtype=dtype)
    eyes = torch.tensor([[0.5, -0.7, -1.4], [-1.2, 0.2, -0.5], [0.0, 0.0, -2.0]], dtype=dtype)
    cam = ro.Camera.look_at(eyes, torch.zeros(3, dtype=dtype),
                            torch.tensor([0.0, -1, 0], dtype=dtype), K, (60, 80))
    return tex, frame, cam


@pytest.mark.parametrize("mask", [False, True])
def test_fused_kernel_matches_torch_rasteriser(monkeypatch, mask):
    tex, frame, cam = _scene(mask=mask)
    fused = ro.render(tex, frame, cam)
    monkeypatch.setenv("RELIEFOPS_ENGINE", "torch")
    vectorised = ro.render(tex, frame, cam)
    assert torch.equal(fused.mask, vectorised.mask) or (
        (fused.mask != vectorised.mask).float().mean() < 1e-3)
    both = fused.mask & vectorised.mask
    assert both.sum() > 1000
    # Samples on a shared edge are covered by both triangles (conservative rasterisation) and
    # near-ties may go either way, which moves an attribute by at most the edge tolerance.
    coord_err = (fused.coords - vectorised.coords).abs().amax(1, keepdim=True)[both]
    assert coord_err.max() < 1e-4
    assert torch.quantile(coord_err, 0.99) < 1e-9
    assert ((fused.depth - vectorised.depth).abs()[both] / fused.depth[both]).max() < 1e-6
    assert (fused.color - vectorised.color).abs().amax(1, keepdim=True)[both].max() < 1e-4


@pytest.mark.parametrize("view", ["magnified", "inside_the_relief"])
def test_fused_kernel_matches_torch_rasteriser_close_up(monkeypatch, view):
    """Cells covering many samples (the kernel's scanline path), and a camera inside the
    relief volume with vertices behind it (unusable vertices, clipped triangles)."""
    tex, frame, _ = _scene()
    dtype = torch.float64
    if view == "magnified":  # about 6 pixels per texel
        eye, target, focal = [0.1, -0.2, -0.45], [0.0, 0.0, 0.0], 300.0
    else:  # 0.12 above the plane, below the tallest relief (0.3 * 0.7 + ...)
        eye, target, focal = [-0.5, -0.3, -0.12], [0.3, 0.1, -0.05], 60.0
    K = torch.tensor([[focal, 0, 39.5], [0, focal, 29.5], [0, 0, 1]], dtype=dtype)
    cam = ro.Camera.look_at(torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype),
                            torch.tensor([0.0, -1, 0], dtype=dtype), K, (60, 80))
    fused = ro.render(tex, frame, cam)
    monkeypatch.setenv("RELIEFOPS_ENGINE", "torch")
    vectorised = ro.render(tex, frame, cam)
    assert (fused.mask != vectorised.mask).float().mean() < 1e-3
    both = fused.mask & vectorised.mask
    assert both.sum() > 1000
    coord_err = (fused.coords - vectorised.coords).abs().amax(1, keepdim=True)[both]
    assert torch.quantile(coord_err, 0.99) < 1e-9
    assert ((fused.depth - vectorised.depth).abs()[both] / fused.depth[both]).max() < 1e-6


def test_visibility_engines_agree_on_a_warped_grid():
    torch.manual_seed(0)
    hv, wv = 20, 26
    ys, xs = torch.meshgrid(torch.arange(hv, dtype=torch.float64),
                            torch.arange(wv, dtype=torch.float64), indexing="ij")
    pos = torch.stack([xs * 1.7 + 0.3 * torch.sin(ys), ys * 1.4 + 0.4 * torch.cos(xs)])[None]
    weight = (1.0 + 0.5 * torch.rand(1, 1, hv, wv, dtype=torch.float64))
    valid = torch.rand(1, 1, hv, wv) > 0.05
    attributes = torch.cat([pos, weight], 1)
    results = [rasterize_grid_mesh(pos, weight, valid, attributes, (36, 44), torch.ones(1),
                                   engine=engine) for engine in ("torch", "numba")]
    (a_t, w_t, m_t), (a_n, w_n, m_n) = results
    assert torch.equal(m_t, m_n)
    assert (a_t - a_n).abs().max() < 1e-9
    assert (w_t - w_n).abs().max() < 1e-12


@pytest.mark.parametrize("method", ["mesh", "splat"])
def test_batched_colour_is_exactly_the_per_view_colour_on_any_thread_count(method):
    """A batch's colour is fetched view by view by the kernel thread that drew the view
    (grid_sample per view): exactly the colour, mask, depth and coords of per-view calls."""
    tex, frame, cam = _scene(dtype=torch.float32)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        full = cam.expand(cam.batch)
        views = [ro.render(tex, frame, ro.Camera(full.K[i:i + 1], full.R[i:i + 1],
                                                 full.t[i:i + 1], cam.size), method=method)
                 for i in range(cam.batch)]
        batched = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            batched[threads] = ro.render(tex, frame, cam, method=method)
    finally:
        torch.set_num_threads(previous)
    for out in batched.values():
        assert out.color.dtype == torch.float32
        for i, one in enumerate(views):
            assert torch.equal(out.mask[i:i + 1], one.mask)
            assert torch.equal(out.depth[i:i + 1], one.depth)
            assert torch.equal(out.color[i:i + 1], one.color)
            torch.testing.assert_close(out.coords[i:i + 1], one.coords, equal_nan=True,
                                       atol=0, rtol=0)
    # A colour that needs a gradient takes grid_sample (differentiable) on any thread count.
    color = tex.color.clone().requires_grad_(True)
    torch.set_num_threads(2)
    try:
        out = ro.render(ro.ReliefTexture(color, tex.displacement), frame, cam, method=method)
    finally:
        torch.set_num_threads(previous)
    out.color.sum().backward()
    assert color.grad is not None and float(color.grad.abs().sum()) > 0


def _splat_reference(monkeypatch, tex, frame, cam, **kwargs):
    """``render(method="splat")`` through the torch reference (numba switched off)."""
    with monkeypatch.context() as patch:
        patch.setenv("RELIEFOPS_ENGINE", "torch")
        return ro.render(tex, frame, cam, method="splat", **kwargs)


def _assert_same_splat(kernel, reference, min_pixels, coords_atol=1e-9, depth_rtol=1e-12,
                       mask_mismatch=0.0):
    assert float((kernel.mask != reference.mask).float().mean()) <= mask_mismatch
    both = kernel.mask & reference.mask
    assert int(both.sum()) > min_pixels
    coord_err = (kernel.coords - reference.coords).abs().amax(1, keepdim=True)[both]
    assert float(coord_err.max()) < coords_atol
    rel = ((kernel.depth - reference.depth).abs()[both] / reference.depth[both]).max()
    assert float(rel) < depth_rtol
    assert float((kernel.color - reference.color).abs().amax(1, keepdim=True)[both].max()) < 1e-4
    empty = ~kernel.mask
    assert bool(torch.isnan(kernel.coords[empty.expand_as(kernel.coords)]).all())
    assert bool(torch.isinf(kernel.depth[empty]).all())


@pytest.mark.parametrize("mask", [False, True])
def test_splat_kernel_matches_its_torch_reference(monkeypatch, mask):
    """Three views (oblique, low grazing, head-on) of bumps and a block (walls): footprints,
    wall lines, hole filling and the models agree to rounding in float64."""
    tex, frame, cam = _scene(mask=mask)
    kernel = ro.render(tex, frame, cam, method="splat")
    reference = _splat_reference(monkeypatch, tex, frame, cam)
    _assert_same_splat(kernel, reference, 2000 if mask else 3000)


@pytest.mark.parametrize("view", ["magnified", "beyond_reach", "minified"])
def test_splat_kernel_matches_its_torch_reference_close_up_and_far(monkeypatch, view):
    """3 to 9 pixels per texel (footprints of many pixels; the nearest neighbours beyond
    the lines' reach), about 30 (beyond every footprint: wall lines and the fill join the
    vertices) and about 3 texels per pixel (many vertices per pixel, most footprints holding
    no pixel centre)."""
    tex, frame, _ = _scene()
    dtype = torch.float64
    eye, focal = {"magnified": ([0.1, -0.2, -0.45], 60.0),
                  "beyond_reach": ([0.1, -0.2, -0.45], 300.0),
                  "minified": ([0.3, -0.5, -3.0], 22.0)}[view]
    K = torch.tensor([[focal, 0, 39.5], [0, focal, 29.5], [0, 0, 1]], dtype=dtype)
    cam = ro.Camera.look_at(torch.tensor(eye, dtype=dtype), torch.zeros(3, dtype=dtype),
                            torch.tensor([0.0, -1, 0], dtype=dtype), K, (60, 80))
    kernel = ro.render(tex, frame, cam, method="splat")
    reference = _splat_reference(monkeypatch, tex, frame, cam)
    _assert_same_splat(kernel, reference, {"magnified": 4000, "beyond_reach": 200,
                                           "minified": 60}[view])


def test_splat_kernel_float32_matches_its_torch_reference(monkeypatch):
    """float32: the kernel works in float64 and the reference in float32, so a few footprint
    boundaries and z-test ties fall the other way; a pixel that changes winner moves by at
    most the overlap between neighbouring footprints."""
    tex, frame, cam = _scene(dtype=torch.float32)
    kernel = ro.render(tex, frame, cam, method="splat")
    reference = _splat_reference(monkeypatch, tex, frame, cam)
    assert kernel.coords.dtype == torch.float32 and kernel.depth.dtype == torch.float32
    assert float((kernel.mask != reference.mask).float().mean()) < 2e-3
    both = kernel.mask & reference.mask
    coord_err = (kernel.coords - reference.coords).abs().amax(1, keepdim=True)[both]
    assert float(torch.quantile(coord_err, 0.99)) < 1e-4
    assert float(coord_err.max()) < 0.2


def test_splat_kernel_constants_are_the_references():
    """The kernel writes the reference's constants out (numba caches compiled code per
    file), and its hole filling is written for the one ring the reference uses in a view."""
    from reliefops.engines import splat_cpu

    for name in ("_RADIUS_EPS", "_SOURCE_EPS", "_EDGE_EPS", "_SMOOTH_RATIO", "_MIN_DET",
                 "_LINE_MIN_GAP", "_WALL_RATIO", "_STRETCH_RATIO", "_FOLD_EPS"):
        assert getattr(splat_cpu, name) == getattr(_splat, name), name
    assert splat_cpu.FILL_ITERATIONS == _splat.VIEW_FILL_ITERATIONS


def _median_pixels_per_texel(out) -> float:
    """Median magnification of a render (pixels per texel, from the source coordinates'
    differences between neighbouring pixels)."""
    c = out.coords[0]
    dx, dy = c[:, :-1, 1:] - c[:, :-1, :-1], c[:, 1:, :-1] - c[:, :-1, :-1]
    det = (dx[0] * dy[1] - dx[1] * dy[0]).abs()
    det = det[torch.isfinite(det) & (det > 0)]
    return float(torch.median(det.rsqrt()))


def _magnified_view(frame, tex, eye, pixels_per_texel, dtype=torch.float64):
    """A camera at ``eye`` looking at the quad's centre with the focal length that gives
    the wanted median magnification, and an image that holds the whole relief box."""
    import math

    def view(focal):
        pose = ro.Camera.look_at(eye, torch.zeros(3, dtype=dtype),
                                 torch.tensor([0.0, -1, 0], dtype=dtype),
                                 torch.eye(3, dtype=dtype), (1, 1))
        o, a, b, f = frame.origin[0], frame.u_axis[0], frame.v_axis[0], frame.height[0]
        box = torch.stack([o + i * a + j * b + k * f for i in (0, 1) for j in (0, 1)
                           for k in (0, 1)]) @ pose.R[0].T + pose.t[0]
        xy = box[:, :2] / box[:, 2:]
        lo, hi = xy.min(0).values, xy.max(0).values
        w, h = (int(math.ceil(float(x) * focal)) + 6 for x in hi - lo)
        principal = -lo * focal + 3.41  # silhouettes off the pixel centres
        K = torch.tensor([[focal, 0, float(principal[0])], [0, focal, float(principal[1])],
                          [0, 0, 1]], dtype=dtype)
        return ro.Camera(K[None], pose.R, pose.t, (h, w))

    # the magnification scales with the focal length (the same rays, a scaled image)
    measured = _median_pixels_per_texel(ro.render(tex, frame, view(70.0)))
    return view(70.0 * pixels_per_texel / measured)


@pytest.mark.parametrize("pixels_per_texel", [1, 2, 4, 6, 8])
def test_splat_covers_what_mesh_covers_up_to_8_pixels_per_texel(monkeypatch, pixels_per_texel):
    """The engine tests' scene (bumps and a block) from its three eyes, magnified to a median
    of 1-8 pixels per texel: splat's mask against mesh's, IoU >= 0.98 in each view, by the
    kernel and by the torch reference (before the fix: 0.977 at 4, 0.949 at 6, 0.940 at 8;
    links compared each gap with its neighbours', which the quad's half-texel border ring,
    foreshortened walls and the 16-pixel link cap broke)."""
    tex, frame, cam = _scene()
    for eye in cam.center:
        view = _magnified_view(frame, tex, eye, pixels_per_texel)
        mesh = ro.render(tex, frame, view)
        kernel = ro.render(tex, frame, view, method="splat")
        reference = _splat_reference(monkeypatch, tex, frame, view)
        for out in (kernel, reference):
            iou = float((out.mask & mesh.mask).sum() / (out.mask | mesh.mask).sum())
            assert iou >= 0.98, (eye.tolist(), iou)


def _random_relief_view(rng, transposed, side, pixels_per_texel, dtype=torch.float64):
    """A seeded relief (one to three gaussians scaled to a random top, up to two square
    blocks: walls; heights up to half the quad: steep slopes) on a unit quad, seen from a
    random eye outside the relief volume (12-80 degrees of elevation, any azimuth) with the
    focal length that gives the wanted median magnification.  ``transposed``: the other
    handedness (axes and texture swapped); ``side="back"``: the height flipped."""
    import math

    size = int(rng.integers(20, 29))
    v, u = torch.meshgrid(torch.arange(size, dtype=dtype) + 0.5,
                          torch.arange(size, dtype=dtype) + 0.5, indexing="ij")
    disp = torch.zeros_like(u)
    for _ in range(int(rng.integers(1, 4))):
        cu, cv = rng.uniform(0, size, 2)
        sigma = rng.uniform(size / 12, size / 4)
        disp = disp + rng.uniform(0.3, 1) * torch.exp(-((u - cu) ** 2 + (v - cv) ** 2)
                                                      / (2 * sigma ** 2))
    disp = disp / disp.max() * rng.uniform(0.3, 1.0)
    for _ in range(int(rng.integers(0, 3))):
        i0, j0 = (int(k) for k in rng.integers(0, size - 4, 2))
        s = int(rng.integers(3, size // 2))
        disp[i0:i0 + s, j0:j0 + s] = float(rng.uniform(0.2, 1.0))
    color = torch.stack([torch.sin(u / 3) * 0.5 + 0.5, torch.cos(v / 4) * 0.5 + 0.5,
                         (u + v) / (2 * size)])[None]
    disp = disp.clamp(0, 1)[None, None]
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0),
                                     height_scale=float(rng.uniform(0.15, 0.5)))
    if transposed:
        frame = ro.ReliefFrame(frame.origin, frame.v_axis, frame.u_axis, frame.height)
        color, disp = color.transpose(-1, -2), disp.transpose(-1, -2)
    if side == "back":
        frame = ro.ReliefFrame(frame.origin, frame.u_axis, frame.v_axis, -frame.height)
    el, az = math.radians(rng.uniform(12, 80)), math.radians(rng.uniform(0, 360))
    eye = rng.uniform(1.5, 3.0) * torch.tensor([math.cos(el) * math.cos(az),
                                                math.cos(el) * math.sin(az), -math.sin(el)],
                                               dtype=dtype)
    tex = ro.ReliefTexture(color, disp)
    pose = ro.Camera.look_at(eye, torch.zeros(3, dtype=dtype),
                             torch.tensor([0.0, 0.0, -1.0], dtype=dtype),
                             torch.eye(3, dtype=dtype), (1, 1))
    o, a, b, f = frame.origin[0], frame.u_axis[0], frame.v_axis[0], frame.height[0]
    box = torch.stack([o + i * a + j * b + k * f for i in (0, 1) for j in (0, 1)
                       for k in (0, 1)]) @ pose.R[0].T + pose.t[0]
    xy = box[:, :2] / box[:, 2:]
    lo, hi = xy.min(0).values, xy.max(0).values

    def view(focal):
        w, h = (int(math.ceil(float(x) * focal)) + 6 for x in hi - lo)
        principal = -lo * focal + 3.41  # silhouettes off the pixel centres
        K = torch.tensor([[focal, 0, float(principal[0])], [0, focal, float(principal[1])],
                          [0, 0, 1]], dtype=dtype)
        return ro.Camera(K[None], pose.R, pose.t, (h, w))

    measured = _median_pixels_per_texel(ro.render(tex, frame, view(40.0), side=side))
    return tex, frame, view(40.0 * pixels_per_texel / measured)


@pytest.mark.parametrize("transposed", [False, True], ids=["frame", "transposed_frame"])
@pytest.mark.parametrize("side", ["front", "back"])
def test_splat_covers_what_mesh_covers_on_random_reliefs_up_to_8_pixels_per_texel(
        monkeypatch, transposed, side):
    """Seeded reliefs with blocks (walls) and steep smooth slopes, 1-8 pixels per texel,
    both handednesses and sides (10 scenes each, 40 in all): splat's mask against mesh's,
    IoU >= 0.98, and render's output contract, by the kernel and by the torch reference.
    Before walls were drawn as the mesh's triangles (one-pixel lines then): 60 of 192 such
    scenes below 0.98, down to 0.82 at 5-8 pixels per texel; before the relief's own
    silhouettes (cells with a triangle facing away) were drawn as the mesh's triangles,
    0.979 at 1 pixel per texel (12 pixels of 565 differed, 4 now)."""
    import numpy as np

    from tests.ops.test_splat import _contract_violations

    rng = np.random.default_rng(11 + 2 * transposed + (side == "back"))
    for k in range(10):
        pixels_per_texel = 1 + k % 8
        tex, frame, view = _random_relief_view(rng, transposed, side, pixels_per_texel)
        mesh = ro.render(tex, frame, view, side=side)
        kernel = ro.render(tex, frame, view, method="splat", side=side)
        reference = _splat_reference(monkeypatch, tex, frame, view, side=side)
        for out in (kernel, reference):
            iou = float((out.mask & mesh.mask).sum() / (out.mask | mesh.mask).sum())
            assert iou >= 0.98, (k, pixels_per_texel, iou)
            assert not any(_contract_violations(out, tex.size).values()), k
