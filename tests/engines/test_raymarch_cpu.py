"""The compiled ray-march's fast path (:mod:`reliefops.engines.raymarch_cpu`) against its own
plain march, sample by sample.

The fast path jumps over the samples of stretches it proves free of crossings (a min/max
pyramid of the height field, a quadratic per cell) and decides the bisection steps from the
cell's quadratic.  Its contract is the plain march's result bit for bit: the same first
crossing, the same refined point.  The plain march is the reference's sample order (tested
against the torch reference in tests/test_engine_matrix.py), so equality here carries the
reference's semantics to the fast path on every input drawn: any ray (inside, outside or
across the quad, axis-aligned, vertical, horizontal, from below), any height field (flat,
steep, out of [0, 1], one texel wide), masks, both sides, any sample density.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from reliefops.engines import raymarch_cpu
from reliefops.engines._numba import AVAILABLE

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")

_SETTINGS = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                           HealthCheck.data_too_large])


def _march_args(scene, refinements=24):
    disp, valid, eye, delta, t_enter, t_exit, steps, sign = scene
    live = t_exit > t_enter
    fractions = np.linspace(0.0, 1.0, steps + 1)
    return (disp, valid, eye, delta, t_enter, t_exit, live, fractions, sign, refinements,
            np.float64)


def _march_both(*scene, threads=1):
    args = _march_args(scene)
    plain = raymarch_cpu.march(*args, skipping=False)
    fast = raymarch_cpu.march(*args, threads=threads)
    return plain, fast


def _assert_same_hits(plain, fast, scene, refinements=24):
    """The same rays hit, at the same crossing: the fast path's exact root lies within the
    plain march's last bisection interval on the viewer's side of its point
    (``(t_exit - t_enter) / steps 2^-refinements`` along the ray)."""
    t_enter, t_exit, steps, delta = scene[4], scene[5], scene[6], scene[3]
    coords_p, depth_p, disp_p, mask_p = plain
    coords_f, depth_f, disp_f, mask_f = fast
    assert np.array_equal(mask_p, mask_f), np.argwhere(mask_p != mask_f)[:5]
    hit = mask_p
    assert np.array_equal(np.isinf(depth_p), ~hit) and np.array_equal(np.isinf(depth_f), ~hit)
    # compared where both hit (elsewhere depth is inf in both, checked above)
    depth_p, depth_f = np.where(hit, depth_p, 0.0), np.where(hit, depth_f, 0.0)
    rounding = 1e-12 * (1 + np.abs(depth_p))
    allowed_t = 1.01 * (t_exit - t_enter) / steps * 2.0 ** -refinements + rounding
    behind = depth_p - depth_f  # the bisection's point lies past the root
    assert np.all(behind[hit] >= -rounding[hit]), behind[hit].min()
    assert np.all(behind[hit] <= allowed_t[hit]), (behind - allowed_t)[hit].max()
    texels_per_t = np.abs(delta[:, :2]).max(axis=1)
    allowed_uv = allowed_t * texels_per_t + 1e-12 * (1 + np.abs(coords_p).max(axis=1))
    assert np.all(np.abs(coords_p - coords_f).max(axis=1)[hit] <= allowed_uv[hit])
    assert not disp_p[~hit].any() and not disp_f[~hit].any()


@st.composite
def _scene(draw):
    height = draw(st.integers(1, 12))
    width = draw(st.integers(1, 12))
    batch = draw(st.integers(1, 2))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["random", "flat", "steps", "wide-range", "quantised"]))
    if kind == "random":
        disp = rng.random((batch, height, width))
    elif kind == "flat":
        disp = np.full((batch, height, width), draw(st.sampled_from([0.0, 0.5, 1.0])))
    elif kind == "steps":
        disp = (rng.random((batch, height, width)) > 0.5).astype(np.float64)
    elif kind == "wide-range":
        disp = rng.random((batch, height, width)) * 5.0 - 2.0
    else:  # ties everywhere: samples land exactly on the surface of flat cells
        disp = np.round(rng.random((batch, height, width)) * 4.0) / 4.0
    valid = None
    if draw(st.booleans()):
        valid = rng.random((batch, height, width)) > 0.3
    n_rays = draw(st.integers(1, 40))
    # eyes anywhere around (and inside) the box; directions random, with exact zeros drawn
    eye = np.stack([rng.uniform(-4, width + 4, batch), rng.uniform(-4, height + 4, batch),
                    rng.uniform(-1.5, 2.5, batch)], axis=1)
    delta = rng.normal(size=(batch, 3, n_rays)) * np.array([width, height, 1.0])[None, :, None]
    zero_axes = draw(st.sampled_from(["none", "u", "v", "uv", "d"]))
    for axis, name in ((0, "u"), (1, "v"), (2, "d")):
        if name in zero_axes:
            delta[:, axis] = 0.0
    t_enter = rng.uniform(-0.5, 1.0, (batch, n_rays))
    t_exit = t_enter + rng.uniform(-0.2, 3.0, (batch, n_rays))
    steps = draw(st.sampled_from([8, 13, 64, 257]))
    sign = draw(st.sampled_from([1.0, -1.0]))
    return disp, valid, eye, delta, t_enter, t_exit, steps, sign


@_SETTINGS
@given(_scene())
def test_fast_march_finds_the_plain_marchs_crossings(scene):
    _assert_same_hits(*_march_both(*scene), scene)


def _grazing_scene(size, sign, seed=0):
    """Rays from a camera over a relief at the benchmark's scale: dense samples, most of
    every ray skipped; the rays pass just over ridges (grazing) and through the slab."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
    disp = 0.5 + 0.3 * np.sin(u / 5.0) * np.cos(v / 7.0) + 0.05 * rng.random((size, size))
    disp = disp[None]
    n_rays = 400
    eye = np.array([[size * 0.3, size * 0.4, 3.0 if sign > 0 else -2.0]])
    target = np.stack([rng.uniform(0, size, n_rays), rng.uniform(0, size, n_rays),
                       np.full(n_rays, 0.5)])
    delta = (target - eye[0][:, None])[None] / 2.0
    # the segment inside the slab: d from 1 to 0 (front) or 0 to 1 (back)
    dz = delta[0, 2]
    t_top = (1.0 + 1e-4 - eye[0, 2]) / dz
    t_bottom = (-1e-4 - eye[0, 2]) / dz
    t_enter, t_exit = np.minimum(t_top, t_bottom)[None], np.maximum(t_top, t_bottom)[None]
    return disp, None, eye, delta, t_enter, t_exit, 512, sign


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("threads", [1, 3])
def test_fast_march_finds_the_plain_marchs_crossings_at_scale(sign, threads):
    scene = _grazing_scene(64, sign)
    plain, fast = _march_both(*scene, threads=threads)
    assert plain[3].sum() > 100
    _assert_same_hits(plain, fast, scene)
    # any thread count gives the one-thread result bit for bit
    single = raymarch_cpu.march(*_march_args(scene), threads=1)
    for a, b in zip(fast, single, strict=True):
        assert np.array_equal(a, b)


def test_flat_relief_seen_head_on_skips_to_the_surface():
    """A vertical ray onto a flat relief: every sample but the crossing's pair is proven and
    skipped (dx = dy = 0: the walk never leaves its column of blocks); the crossing is the
    flat cell's exact root, d = 2 - t = 0.25."""
    scene = (np.full((1, 16, 16), 0.25), None, np.array([[7.3, 8.6, 2.0]]),
             np.array([[[0.0], [0.0], [-1.0]]]), np.array([[1.0 - 1e-4]]),
             np.array([[2.0 + 1e-4]]), 4096, 1.0)
    plain, fast = _march_both(*scene)
    _assert_same_hits(plain, fast, scene)
    assert fast[3][0, 0] and fast[1][0, 0] == 1.75


@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from([np.float32, np.float64]),
       st.sampled_from(["none", "u", "v", "d", "tiny"]))
def test_compiled_box_clip_equals_the_torch_clip(seed, dtype, degenerate):
    """The compiled clip of the rays to the relief's box is the torch reference's bit for bit
    in both dtypes: rays parallel to a face (|delta| <= 1e-12), eyes inside and outside."""
    import torch

    from reliefops.ops.raymarch import _SLAB_EPS, clip_to_box

    rng = np.random.default_rng(seed)
    batch, n_rays, size = 2, 64, (int(rng.integers(1, 40)), int(rng.integers(1, 40)))
    eye = np.stack([rng.uniform(-10, 50, batch), rng.uniform(-10, 50, batch),
                    rng.uniform(-2, 3, batch)], axis=1).astype(dtype)
    delta = rng.normal(size=(batch, 3, n_rays)).astype(dtype) * 20
    if degenerate == "tiny":
        delta[:, 2, ::3] = 1e-13
    elif degenerate != "none":
        delta[:, "uvd".index(degenerate), ::2] = 0.0
    in_front = np.array([True, bool(rng.integers(0, 2))])
    expected = clip_to_box(torch.from_numpy(eye), torch.from_numpy(delta), size,
                           torch.from_numpy(in_front))
    got = raymarch_cpu.clip_to_box(eye, delta, size, _SLAB_EPS, in_front)
    for a, b in zip(expected, got, strict=True):
        assert a.numpy().dtype == b.dtype
        assert np.array_equal(a.numpy(), b)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_compiled_pixel_rays_equal_the_reference_rays_to_a_few_ulps(dtype):
    """The compiled engine forms the pixel rays from one matrix; the reference by two
    einsums: the same directions to a few ulps of their largest component, batched over
    different cameras."""
    import torch

    import reliefops as ro
    from reliefops.ops.raymarch import march_setup
    from tests.relations import relation_world, to_dtype

    world = to_dtype(relation_world(side="front", size=(14, 18)), getattr(torch, dtype))
    reference = march_setup(world.tex, world.frame, world.cam, "front", 2.0)["delta"].numpy()
    rays = march_setup(world.tex, world.frame, world.cam, "front", 2.0,
                       for_kernel=True)
    got = raymarch_cpu.pixel_deltas(rays["ray_matrix"].numpy(), world.cam.size,
                                    reference.dtype)
    assert got.dtype == reference.dtype and got.shape == reference.shape
    assert reference.shape[0] > 1 and isinstance(world.cam, ro.Camera)
    ulp = np.spacing(np.abs(reference).max(axis=2, keepdims=True))
    assert np.all(np.abs(got - reference) <= 8 * ulp)


def test_march_returns_the_fetch_only_when_asked():
    """``march`` hands back four arrays, five with ``color``; its coordinates where nothing
    is hit are ``empty_coords`` (0, the reference's, or NaN, the public convention)."""
    disp = np.zeros((1, 4, 4))
    eye = np.array([[2.0, 2.0, 3.0]])
    delta = np.array([[[0.0, 5.0], [0.0, 0.0], [-1.0, 0.0]]])  # down onto the quad; away
    t_enter, t_exit, live = raymarch_cpu.clip_to_box(eye, delta, (4, 4), 1e-4,
                                                     np.array([True]))
    fractions = np.linspace(0.0, 1.0, 17)
    args = (disp, None, eye, delta, t_enter, t_exit, live, fractions, 1.0, 24, np.float64)
    plain = raymarch_cpu.march(*args)
    assert len(plain) == 4 and plain[0][0, 0, 1] == 0.0
    color = np.arange(48.0).reshape(1, 3, 4, 4)
    coords, depth, _, mask, fetched = raymarch_cpu.march(*args, color=color,
                                                         empty_coords=np.nan)
    assert mask[0].tolist() == [True, False]
    assert np.isnan(coords[0, :, 1]).all() and np.isinf(depth[0, 1])
    # the hit at texel (2, 2): the four texels around it, equally
    np.testing.assert_allclose(fetched[0, :, 0], color[0, :, 1:3, 1:3].mean(axis=(1, 2)))
    assert (fetched[0, :, 1] == 0).all()


def test_one_texture_for_a_batch_of_rays_is_each_view_alone():
    """A height field of batch 1 for a batch of rays: one pyramid, shared, and each view's
    result the one it gets alone; a batch that is neither 1 nor the rays' is refused."""
    rng = np.random.default_rng(5)
    disp = rng.random((1, 6, 7))
    eye = np.array([[1.0, 2.0, 3.0], [6.0, 1.0, 2.5], [3.5, 3.0, 4.0]])
    delta = rng.normal(size=(3, 3, 40))
    delta[:, 2] = -np.abs(delta[:, 2]) - 0.2  # towards the base plane
    t_enter, t_exit, live = raymarch_cpu.clip_to_box(eye, delta, (6, 7), 1e-4,
                                                     np.array([True, True, True]))
    fractions = np.linspace(0.0, 1.0, 29)
    shared = raymarch_cpu.march(disp, None, eye, delta, t_enter, t_exit, live, fractions,
                                1.0, 24, np.float64)
    assert shared[3].any()
    for b in range(3):
        alone = raymarch_cpu.march(disp, None, eye[b:b + 1], delta[b:b + 1], t_enter[b:b + 1],
                                   t_exit[b:b + 1], live[b:b + 1], fractions, 1.0, 24,
                                   np.float64)
        for got, want in zip(shared, alone, strict=True):
            np.testing.assert_array_equal(got[b:b + 1], want)
    with pytest.raises(ValueError, match=r"raymarch_cpu.march: `disp` and `valid` must have "
                                         r"batch 1 or 3.*but got 2 and no mask"):
        raymarch_cpu.march(np.concatenate([disp, disp]), None, eye, delta, t_enter, t_exit,
                           live, fractions, 1.0, 24, np.float64)


# --- the block entries: where each pixel's ray may first come near the surface -------------


def _pixel_scene(rng, size, view, sign, inside=False, dtype=np.float64):
    """A random height field and a pinhole view of it: the eye above (below, for ``sign``
    -1) the quad, or inside the relief volume, rays through ``view`` pixel centres (their
    directions rounded to ``dtype``, as a float32 render's are), clipped to the box as the
    render clips them."""
    height, width = size
    disp = rng.random((1, height, width))
    if rng.random() < 0.5:  # a plateau with sharp walls
        disp[:, height // 3:, width // 4:width // 2] = 0.9
    if inside:
        eye = np.array([[width * 0.4, height * 0.5, 0.3]])
    else:
        eye = np.array([[rng.uniform(-0.5, 1.5) * width, rng.uniform(-0.5, 1.5) * height,
                         sign * rng.uniform(1.5, 4.0) + (1.0 if sign < 0 else 0.0)]])
    target = np.array([rng.uniform(0.2, 0.8) * width, rng.uniform(0.2, 0.8) * height, 0.5])
    forward = target - eye[0]
    forward /= np.linalg.norm(forward)
    side = np.cross(forward, [0.0, 1.0, 0.3])
    side /= np.linalg.norm(side)
    up = np.cross(forward, side)
    h, w = view
    focal = rng.uniform(0.6, 1.6) * w
    # delta = M (x, y, 1): camera depth along forward
    matrix = np.stack([side / focal, up / focal,
                       forward - (side * (w - 1) / 2 + up * (h - 1) / 2) / focal], axis=1)
    matrix = matrix[None] * np.array([1.0, 1.0, 4.0])[None, :, None]  # d in units of 1/4
    delta = raymarch_cpu.pixel_deltas(matrix, view, dtype).astype(np.float64)
    t_enter, t_exit, live = raymarch_cpu.clip_to_box(eye, delta, size, 1e-4,
                                                     np.array([True]))
    return disp, eye, delta, t_enter, t_exit, live, matrix


def _entries(disp, eye, delta, t_exit, live, matrix, size, view, bands=1):
    """:func:`raymarch_cpu._block_entries` of the whole view, in ``bands`` bands of rows."""
    low, high, level_nx, level_ny, offset = raymarch_cpu._pyramid(disp)
    n_rays = delta.shape[2]
    t_start = np.full(delta.shape[0:1] + delta.shape[2:], np.nan)
    scratch = np.empty((3, n_rays)), np.empty(n_rays)
    rows = np.linspace(0, view[0], bands + 1).astype(np.int64)
    for k in range(bands):
        raymarch_cpu._block_entries(low, high, level_nx, level_ny, offset,
                                    raymarch_cpu._ENTRY_LEVEL, eye, delta, t_exit, live,
                                    np.linalg.inv(matrix), size[1], size[0], view[1],
                                    int(rows[k]), int(rows[k + 1]), *scratch, t_start)
    return t_start


@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from([1.0, -1.0]),
       st.sampled_from([(9, 13), (24, 17), (40, 40), (1, 6)]), st.booleans(),
       st.sampled_from([np.float64, np.float32]), st.sampled_from([1, 2, 3]),
       st.booleans(), st.sampled_from([0.0, np.nan]))
def test_march_view_forms_and_clips_the_rays_as_pixel_deltas_and_clip_to_box(
        seed, sign, size, masked, ray_dtype, threads, colored, empty_coords):
    """march_view (the rays formed, clipped and the outputs written empty by the march's own
    bands) gives march on pixel_deltas' rays and clip_to_box's segments, bit for bit, for
    every output and the colour's fetch: both dtypes, masks, threads, both sides, a field
    one texel high (no pyramid, no entries), a camera that sees the other side."""
    rng = np.random.default_rng(seed)
    view = (int(rng.integers(1, 30)), int(rng.integers(1, 30)))
    disp, eye, _, _, _, _, matrix = _pixel_scene(rng, size, view, sign)
    eye = eye.astype(ray_dtype)
    in_front = np.array([rng.random() < 0.9])
    valid = rng.random(disp.shape) > 0.2 if masked else None
    color = rng.random((1, 3, *size)).astype(ray_dtype) if colored else None
    fractions = np.linspace(0.0, 1.0, 2 * max(size) + 1)
    delta = raymarch_cpu.pixel_deltas(matrix, view, ray_dtype)
    t_enter, t_exit, live = raymarch_cpu.clip_to_box(eye, delta, size, 1e-4, in_front)
    options = {"threads": threads, "color": color, "empty_coords": empty_coords}
    want = raymarch_cpu.march(disp, valid, eye, delta, t_enter, t_exit, live, fractions, sign,
                              24, ray_dtype, ray_matrix=matrix, view_width=view[1], **options)
    got = raymarch_cpu.march_view(disp, valid, eye, matrix, in_front, view, 1e-4, fractions,
                                  sign, 24, ray_dtype, **options)
    assert len(got) == len(want) == (5 if colored else 4)
    for a, b in zip(got, want, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b, equal_nan=True)


def _bilinear(disp, u, v):
    height, width = disp.shape
    x = np.clip(u - 0.5, 0.0, width - 1.0)
    y = np.clip(v - 0.5, 0.0, height - 1.0)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    wx, wy = x - x0, y - y0
    top = disp[y0, x0] * (1 - wx) + disp[y0, x1] * wx
    bottom = disp[y1, x0] * (1 - wx) + disp[y1, x1] * wx
    return top * (1 - wy) + bottom * wy


@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from([1.0, -1.0]),
       st.sampled_from([(9, 13), (24, 17), (40, 40)]), st.booleans(),
       st.sampled_from([np.float64, np.float32]))
def test_block_entries_start_the_walk_where_the_march_finds_the_same_crossings(
        seed, sign, size, masked, ray_dtype):
    """With the block entries (``ray_matrix`` given) the fast march gives what it gives
    without them, bit for bit, and both what the plain march finds; before its entry each
    ray that starts on the viewer's side stays there (the gap sampled densely), float32
    rays (the pixels' exact rays rounded, the boxes projected from the exact ones)
    included."""
    rng = np.random.default_rng(seed)
    view = (int(rng.integers(6, 30)), int(rng.integers(6, 30)))
    disp, eye, delta, t_enter, t_exit, live, matrix = _pixel_scene(rng, size, view, sign,
                                                                   dtype=ray_dtype)
    valid = rng.random(disp.shape) > 0.2 if masked else None
    steps = int(rng.choice([16, 64, 2 * max(size)]))
    fractions = np.linspace(0.0, 1.0, steps + 1)
    args = (disp, valid, eye, delta, t_enter, t_exit, live, fractions, sign, 24, np.float64)
    without = raymarch_cpu.march(*args)
    with_entries = raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view[1])
    for a, b in zip(without, with_entries, strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    plain = raymarch_cpu.march(*args, skipping=False)
    scene = (disp, valid, eye, delta, t_enter, t_exit, steps, sign)
    _assert_same_hits(plain, with_entries, scene)
    # the entries themselves
    low, high, level_nx, level_ny, offset = raymarch_cpu._pyramid(disp)
    if level_nx.shape[0] <= raymarch_cpu._ENTRY_LEVEL:
        return
    t_start = _entries(disp, eye, delta, t_exit, live, matrix, size, view)
    # bands of rows (as threads run them) give the whole view's entries
    assert np.array_equal(_entries(disp, eye, delta, t_exit, live, matrix, size, view, 3),
                          t_start, equal_nan=True)
    threaded = raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view[1], threads=3)
    for a, b in zip(with_entries, threaded, strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    for n in np.flatnonzero(live[0]):
        t0, t1 = t_enter[0, n], min(t_start[0, n], t_exit[0, n])
        if not t1 > t0:
            continue
        t = np.linspace(t0, t1, 200)
        point = eye[0][:, None] + delta[0][:, n, None] * t
        gap = sign * (point[2] - _bilinear(disp[0], point[0], point[1]))
        if gap[0] > 0:
            assert np.all(gap > 0), (n, gap.min())


def test_block_entries_are_not_used_with_the_camera_inside_the_relief():
    rng = np.random.default_rng(3)
    size, view = (20, 20), (12, 16)
    disp, eye, delta, t_enter, t_exit, live, matrix = _pixel_scene(rng, size, view, 1.0,
                                                                   inside=True)
    t_start = _entries(disp, eye, delta, t_exit, live, matrix, size, view)
    assert np.all(t_start == -np.inf)
    fractions = np.linspace(0.0, 1.0, 41)
    args = (disp, None, eye, delta, t_enter, t_exit, live, fractions, 1.0, 24, np.float64)
    for a, b in zip(raymarch_cpu.march(*args),
                    raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view[1]),
                    strict=True):
        assert np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("view_width", [0, 7])
def test_block_entries_refuse_a_width_that_is_not_the_views(view_width):
    rng = np.random.default_rng(5)
    size, view = (20, 20), (12, 16)
    disp, eye, delta, t_enter, t_exit, live, matrix = _pixel_scene(rng, size, view, 1.0)
    args = (disp, None, eye, delta, t_enter, t_exit, live, np.linspace(0.0, 1.0, 41), 1.0,
            24, np.float64)
    with pytest.raises(ValueError, match="raymarch_cpu.march: with `ray_matrix`.*"
                                         f"but got view_width={view_width}"):
        raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view_width)


def _first_cells(disp, eye, delta, t_enter, t_exit, live, t_start, fractions, sign, cells):
    """:func:`raymarch_cpu._entry_cells` over every ray, chunk by chunk as the march runs it:
    ``(t, near)`` per ray."""
    chunk = raymarch_cpu._ENTRY_CHUNK
    n_rays = delta.shape[2]
    proven_t, proven_near = np.empty(n_rays), np.zeros(n_rays, dtype=bool)
    scratch = (np.empty(chunk, dtype=np.int64), np.empty((7, chunk)),
               np.empty((4, chunk), dtype=np.uint64), np.empty((4, chunk)),
               np.empty((4, chunk)), np.empty(chunk, dtype=bool))
    for begin in range(0, n_rays, chunk):
        end = min(begin + chunk, n_rays)
        out_t, out_near = np.empty(chunk), np.empty(chunk, dtype=bool)
        raymarch_cpu._entry_cells(disp, 0, eye[0, 0] - 0.5, eye[0, 1] - 0.5, eye[0, 2], sign,
                                  delta, t_enter, t_exit, live, t_start, 0, fractions[0],
                                  fractions[-1], begin, end, cells, *scratch, out_t,
                                  out_near)
        proven_t[begin:end], proven_near[begin:end] = out_t[:end - begin], out_near[:end - begin]
    return proven_t, proven_near


@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from([1.0, -1.0]),
       st.sampled_from([(9, 13), (24, 17), (40, 40)]), st.integers(1, 4))
def test_the_first_cells_after_an_entry_are_the_walks_cell_proofs(seed, sign, size, cells):
    """The cells after each ray's block entry, tested many rays at once without a branch,
    give what :func:`raymarch_cpu._cell_first_near` gives cell after cell, bit for bit, and
    the stretch they prove is clear (the gap sampled densely) where the ray's first sample
    is on the viewer's side."""
    _check_first_cells(seed, sign, size, cells)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_first_cells_come_near_for_some_rays_and_not_for_others(sign):
    """On views that see the relief, some rays come near the surface in the first cell
    after their entry and some do not (both paths of the march are taken)."""
    counts = [_check_first_cells(seed, sign, (40, 40), 1) for seed in range(24)]
    entered = sum(c[0] for c in counts)
    near = sum(c[1] for c in counts)
    assert entered > 100 and 5 <= near <= entered - 5, (entered, near)


def _check_first_cells(seed, sign, size, cells):
    """The checks of the test above; returns (rays entered, rays near)."""
    rng = np.random.default_rng(seed)
    view = (int(rng.integers(6, 30)), int(rng.integers(6, 30)))
    disp, eye, delta, t_enter, t_exit, live, matrix = _pixel_scene(rng, size, view, sign)
    low, high, level_nx, level_ny, offset = raymarch_cpu._pyramid(disp)
    if level_nx.shape[0] <= raymarch_cpu._ENTRY_LEVEL:
        return 0, 0
    t_start = _entries(disp, eye, delta, t_exit, live, matrix, size, view)
    fractions = np.linspace(0.0, 1.0, 2 * max(size) + 1)
    proven_t, proven_near = _first_cells(disp, eye, delta, t_enter, t_exit, live, t_start,
                                         fractions, sign, cells)
    px, py, ez = eye[0, 0] - 0.5, eye[0, 1] - 0.5, eye[0, 2]
    entered = 0
    for n in range(delta.shape[2]):
        t_first = t_enter[0, n] + (t_exit[0, n] - t_enter[0, n]) * fractions[0]
        t_last = t_enter[0, n] + (t_exit[0, n] - t_enter[0, n]) * fractions[-1]
        t = max(t_first, t_start[0, n])
        if not (live[0, n] and t > t_first and t < np.inf):
            assert (proven_t[n], proven_near[n]) == (t, False)
            continue
        entered += 1
        dx, dy, dz = delta[0, :, n]
        # the walk's cell proofs, one cell after another
        near, t_cell = False, t
        for _ in range(cells):
            near, t_next = raymarch_cpu._cell_first_near(disp, 0, px, py, ez, dx, dy, dz,
                                                         1.0 / dx, 1.0 / dy, sign, t_cell,
                                                         t_last)
            t_cell = max(t_cell, t_next) if near else t_next
            if near:
                break
        assert (proven_t[n], proven_near[n]) == (t_cell, near), n
        gap_first = sign * (eye[0, 2] + t_first * dz
                            - _bilinear(disp[0], eye[0, 0] + t_first * dx,
                                        eye[0, 1] + t_first * dy))
        if gap_first > 0 and proven_t[n] > t_enter[0, n]:
            ts = np.linspace(t_enter[0, n], min(proven_t[n], t_exit[0, n]), 300)
            point = eye[0][:, None] + delta[0][:, n, None] * ts
            gap = sign * (point[2] - _bilinear(disp[0], point[0], point[1]))
            assert np.all(gap > 0), (n, gap.min())
    return entered, int(proven_near.sum())


@_SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from([1.0, -1.0]),
       st.sampled_from([(9, 13), (24, 17), (40, 40)]), st.sampled_from([8, 32, 80]))
def test_the_crossings_solved_together_are_each_rays_root(seed, sign, size, steps):
    """:func:`raymarch_cpu._crossing_roots` (a chunk's sample pairs at once, without a
    branch) gives :func:`raymarch_cpu._crossing_root`'s crossing of every pair bit for bit:
    single roots, several in one step (bisected), pairs across cell boundaries and the
    clamped border strips, coarse and fine sample steps."""
    rng = np.random.default_rng(seed)
    view = (int(rng.integers(6, 30)), int(rng.integers(6, 30)))
    disp, eye, delta, t_enter, t_exit, live, _ = _pixel_scene(rng, size, view, sign)
    ex, ey, ez = eye[0]
    pairs = []
    for n in np.flatnonzero(live[0]):
        t = t_enter[0, n] + (t_exit[0, n] - t_enter[0, n]) * np.linspace(0.0, 1.0, steps + 1)
        point = eye[0][:, None] + delta[0][:, n, None] * t
        gap = sign * (point[2] - _bilinear(disp[0], point[0], point[1]))
        crossing = np.flatnonzero((gap[:-1] > 0) & (gap[1:] <= 0))
        if crossing.size:
            pairs.append((*delta[0, :, n], t[crossing[0]], t[crossing[0] + 1]))
    chunk = raymarch_cpu._ENTRY_CHUNK
    for begin in range(0, len(pairs), chunk):
        batch = np.array(pairs[begin:begin + chunk]).T
        count = batch.shape[1]
        state = np.zeros((10, chunk))
        state[:5, :count] = batch
        scratch = (np.empty((8, chunk)), np.empty((4, chunk), dtype=np.uint64),
                   np.empty((4, chunk)), np.empty((4, chunk)), np.empty(chunk, dtype=np.int64),
                   np.empty(chunk, dtype=np.int64), np.empty(chunk, dtype=bool))
        raymarch_cpu._crossing_roots(disp, 0, ex, ey, ez, sign, 24, count, state, *scratch)
        for k in range(count):
            dx, dy, dz, low_t, high_t = batch[:, k]
            expected = raymarch_cpu._crossing_root(disp, 0, ex, ey, ez, dx, dy, dz, 1.0 / dx,
                                                   1.0 / dy, sign, low_t, high_t, 24)
            assert state[5, k] == expected, (k, state[5, k], expected)


def test_kept_scratch_never_carries_one_call_into_the_next(monkeypatch):
    """The call's scratch (float64 height field, pyramid, entries) is reused between calls
    of one shape: a call on another height field, another view or from threads at the same
    time gives what a fresh scratch gives; a set over ``_KEEP_BYTES`` is not kept."""
    import concurrent.futures

    rng = np.random.default_rng(11)
    size, view = (24, 17), (20, 22)
    scenes = []
    for sign, scale in ((1.0, 0.2), (1.0, 1.0), (-1.0, 0.5)):
        # a low relief, then a tall one (a kept pyramid of the first would hide the second)
        disp, eye, delta, t_enter, t_exit, live, matrix = _pixel_scene(rng, size, view, sign)
        args = ((disp * scale).astype(np.float32), None, eye, delta, t_enter, t_exit, live,
                np.linspace(0.0, 1.0, 49), sign, 24, np.float64)
        scenes.append((args, matrix))

    def run(scene):
        args, matrix = scene
        return raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view[1])

    fresh = []
    for scene in scenes:
        monkeypatch.setattr(raymarch_cpu, "_SCRATCH",
                            raymarch_cpu.ScratchPool(raymarch_cpu._MarchScratch, keep=2))
        fresh.append(run(scene))
    monkeypatch.setattr(raymarch_cpu, "_SCRATCH",
                        raymarch_cpu.ScratchPool(raymarch_cpu._MarchScratch, keep=2))
    for _ in range(2):  # one scratch set, taken by each scene in turn
        for scene, expected in zip(scenes, fresh, strict=True):
            for a, b in zip(run(scene), expected, strict=True):
                assert np.array_equal(a, b, equal_nan=True)
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        for got, expected in zip(pool.map(run, scenes * 4), fresh * 4, strict=True):
            for a, b in zip(got, expected, strict=True):
                assert np.array_equal(a, b, equal_nan=True)
    monkeypatch.setattr(raymarch_cpu, "_KEEP_BYTES", 0)
    pool = raymarch_cpu.ScratchPool(raymarch_cpu._MarchScratch, keep=2)
    monkeypatch.setattr(raymarch_cpu, "_SCRATCH", pool)
    run(scenes[0])
    assert pool._free == []


def test_a_kept_height_field_is_the_one_the_march_builds(monkeypatch):
    """``field`` (raymarch_cpu.height_field, made beforehand) gives the march's own result
    bit for bit; render keeps one per displacement tensor and sees an in-place edit (the
    tensor's version) and a new tensor, never an old field."""
    import torch

    import reliefops as ro
    import reliefops.fragments as fragments
    from tests.relations import relation_world

    rng = np.random.default_rng(5)
    size, view = (24, 17), (20, 22)
    disp, eye, delta, t_enter, t_exit, live, matrix = _pixel_scene(rng, size, view, 1.0)
    args = (disp.astype(np.float32), None, eye, delta, t_enter, t_exit, live,
            np.linspace(0.0, 1.0, 49), 1.0, 24, np.float64)
    own = raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view[1])
    kept = raymarch_cpu.march(*args, ray_matrix=matrix, view_width=view[1],
                              field=raymarch_cpu.height_field(disp.astype(np.float32)))
    for a, b in zip(own, kept, strict=True):
        assert np.array_equal(a, b, equal_nan=True)

    world = relation_world(side="front", size=(14, 18))
    displacement = world.tex.displacement.clone()
    tex = ro.ReliefTexture(world.tex.color, displacement)

    def render(texture):
        return ro.render(texture, world.frame, world.cam, method="raymarch")

    def same(a, b):
        return all(torch.equal(torch.nan_to_num(getattr(a, n)), torch.nan_to_num(getattr(b, n)))
                   for n in ("color", "depth", "mask", "coords"))

    first = render(tex)
    assert fragments._HEIGHT_FIELDS.get(displacement, ((displacement.shape[0], 14, 18),))
    assert same(render(tex), first)
    with torch.no_grad():
        displacement.mul_(0.5)  # in place: a new version of the same tensor
    edited = render(tex)
    fresh = render(ro.ReliefTexture(world.tex.color, displacement.clone()))
    assert same(edited, fresh) and not same(edited, first)
    monkeypatch.setattr(fragments, "_HEIGHT_FIELD_KEEP_BYTES", 0)  # built by the march
    assert same(render(tex), fresh)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_compiled_set_up_is_the_torch_set_up(dtype):
    """march_setup(for_kernel=True) on the CPU forms the eye and the ray matrix in NumPy:
    the torch set-up's values (the eye rounded to the dtype alike, the matrix to a few ulps),
    over views all around, from both sides."""
    import torch

    from reliefops.ops import prewarp
    from reliefops.ops.raymarch import march_setup
    from tests.relations import relation_world, to_dtype

    for side in ("front", "back"):
        world = to_dtype(relation_world(side=side, size=(14, 18)), getattr(torch, dtype))
        frame, cam = world.frame, world.cam
        rays = march_setup(world.tex, frame, cam, side, 2.0, for_kernel=True)
        frame_b = frame.expand(cam.batch).to(dtype=world.tex.dtype)
        cam_b = cam.expand(cam.batch).to(dtype=world.tex.dtype)
        eye = prewarp.frame_coordinates(frame_b.to(torch.float64), cam_b.center.double(),
                                        world.tex.size).to(world.tex.dtype)
        basis_inv = torch.linalg.inv(prewarp._plane_basis(frame_b, world.tex.size).double())
        cam64 = cam_b.to(torch.float64)
        matrix = basis_inv @ (cam64.R.transpose(-1, -2) @ torch.linalg.inv(cam64.K))
        assert rays["eye"].dtype == eye.dtype and cam.batch > 1
        scale = eye.abs().max()
        assert float((rays["eye"] - eye).abs().max()) <= 4 * float(
            torch.finfo(eye.dtype).eps * scale)
        assert torch.equal(rays["in_front"], prewarp.viewer_in_front(
            eye[:, 2], prewarp.viewer_sign(side)))
        np.testing.assert_allclose(rays["ray_matrix"].numpy(), matrix.numpy(), rtol=0,
                                   atol=1e-14 * float(matrix.abs().max()))


@pytest.mark.parametrize("seed", range(4))
def test_view_setup_solves_as_lapack_does(seed):
    """view_setup's eye and ray matrix against np.linalg's solve and inverses of the same
    float64 values, over random frames and cameras (frames whose first basis row is nearly 0
    need the pivot), to a few ulps of each result."""
    rng = np.random.default_rng(seed)
    batch, size = 5, (12, 20)
    origin = rng.normal(size=(batch, 3))
    u_axis, v_axis, height_axis = (rng.normal(size=(batch, 3)) for _ in range(3))
    u_axis[::2, 0] = 0.0
    v_axis[::2, 0] = 0.0
    height_axis[::2, 0] = 1e-3  # row 0 of the basis small, 0 but for f's: the pivot moves
    q, _ = np.linalg.qr(rng.normal(size=(batch, 3, 3)))
    R = q * np.sign(np.linalg.det(q))[:, None, None]
    t = rng.normal(size=(batch, 3))
    K = np.array([[50.0, 0.3, 9.5], [0.0, 45.0, 6.5], [0.0, 0.0, 1.0]])[None]
    eye, matrix = raymarch_cpu.view_setup(origin, u_axis, v_axis, height_axis, R, t, K,
                                          size, batch)
    basis = np.stack([u_axis / size[1], v_axis / size[0], height_axis], -1)
    center = -(np.swapaxes(R, -1, -2) @ t[..., None])[..., 0]
    want_eye = np.linalg.solve(basis, (center - origin)[..., None])[..., 0]
    want = np.linalg.inv(basis) @ (np.swapaxes(R, -1, -2) @ np.linalg.inv(K))
    np.testing.assert_allclose(eye, want_eye, rtol=0, atol=1e-12 * np.abs(want_eye).max())
    np.testing.assert_allclose(matrix, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_view_setup_broadcasts_each_input_on_its_own():
    """A batch of views from inputs of batch 1 or B each (one rotation, B translations; B
    origins, one set of axes): every view is the one computed alone."""
    rng = np.random.default_rng(1)
    origin = rng.normal(size=(3, 3))
    u_axis, v_axis, height_axis = (rng.normal(size=(1, 3)) for _ in range(3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = (q * np.sign(np.linalg.det(q)))[None]
    t = rng.normal(size=(3, 3))
    K = np.array([[50.0, 0.0, 9.5], [0.0, 45.0, 6.5], [0.0, 0.0, 1.0]])[None]
    eye, matrix = raymarch_cpu.view_setup(origin, u_axis, v_axis, height_axis, R, t, K,
                                          (12, 20), 3)
    for b in range(3):
        one_eye, one_matrix = raymarch_cpu.view_setup(origin[b:b + 1], u_axis, v_axis,
                                                      height_axis, R, t[b:b + 1], K,
                                                      (12, 20), 1)
        assert np.array_equal(one_eye[0], eye[b]) and np.array_equal(one_matrix[0], matrix[b])
