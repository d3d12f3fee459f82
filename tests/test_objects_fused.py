"""render_object's fused path (one compiled kernel call for all the faces, the numba composite
of reliefops.engines.object_cpu) against the per-group path it replaces, bit for bit.

The per-group path (one reliefops.render call per group of faces, the torch z-composite
zmin_stack) is what render_object ran before and still runs where the fused path does not
apply (lit shadings, gradients, other backends and margins); ``reference`` forces it by
turning the fused path off.  Every comparison is exact (colour, depth, mask, coords with NaN
where empty, face), over a matrix of views: all around at several distances, looking down
each face's axis, grazing a face's plane, from beyond a face's opposite plane (the faces
drawn in their own frame), batches of views and of objects, both ``face_select`` choices,
sub-pixel samples, float32 and float64, masked and empty faces, and the non-convex shapes of
tests/test_objects_nonconvex.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import reliefops.objects.rendering as rendering
from reliefops import engines
from reliefops.engines import mesh_cpu, object_cpu
from reliefops.objects import ReliefObject, chosen_faces, object_from_sdf, render_object
from reliefops.types import Camera, DirectionalLight, ReliefTexture
from tests import analytic as A
from tests.scenes import stack_objects
from tests.test_objects_nonconvex import views as nonconvex_views

pytestmark = pytest.mark.skipif(not object_cpu.AVAILABLE, reason="numba is not installed")

SUPER_R = A.rotation_matrix([1.0, 2.0, 0.5], 0.6)
VIEW = (48, 48)


def color_fn(points: torch.Tensor) -> torch.Tensor:
    p = points.double()
    return 0.5 + 0.4 * torch.stack([torch.sin(3 * p[:, 0] + 0.5), torch.cos(2.5 * p[:, 1]),
                                    torch.sin(2 * p[:, 2] + 1)], dim=-1)


@pytest.fixture(scope="module")
def superellipsoid():
    return object_from_sdf(A.superellipsoid_fn([0, 0, 0], [0.9, 0.6, 0.5], 4, SUPER_R),
                           [0, 0, 0], [0.92, 0.62, 0.52], SUPER_R, resolution=24,
                           color_fn=color_fn)


@pytest.fixture(scope="module")
def sphere():
    return object_from_sdf(A.sphere_sdf([0.1, 0.0, 0.0], 0.8), [0.1, 0.0, 0.0], [0.85] * 3,
                           resolution=20, color_fn=color_fn)


def reference(monkeypatch, *args, **kwargs):
    """render_object by the per-group path."""
    with monkeypatch.context() as patch:
        patch.setattr(rendering, "_fused_applies", lambda *a, **k: False)
        return render_object(*args, **kwargs)


def fused(monkeypatch, *args, **kwargs):
    """render_object, asserting that the fused path drew it."""
    calls = []
    real = rendering._render_fused

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    with monkeypatch.context() as patch:
        patch.setattr(rendering, "_render_fused", spy)
        out = render_object(*args, **kwargs)
    assert calls, "the fused path did not run"
    return out


def assert_identical(out, ref):
    for name in ("color", "depth", "mask", "face"):
        a, b = getattr(out, name), getattr(ref, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert torch.equal(a, b), f"{name}: {int((a != b).sum())} pixels differ"
    assert torch.equal(torch.isnan(out.coords), torch.isnan(ref.coords))
    assert torch.equal(torch.nan_to_num(out.coords), torch.nan_to_num(ref.coords))
    assert out.normal is None and ref.normal is None
    assert torch.equal(out.alpha, ref.alpha)


def cameras(eyes, target=(0.0, 0.0, 0.0), size=VIEW, focal=44.0, dtype=torch.float32):
    eyes = torch.tensor(eyes, dtype=dtype).reshape(-1, 3)
    K = torch.tensor([[focal, 0, (size[1] - 1) / 2], [0, focal, (size[0] - 1) / 2],
                      [0, 0, 1.0]], dtype=dtype)
    up = torch.tensor([0.2, 1.0, 0.1], dtype=dtype).expand(len(eyes), 3)
    # looking straight down the y axis, "up" must not be parallel to the view
    up = torch.where((eyes[:, :1].abs() + eyes[:, 2:].abs()) < 1e-3,
                     torch.tensor([1.0, 0.0, 0.0], dtype=dtype), up)
    return Camera.look_at(eyes, torch.tensor(target, dtype=dtype).expand(len(eyes), 3), up,
                          K, size)


def view_matrix(obj: ReliefObject) -> Camera:
    """All around (far and near), down each face's axis, grazing each face's plane and
    beyond the opposite plane of a face (a camera close above the box sees the bottom
    face's inner walls through it only when the object is concave; here it still draws
    whatever chosen_faces picks)."""
    half = obj.half_extents[0].tolist()
    eyes = []
    for distance in (2.0, 3.5):
        ring = A.ring_cameras([0, 0, 0], distance, VIEW, 44.0,
                              elevations=(-80.0, -30.0, 10.0, 55.0, 88.0), azimuths=3)
        eyes += ring.center.tolist()
    for axis in range(3):
        for sign in (1.0, -1.0):
            eye = [0.05, -0.03, 0.02]
            eye[axis] = sign * 3.0
            eyes.append(eye)
            # grazing: just outside the face's plane, far to the side
            graze = [2.5, 2.5, 2.5]
            graze[axis] = sign * (half[axis] + 1e-3)
            eyes.append(graze)
    return cameras(eyes)


@pytest.mark.parametrize("face_select", ["sampling", "nearest"])
@pytest.mark.parametrize("method", ["mesh", "splat"])
def test_matches_the_per_group_path_over_a_matrix_of_views(monkeypatch, superellipsoid,
                                                             face_select, method):
    cam = view_matrix(superellipsoid)
    out = fused(monkeypatch, superellipsoid, cam, method=method, face_select=face_select)
    assert_identical(out, reference(monkeypatch, superellipsoid, cam, method=method,
                                    face_select=face_select))
    assert out.mask.any(dim=(1, 2, 3)).all()  # every view sees the object


def test_batch_of_views_equals_single_views(monkeypatch, superellipsoid):
    """The composite keeps every camera's items apart: a batch gives each view's own
    result."""
    cam = view_matrix(superellipsoid)
    batch = fused(monkeypatch, superellipsoid, cam)
    full = cam.expand(cam.batch)
    for i in (0, 7, cam.batch - 1):
        one = fused(monkeypatch, superellipsoid,
                    Camera(full.K[i:i + 1], full.R[i:i + 1], full.t[i:i + 1], cam.size))
        for name in ("color", "depth", "mask", "face"):
            assert torch.equal(getattr(batch, name)[i:i + 1], getattr(one, name))


@pytest.mark.parametrize("samples", [4])
def test_subpixel_samples(monkeypatch, sphere, samples):
    cam = cameras([[2.0, 1.2, 2.4], [-2.2, -1.0, 1.9]])
    out = fused(monkeypatch, sphere, cam, samples=samples)
    assert_identical(out, reference(monkeypatch, sphere, cam, samples=samples))
    assert out.coverage is not None


def test_float64(monkeypatch, sphere):
    obj = sphere.to(torch.float64)
    cam = cameras([[2.0, 1.2, 2.4], [0.1, -3.0, 0.2], [-2.9, 0.4, -0.8]], dtype=torch.float64)
    out = fused(monkeypatch, obj, cam)
    assert out.color.dtype == torch.float64 and out.depth.dtype == torch.float64
    assert_identical(out, reference(monkeypatch, obj, cam))


def test_batched_objects(monkeypatch, sphere, superellipsoid):
    """Two objects, one per camera (every item reads its own object's faces and box)."""
    a, b = sphere, object_from_sdf(A.sphere_sdf([0, 0, 0], 0.6), [0, 0, 0], [0.7, 0.65, 0.75],
                                   resolution=20, color_fn=color_fn)
    both = stack_objects([a, b])
    cam = cameras([[2.0, 1.2, 2.4], [-1.5, -2.0, 1.0]])
    assert_identical(fused(monkeypatch, both, cam), reference(monkeypatch, both, cam))


def test_batched_boxes_sharing_one_set_of_faces(monkeypatch, sphere):
    """Two boxes (centre, extents, rotation of batch 2) with the same faces (batch 1): each
    camera's items read its own box's frames and the shared faces."""
    rotation = torch.stack([torch.eye(3), A.rotation_matrix([0.0, 1.0, 0.3], 0.4).float()])
    boxes = ReliefObject(torch.tensor([[0.1, 0.0, 0.0], [0.5, -0.2, 0.1]]),
                         torch.tensor([[0.85] * 3, [0.8, 0.9, 0.85]]), rotation, sphere.faces)
    cam = cameras([[2.0, 1.2, 2.4], [-1.5, -2.0, 1.0]])
    out = fused(monkeypatch, boxes, cam)
    assert_identical(out, reference(monkeypatch, boxes, cam))
    one = fused(monkeypatch, ReliefObject(boxes.center[1:], boxes.half_extents[1:],
                                          boxes.rotation[1:], sphere.faces),
                Camera(cam.K[1:] if cam.K.shape[0] > 1 else cam.K, cam.R[1:], cam.t[1:],
                       cam.size))
    assert torch.equal(out.color[1:], one.color) and torch.equal(out.face[1:], one.face)


def test_masked_and_empty_faces(monkeypatch):
    """Flat faces with holes cut in their masks, one face empty, no vertex offsets."""
    gen = torch.Generator().manual_seed(3)
    faces = []
    for k in range(6):
        disp = 0.1 + 0.3 * torch.rand(1, 1, 16, 16, generator=gen)
        mask = torch.rand(1, 1, 16, 16, generator=gen) > 0.2
        if k == 2:
            mask = torch.zeros_like(mask)
        faces.append(ReliefTexture(torch.rand(1, 3, 16, 16, generator=gen), disp, None, mask))
    obj = ReliefObject(torch.tensor([0.1, 0.0, -0.1]), torch.tensor([0.6, 0.5, 0.7]),
                       torch.eye(3), faces)
    cam = cameras([[2.0, 1.6, 2.4], [0.1, 3.0, 0.2], [-2.2, -1.0, -1.9]])
    for face_select in ("sampling", "nearest"):
        out = fused(monkeypatch, obj, cam, face_select=face_select)
        assert_identical(out, reference(monkeypatch, obj, cam, face_select=face_select))
        assert not torch.isnan(out.color).any()


@pytest.mark.parametrize("lead", [0.0, 2.0])
def test_estimated_and_exact_quality_choose_alike(monkeypatch, superellipsoid, lead):
    """The candidates' quality is estimated and fetched exactly only where two come within
    ``_CLEAR_LEAD``: with no lead every pixel but exact ties is settled by the estimate,
    with a lead above any quality difference every pixel takes the exact fetch; both pick
    what the torch composite picks on these views (the estimate's rounding is far below
    their gaps)."""
    monkeypatch.setattr(rendering, "_CLEAR_LEAD", lead)
    cam = view_matrix(superellipsoid)
    assert_identical(fused(monkeypatch, superellipsoid, cam),
                     reference(monkeypatch, superellipsoid, cam))


@pytest.mark.parametrize("name", sorted(A.nonconvex_shapes()))
def test_nonconvex_shapes(monkeypatch, name):
    """The shapes whose faces are drawn from beyond their opposite plane too (the torus's
    bottom face seen through the hole from above: the faces in their own frame, front faces
    culled, in the same kernel call as the others)."""
    shape = A.nonconvex_shapes()[name]
    obj = object_from_sdf(shape["sdf"], resolution=24, color_fn=color_fn, **shape["box"])
    cam = nonconvex_views(shape["target"])
    assert_identical(fused(monkeypatch, obj, cam), reference(monkeypatch, obj, cam))


def test_scratch_views_reused_across_sizes_and_batches(monkeypatch, sphere):
    """The kernel's item views are scratch kept between calls: a smaller call after a larger
    one (stale pixels outside each item's box) and a different view size give the per-group
    path's result."""
    big = cameras([[2.0, 1.2, 2.4], [-2.2, -1.0, 1.9], [0.3, 2.8, -1.0]], size=(40, 56))
    small = cameras([[-2.4, 0.9, -2.0]], size=(40, 56))
    other = cameras([[1.0, -2.6, 1.5]], size=(33, 29))
    for cam in (big, small, other, small):
        assert_identical(fused(monkeypatch, sphere, cam), reference(monkeypatch, sphere, cam))


def test_falls_back_where_the_fused_path_does_not_apply(monkeypatch, sphere):
    """Lit shading, a margin, the OpenCV fetch, a gradient and the torch engines run the
    per-group path (the fused one reproduces only the compiled flat-colour render)."""
    cam = cameras([[2.0, 1.2, 2.4]])
    ran = []
    monkeypatch.setattr(rendering, "_render_fused", lambda *a, **k: ran.append(1))
    sun = DirectionalLight(torch.tensor([0.3, 0.8, 0.5]), torch.ones(3))
    render_object(sphere, cam, shading="lambert", lights=sun)
    render_object(sphere, cam, margin=0)
    render_object(sphere, cam, backend="opencv")
    render_object(sphere, cam, method="raymarch")
    with engines.forced("torch"):
        render_object(sphere, cam)
    grad_cam = Camera(cam.K, cam.R, cam.t.clone().requires_grad_(True), cam.size)
    render_object(sphere, grad_cam)
    assert not ran


def test_the_torch_colour_fetch_forced_runs_the_per_group_path(monkeypatch, sphere):
    """The composite fetches colour as the kernels do; with the torch fetch forced
    (engines.forced("torch", stages=("color_batch",))) the per-group path runs, its render
    fetching by grid_sample: the same image to rounding, and the same geometry to the bit."""
    cam = cameras([[2.0, 1.2, 2.4], [-1.5, 2.5, 1.0]])
    out = fused(monkeypatch, sphere, cam)
    ran = []
    with monkeypatch.context() as patch:
        patch.setattr(rendering, "_render_fused", lambda *a, **k: ran.append(1))
        with engines.forced("torch", stages=("color_batch",)):
            forced = render_object(sphere, cam)
    assert not ran
    for name in ("depth", "mask", "face"):
        assert torch.equal(getattr(out, name), getattr(forced, name)), name
    assert out.mask.sum() > 500
    torch.testing.assert_close(out.color, forced.color, atol=1e-6, rtol=0)


def test_user_threads_rendering_one_object_share_its_kept_items(monkeypatch, sphere):
    """Threads of the user's rendering one object from views that draw different sets of
    faces (the object keeps the items' textures of its last sets, _item_textures, with
    fewer slots than sets here) each get the single-threaded render."""
    import concurrent.futures

    monkeypatch.setattr(rendering, "_ITEM_SETS_KEPT", 2)
    eyes = [[2.0, 1.2, 2.4], [-1.5, 2.5, 1.0], [0.3, -2.6, -1.2], [-2.2, -0.4, 2.0],
            [1.1, 0.2, -2.7], [2.6, -1.0, -0.5]]
    views = [cameras([eye]) for eye in eyes]
    expected = [render_object(sphere, cam) for cam in views]
    assert len({tuple(chosen_faces(sphere, cam)[0].tolist()) for cam in views}) > 2
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda cam: render_object(sphere, cam), views * 4))
    for out, ref in zip(got, expected * 4, strict=True):
        assert_identical(out, ref)


def test_chosen_faces_kernel_matches_the_torch_products(monkeypatch, superellipsoid):
    """The compiled face choice (float64, early exit) picks what the torch products over
    every texel pick, for the views of the matrix and a ring of close views."""
    for cam in (view_matrix(superellipsoid),
                A.ring_cameras([0, 0, 0], 1.4, VIEW, 44.0,
                               elevations=tuple(np.linspace(-85.0, 85.0, 9)), azimuths=8)):
        compiled = chosen_faces(superellipsoid, cam)
        with monkeypatch.context() as patch:
            patch.setattr(object_cpu, "AVAILABLE", False)
            products = chosen_faces(superellipsoid, cam)
        assert torch.equal(compiled, products)


def test_mesh_kernel_box_holds_every_drawn_pixel():
    """With ``touched``, the mesh kernel finishes each view inside the box of its usable
    vertices only: the same values there as the whole-view run, which draws nothing
    outside it."""
    gen = np.random.default_rng(5)
    height, width = 12, 10
    disp = gen.uniform(0.0, 0.4, (3, height, width)).astype(np.float32)
    valid = gen.uniform(size=(3, height, width)) > 0.15
    valid[2] = False  # nothing to draw
    coeffs = np.zeros((3, 4, 3))
    coeffs[:, 0] = [[30.0, 20.0, 2.0], [5.0, 9.0, 1.5], [30.0, 20.0, 2.0]]
    coeffs[:, 1] = [1.0, 0.1, 0.01]
    coeffs[:, 2] = [0.05, 1.2, 0.02]
    coeffs[:, 3] = [0.5, -0.3, 0.4]
    front = np.array([-1.0, -1.0, -1.0])
    size = (40, 44)
    whole = mesh_cpu.render_mesh(disp, valid, coeffs, front, size, 1e-6, np.float32)
    boxes = np.zeros((3, 4), dtype=np.int64)
    boxed = mesh_cpu.render_mesh(disp, valid, coeffs, front, size, 1e-6, np.float32,
                                 touched=boxes)
    out, grid, mask = whole
    assert mask[:2].any() and not mask[2].any()
    for b in range(3):
        r0, r1, c0, c1 = boxes[b]
        inside = np.zeros(size, dtype=bool)
        inside[r0:r1, c0:c1] = True
        assert not mask[b, 0][~inside].any()
        np.testing.assert_array_equal(out[b][:, r0:r1, c0:c1], boxed[0][b][:, r0:r1, c0:c1])
        np.testing.assert_array_equal(grid[b][r0:r1, c0:c1], boxed[1][b][r0:r1, c0:c1])
        np.testing.assert_array_equal(mask[b][:, r0:r1, c0:c1], boxed[2][b][:, r0:r1, c0:c1])
    assert tuple(boxes[2]) == (0, 0, 0, 0)
    assert boxes[0, 1] > boxes[0, 0] and boxes[1, 3] > boxes[1, 2]
