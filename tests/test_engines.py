"""The compiled CPU kernels agree with the vectorised torch rasteriser (any-device path)."""

import pytest
import torch

import reliefops as ro
from reliefops.ops import _raster_cpu
from reliefops.ops.raster import rasterize_grid_mesh

pytestmark = pytest.mark.skipif(not _raster_cpu.AVAILABLE, reason="numba is not installed")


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
    monkeypatch.setattr(_raster_cpu, "AVAILABLE", False)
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
    monkeypatch.setattr(_raster_cpu, "AVAILABLE", False)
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


def test_batched_colour_is_exactly_the_per_view_colour_on_any_thread_count():
    """A batch's colour is fetched view by view by the kernel thread that drew the view
    (grid_sample per view): exactly the colour, mask, depth and coords of per-view calls."""
    tex, frame, cam = _scene(dtype=torch.float32)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        full = cam.expand(cam.batch)
        views = [ro.render(tex, frame, ro.Camera(full.K[i:i + 1], full.R[i:i + 1],
                                                 full.t[i:i + 1], cam.size))
                 for i in range(cam.batch)]
        batched = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            batched[threads] = ro.render(tex, frame, cam)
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
        out = ro.render(ro.ReliefTexture(color, tex.displacement), frame, cam)
    finally:
        torch.set_num_threads(previous)
    out.color.sum().backward()
    assert color.grad is not None and float(color.grad.abs().sum()) > 0
