"""What the gradient is at occlusion boundaries and silhouettes (docs/gradients.md): one test
per statement there, in the doc's order.

samples=1: a pixel's value is that of the surface point seen at its centre, and so is its
gradient; which surface is seen (the z-test, the first crossing, the pre-warp's visibility)
and whether anything is seen (the mask, the coverage) carry none.  samples > 1: the
silhouettes' and occlusion boundaries' motion reaches colour and coverage through zero-valued
edge terms (reliefops.ops.antialias.edge_gradients), the forward value unchanged.
"""

from __future__ import annotations

import pytest
import torch
from groundtruth import supersampled

import reliefops as ro
from reliefops import engines
from reliefops.ops import raster

F64 = torch.float64
METHODS = ("mesh", "two_pass", "splat", "raymarch")
# How close a boundary pixel's gradient is to the front surface's own (docs/gradients.md):
# exact for the methods that evaluate the surface at the pixel; two_pass reads a texture-space
# offset map whose cells next to the boundary are the front's but interpolated from fewer of
# them, which changes the gradient (not the value, on a plane) by up to ~10 % here.
GRADIENT_AT_BOUNDARIES = {"mesh": dict(rtol=1e-7, atol=1e-9), "splat": dict(rtol=1e-7, atol=1e-9),
                          "raymarch": dict(rtol=1e-7, atol=1e-9),
                          "two_pass": dict(rtol=0.15, atol=1e-9)}


# --- an occlusion boundary: a block standing on a floor ------------------------------------


def _block(floor: float) -> torch.Tensor:
    """An 8 x 8 displacement: a 4 x 4 block of height 1 on a floor at ``floor`` (``floor=1``:
    the block's top everywhere, nothing behind it)."""
    displacement = torch.full((1, 1, 8, 8), floor, dtype=F64)
    displacement[..., 2:6, 2:6] = 1.0
    return displacement


def _block_scene():
    gen = torch.Generator().manual_seed(2)
    color = torch.rand(1, 3, 8, 8, generator=gen, dtype=F64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F64), (1.0, 1.0), height_scale=0.4)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]], dtype=F64)
    cam = ro.Camera.look_at([0.0, -1.3, -1.0], [0.0, 0.0, 0], [0.0, -1, 0], K, (32, 32))
    return color, frame, cam


def _render_block(floor_displacement, color, frame, cam, t, method):
    return ro.render(ro.ReliefTexture(color, floor_displacement), frame,
                     ro.Camera(cam.K, cam.R, t, cam.size), method=method)


def _front_of_occlusion_boundaries(out) -> torch.Tensor:
    """``(h, w)`` bool: pixels that see the block's flat top (inside its cells, away from the
    walls' triangles) next to a pixel that sees something farther (the floor it hides)."""
    u, v, z = out.coords[0, 0], out.coords[0, 1], out.depth[0, 0]
    top = (u > 2.6) & (u < 5.4) & (v > 2.6) & (v < 5.4) & out.mask[0, 0]
    behind = torch.zeros_like(top)
    for shift in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        behind |= (torch.roll(out.mask[0, 0], shift, (0, 1))
                   & (torch.roll(z, shift, (0, 1)) > z + 0.05))
    return top & behind


@pytest.mark.parametrize("method", METHODS)
def test_at_an_occlusion_boundary_the_pixel_has_the_front_surfaces_value_and_gradient(method):
    """A pixel on the block's top next to the floor it hides has the depth, coords and colour
    of the top, and their gradient w.r.t. the camera is the top's alone: the same as where
    the top is all there is (a floor raised to the block's height: nothing behind)."""
    color, frame, cam = _block_scene()
    results = []
    for floor in (0.0, 1.0):
        t = cam.t.clone().requires_grad_(True)
        out = _render_block(_block(floor), color, frame, cam, t, method)
        results.append((out, t))
    (hidden, t_hidden), (alone, t_alone) = results
    edge = _front_of_occlusion_boundaries(hidden)
    assert int(edge.sum()) >= 10
    for field in ("depth", "coords", "color"):
        a, b = getattr(hidden, field)[..., edge], getattr(alone, field)[..., edge]
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
        weights = torch.randn(a.shape, generator=torch.Generator().manual_seed(1), dtype=F64)
        grad_hidden, = torch.autograd.grad((a * weights).sum(), t_hidden, retain_graph=True)
        grad_alone, = torch.autograd.grad((b * weights).sum(), t_alone, retain_graph=True)
        assert float(grad_hidden.abs().sum()) > 0
        torch.testing.assert_close(grad_hidden, grad_alone, **GRADIENT_AT_BOUNDARIES[method])


@pytest.mark.parametrize("method", METHODS)
def test_the_hidden_surface_gets_no_gradient(method):
    """The texels a boundary pixel does not see (the floor behind the block) get exactly zero
    gradient from it; the block's texels get some."""
    color, frame, cam = _block_scene()
    with torch.no_grad():
        edge = _front_of_occlusion_boundaries(
            _render_block(_block(0.0), color, frame, cam, cam.t, method))
    displacement = _block(0.0).requires_grad_(True)
    out = _render_block(displacement, color, frame, cam, cam.t, method)
    (out.depth[..., edge].sum() + out.coords[..., edge].sum()).backward()
    grad = displacement.grad[0, 0]
    block = torch.zeros_like(grad, dtype=torch.bool)
    block[2:6, 2:6] = True
    assert float(grad[block].abs().sum()) > 0
    assert torch.equal(grad[~block], torch.zeros_like(grad[~block]))


def test_a_visibility_change_contributes_no_gradient():
    """Across a boundary crossing a pixel centre the value jumps (a finite difference over
    the crossing is the jump over the step), while the gradient is the one-sided derivative
    of the surface seen: a finite difference that stays on the front's side matches it."""
    color, frame, cam = _block_scene()
    t = cam.t.clone().requires_grad_(True)
    out = _render_block(_block(0.0), color, frame, cam, t, "mesh")
    edge = _front_of_occlusion_boundaries(out)
    direction = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)  # moves the block's sides across
    grads = torch.stack([torch.autograd.grad(out.depth[0, 0][edge][k], t, retain_graph=True)[0]
                         for k in range(int(edge.sum()))])
    analytic = (grads * direction).sum(-1)[:, 0]
    with torch.no_grad():
        def depth(step):
            return _render_block(_block(0.0), color, frame, cam, cam.t + step * direction,
                                 "mesh").depth[0, 0][edge]
        here = depth(0.0)
        crossed = False
        for step in (0.06, -0.06):  # 1.5 px: far enough for an edge to cross some of them
            moved = depth(step)
            jumped = (moved - here).abs() > 0.05
            if bool(jumped.any()):
                crossed = True
                jump_rate = ((moved - here) / step)[jumped].abs()
                assert bool((jump_rate > 10 * analytic[jumped].abs()).all())
            # the pixels that stayed on the top: the one-sided difference is the gradient
            small = depth(step * 1e-4)
            torch.testing.assert_close((small - here) / (step * 1e-4), analytic, rtol=1e-3,
                                       atol=1e-6)
        assert crossed


# --- silhouettes, empty pixels, coverage -----------------------------------------------------


def _quad_scene(constant_color: bool):
    """A gently displaced 6 x 6 relief wholly inside a 16 x 16 view (its silhouette at least
    three pixels from the image's border)."""
    gen = torch.Generator().manual_seed(5)
    color = torch.rand(1, 3, 6, 6, generator=gen, dtype=F64)
    if constant_color:  # the colour inside does not change: only coverage can
        color = torch.full_like(color, 0.7)
    displacement = 0.3 + 0.2 * torch.rand(1, 1, 6, 6, generator=gen, dtype=F64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F64), (1.0, 1.0), height_scale=0.1)
    K = torch.tensor([[9.0, 0, 7.5], [0, 9.0, 7.5], [0, 0, 1]], dtype=F64)
    cam = ro.Camera.look_at([0.15, -0.2, -1.3], [0.02, 0.01, 0], [0.0, -1, 0], K, (16, 16))
    return ro.ReliefTexture(color, displacement), frame, cam


def _moved(frame, cam, *, t=None, origin=None):
    frame = ro.ReliefFrame(frame.origin if origin is None else origin, frame.u_axis,
                           frame.v_axis, frame.height)
    return frame, ro.Camera(cam.K, cam.R, cam.t if t is None else t, cam.size)


@pytest.mark.parametrize("method", METHODS)
def test_with_one_sample_coverage_and_the_mask_carry_no_gradient(method):
    """samples=1: ``mask`` is bool, ``alpha`` has no gradient, and a constant colour's sum
    has exactly zero gradient w.r.t. the camera (its silhouette moves; nothing else can)."""
    tex, frame, cam = _quad_scene(constant_color=True)
    t = cam.t.clone().requires_grad_(True)
    out = ro.render(tex, *_moved(frame, cam, t=t), method=method)
    assert out.mask.dtype == torch.bool and not out.alpha.requires_grad
    grad, = torch.autograd.grad(out.color.sum(), t)
    assert torch.equal(grad, torch.zeros_like(grad))


@pytest.mark.parametrize("method", METHODS)
def test_empty_pixels_get_zero_gradient_and_finite_masked_sums(method):
    """Empty pixels: colour 0, depth +inf and coords NaN, all with zero gradient: a sum that
    masks them (or zeroes the NaN) has a finite gradient."""
    tex, frame, cam = _quad_scene(constant_color=False)

    def render(t):
        return ro.render(tex, *_moved(frame, cam, t=t), method=method)

    with torch.no_grad():
        empty = ~render(cam.t).mask
    assert bool(empty.any())
    for field in ("color", "depth", "coords"):
        def masked_sum(t, field=field):
            out = render(t)
            value = getattr(out, field)
            if field == "depth":
                value = torch.where(out.mask, value, 0.0)
            return torch.nan_to_num(value, nan=0.0)

        t = cam.t.clone().requires_grad_(True)
        grad, = torch.autograd.grad(masked_sum(t).sum(), t)
        assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0
        # each empty pixel's own gradient is zero
        per_pixel = torch.autograd.functional.jacobian(masked_sum, cam.t)  # (B, C, h, w, 1, 3)
        on_empty = per_pixel.movedim(1, -3)[empty.expand(-1, per_pixel.shape[1], -1, -1)
                                            .movedim(1, -1)]
        assert torch.equal(on_empty, torch.zeros_like(on_empty))


def test_a_pixel_next_to_the_edge_of_a_triangle_takes_the_edges_values():
    """Conservative rasterisation: a sample within 1e-4 px outside a triangle's edge is drawn
    with its barycentrics clamped onto the edge: it takes the edge's interpolation, and moving
    the vertex opposite the edge does not change it (zero gradient)."""
    px = torch.tensor([[0.0, 2.0, 0.0]], dtype=F64, requires_grad=True)
    py = torch.tensor([[0.0, 0.0, 1.0 - 5e-5]], dtype=F64)  # sample (0, 1): 5e-5 beyond it
    sample, tri, bary = raster.rasterize_triangles(px, py, torch.ones(1, 3, dtype=F64), (2, 3))
    assert 3 in sample.tolist()  # (x, y) = (0, 1), row 1 col 0
    at = sample.tolist().index(3)
    torch.testing.assert_close(bary[at], torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    grad, = torch.autograd.grad(bary[at, 2], px)
    assert torch.equal(grad, torch.zeros_like(grad))


# --- samples > 1: the edge terms --------------------------------------------------------------


@pytest.mark.parametrize("method", ["mesh", "raymarch"])
def test_edge_terms_leave_the_forward_value_unchanged(method):
    tex, frame, cam = _quad_scene(constant_color=False)
    with torch.no_grad(), engines.forced("torch"):  # the engine a gradient call runs
        plain = ro.render(tex, frame, cam, method=method, samples=4)
    t = cam.t.clone().requires_grad_(True)
    out = ro.render(tex, *_moved(frame, cam, t=t), method=method, samples=4)
    assert out.alpha.requires_grad
    assert torch.equal(out.color.detach(), plain.color)
    assert torch.equal(out.alpha.detach(), plain.alpha)
    assert torch.equal(out.depth.detach(), plain.depth)


def _truth_color_sum(tex, frame, cam) -> float:
    color, _ = supersampled(tex, frame, cam, n=16)
    return float(color.sum())


@pytest.mark.parametrize("wrt", ["t", "origin"])
@pytest.mark.parametrize("constant_color", [True, False])
def test_silhouette_gradients_match_a_finite_difference_of_the_supersampled_truth(
        wrt, constant_color):
    """The gradient of the summed colour w.r.t. the camera's translation (or the frame's
    origin), samples=16, against a central difference of the box-filtered ray-traced truth
    (16 x 16 rays per pixel): same sign, within 30 % (the z component, the largest, within
    5 %).  With a constant colour only the silhouette's motion changes the sum: samples=1
    gives exactly zero there."""
    tex, frame, cam = _quad_scene(constant_color)
    start = (cam.t if wrt == "t" else frame.origin).clone()
    grads = {}
    for samples in (1, 16):
        x = start.clone().requires_grad_(True)
        out = ro.render(tex, *_moved(frame, cam, **{wrt: x}), samples=samples)
        grads[samples], = torch.autograd.grad(out.color.sum(), x)
    if constant_color:
        assert torch.equal(grads[1], torch.zeros_like(grads[1]))
    eps = 0.02
    numeric = []
    for k in range(3):
        step = torch.zeros_like(start)
        step[0, k] = eps
        numeric.append((_truth_color_sum(tex, *_moved(frame, cam, **{wrt: start + step}))
                        - _truth_color_sum(tex, *_moved(frame, cam, **{wrt: start - step})))
                       / (2 * eps))
    numeric = torch.tensor(numeric, dtype=F64)
    analytic = grads[16][0]
    assert torch.equal(torch.sign(analytic), torch.sign(numeric))
    torch.testing.assert_close(analytic, numeric, rtol=0.3, atol=0.0)
    assert abs(float(analytic[2] / numeric[2]) - 1) < 0.05


@pytest.mark.parametrize("method", ["mesh", "raymarch"])
def test_occlusion_boundary_gradients_match_a_finite_difference_of_the_supersampled_truth(
        method):
    """The block on its floor (a bright top, a dark floor): its sides hide the floor behind
    them, so the summed colour changes with the camera through the occlusion boundaries as
    much as through the quad's silhouette.  samples=16 agrees with the box-filtered truth
    within 10 % (the y and z components; x is ~0 by the scene's symmetry), samples=1, which
    has only the interior's gradient, does not."""
    _, frame, cam = _block_scene()
    color = torch.full((1, 3, 8, 8), 0.2, dtype=F64)
    color[..., 2:6, 2:6] = 1.0
    tex = ro.ReliefTexture(color, _block(0.0))
    grads = {}
    for samples in (1, 16):
        t = cam.t.clone().requires_grad_(True)
        out = ro.render(tex, *_moved(frame, cam, t=t), method=method, samples=samples)
        grads[samples], = torch.autograd.grad(out.color.sum(), t)
    eps = 0.01
    numeric = []
    for k in (1, 2):
        step = torch.zeros_like(cam.t)
        step[0, k] = eps
        numeric.append((_truth_color_sum(tex, *_moved(frame, cam, t=cam.t + step))
                        - _truth_color_sum(tex, *_moved(frame, cam, t=cam.t - step)))
                       / (2 * eps))
    numeric = torch.tensor(numeric, dtype=F64)
    torch.testing.assert_close(grads[16][0, 1:], numeric, rtol=0.1, atol=0.0)
    assert not torch.allclose(grads[1][0, 1:], numeric, rtol=0.5, atol=0.0)


def test_coverage_gradient_is_the_silhouettes_alone():
    """alpha's gradient (samples=16) matches the truth's coverage sum; an occlusion boundary
    inside the relief moves colour between two surfaces but not coverage."""
    tex, frame, cam = _quad_scene(constant_color=False)
    t = cam.t.clone().requires_grad_(True)
    out = ro.render(tex, *_moved(frame, cam, t=t), samples=16)
    analytic, = torch.autograd.grad(out.alpha.sum(), t)
    eps = 0.02
    step = torch.tensor([[0.0, 0.0, eps]], dtype=F64)
    coverage = [float(supersampled(tex, *_moved(frame, cam, t=cam.t + s * step), n=16)[1].sum())
                for s in (1, -1)]
    numeric = (coverage[0] - coverage[1]) / (2 * eps)
    assert abs(float(analytic[0, 2]) / numeric - 1) < 0.05


def test_edge_terms_leave_the_colour_textures_gradient_alone():
    """The edge terms detach the colours they move: the gradient w.r.t. the colour texture is
    the plain resolve's (the mean of the sub-pixel renders' gradients)."""
    tex, frame, cam = _quad_scene(constant_color=False)
    weights = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(3), dtype=F64)
    grads = []
    for geometry_grad in (False, True):
        color = tex.color.clone().requires_grad_(True)
        t = cam.t.clone().requires_grad_(geometry_grad)
        out = ro.render(ro.ReliefTexture(color, tex.displacement), *_moved(frame, cam, t=t),
                        samples=4)
        grads.append(torch.autograd.grad((out.color * weights).sum(), color)[0])
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("method", ["two_pass", "splat", "raymarch"])
def test_every_method_gets_edge_gradients(method):
    tex, frame, cam = _quad_scene(constant_color=True)
    t = cam.t.clone().requires_grad_(True)
    out = ro.render(tex, *_moved(frame, cam, t=t), method=method, samples=4)
    grad, = torch.autograd.grad(out.color.sum(), t)
    with torch.no_grad():
        mesh = ro.render(tex, *_moved(frame, cam, t=t), samples=4)
    t_mesh = cam.t.clone().requires_grad_(True)
    mesh = ro.render(tex, *_moved(frame, cam, t=t_mesh), samples=4)
    grad_mesh, = torch.autograd.grad(mesh.color.sum(), t_mesh)
    torch.testing.assert_close(grad, grad_mesh, rtol=0.1, atol=0.5)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_edge_terms_on_a_batch_of_lit_views(dtype):
    """Two cameras, lambert shading, samples=4, either precision: finite gradients w.r.t. the
    displacement, the frame and the camera, and each view's gradient is its own render's."""
    tex, frame, cam = _quad_scene(constant_color=False)
    eyes = torch.tensor([[0.15, -0.2, -1.3], [-0.1, 0.1, -1.4]], dtype=F64)
    cams = ro.Camera.look_at(eyes, torch.zeros(2, 3, dtype=F64), torch.tensor([0.0, -1, 0],
                             dtype=F64), cam.K.expand(2, 3, 3), cam.size).to(dtype)
    light = ro.DirectionalLight(torch.tensor([0.2, -0.3, -1.0], dtype=dtype),
                                torch.ones(3, dtype=dtype))
    displacement = tex.displacement.to(dtype).requires_grad_(True)
    origin = frame.origin.to(dtype).requires_grad_(True)
    t = cams.t.clone().requires_grad_(True)
    frame_x = ro.ReliefFrame(origin, frame.u_axis.to(dtype), frame.v_axis.to(dtype),
                             frame.height.to(dtype))
    out = ro.render(ro.ReliefTexture(tex.color.to(dtype), displacement), frame_x,
                    ro.Camera(cams.K, cams.R, t, cams.size), shading="lambert", lights=light,
                    samples=4)
    grads = torch.autograd.grad(out.color.sum() + out.alpha.sum(), (displacement, origin, t))
    assert all(bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0 for g in grads)
    t_one = cams.t[1:].clone().requires_grad_(True)
    one = ro.render(ro.ReliefTexture(tex.color.to(dtype), tex.displacement.to(dtype)),
                    frame.to(dtype), ro.Camera(cams.K[1:], cams.R[1:], t_one, cams.size),
                    shading="lambert", lights=light, samples=4)
    grad_one, = torch.autograd.grad(one.color.sum() + one.alpha.sum(), t_one)
    tolerance = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(grads[2][1:], grad_one, rtol=tolerance, atol=tolerance)


def test_render_object_gets_edge_terms_too():
    """A relief box, samples=16: the forward value is the plain resolve's, and the coverage's
    gradient w.r.t. the camera's distance (t_z) is within 15 % of a finite difference of the
    16-sample coverage over a step of 0.03 (large enough to average its 1/16 steps);
    samples=1 gives coverage no gradient."""
    gen = torch.Generator().manual_seed(0)
    faces = [ro.ReliefTexture(torch.rand(1, 3, 8, 8, generator=gen, dtype=F64),
                              0.1 + 0.2 * torch.rand(1, 1, 8, 8, generator=gen, dtype=F64))
             for _ in range(6)]
    obj = ro.ReliefObject(torch.zeros(3, dtype=F64), torch.tensor([0.5, 0.4, 0.3], dtype=F64),
                          torch.eye(3, dtype=F64), faces)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 15.5], [0, 0, 1]], dtype=F64)
    cam = ro.Camera.look_at([1.6, -1.2, 2.2], [0.0, 0, 0], [0.0, -1, 0], K, (32, 32))

    def render(t, samples):
        return ro.render_object(obj, ro.Camera(cam.K, cam.R, t, cam.size), samples=samples)

    assert not render(cam.t.clone().requires_grad_(True), 1).alpha.requires_grad
    t = cam.t.clone().requires_grad_(True)
    out = render(t, 16)
    grad, = torch.autograd.grad(out.alpha.sum(), t)
    with torch.no_grad(), engines.forced("torch"):
        plain = render(cam.t, 16)
        assert torch.equal(out.color.detach(), plain.color)
        assert torch.equal(out.alpha.detach(), plain.alpha)
        step = torch.tensor([[0.0, 0.0, 0.03]], dtype=F64)
        numeric = float(render(cam.t + step, 16).alpha.sum()
                        - render(cam.t - step, 16).alpha.sum()) / 0.06
    assert abs(float(grad[0, 2]) / numeric - 1) < 0.15
