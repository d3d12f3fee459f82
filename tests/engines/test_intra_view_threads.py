"""One view split between threads (the mesh kernel's rows of cells, each thread's range into
a z-buffer of its own, merged; the splat's vertex rows likewise, after their projection,
links and folds by ranges of rows, and its fill and output pass by bands): the compiled
mesh and splat engines give the single-threaded result bit for bit on 2 and 3 threads (an
odd count), over the cases the kernels meet: both frame handednesses, front and back,
masks, margins, lateral offsets, float32 and float64, one view and a batch smaller than
the thread count (the split path) or not, a quad on part of the rows, views that see
nothing, empty batches, close, grazing and inside-the-relief cameras, random views, and
for the splat views that draw walls, fold and fill holes.

The merge claims the same bits wherever the ranges are cut, so the tests cut them where
the balance puts them and also where it never would (:func:`forced_cuts`): a range of one
row, an empty one, ranges skewed to one end.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from hypothesis import given, reject, settings
from hypothesis import strategies as st

import reliefops as ro
from reliefops import engines
from reliefops.engines import _threads, mesh_cpu, splat_cpu
from tests.relations import orbit_world, relation_world, swap_uv, to_dtype
from tests.scenes import orbit_camera

pytestmark = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")

THREADS = (2, 3)
OUTPUTS = ("color", "depth", "mask", "coords", "normal")


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """torch's intra-op thread count (the kernels' count) set inside the block only."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _split_small_views(monkeypatch):
    """The views here are small: split them anyway (the split is skipped below
    ``SPLIT_MIN_PIXELS`` for speed, never for what it computes)."""
    monkeypatch.setattr(_threads, "SPLIT_MIN_PIXELS", 0)


CUTS = (None, "skewed", "empty", "one_row")


@contextlib.contextmanager
def forced_cuts(style) -> Iterator[None]:
    """The mesh kernel's split cut as ``style`` says instead of balanced (None: balanced),
    its rows of cells and its output rows alike (the splat's split takes the same cuts for
    its vertex rows and bands, and the rows of its first two phases are cut in that style
    too): ``"skewed"`` ranges growing with the cube of the part, ``"empty"`` a first range
    with no row, ``"one_row"`` one row in every range but the last; a tuple of fractions of
    the rows: the inner cuts there (sorted; as many as the parts need, the rest even).  The
    threads finish the bands of output rows in reversed order for some styles."""
    if style is None:
        yield
        return
    balanced = mesh_cpu._balanced_cuts

    def cut_rows(rows, cuts):
        parts = cuts.shape[0] - 1
        k = np.arange(parts + 1)
        if style == "skewed":
            cuts[:] = np.floor(rows * (k / parts) ** 3)
        elif style == "empty":
            cuts[:] = np.floor(rows * np.maximum(k - 1, 0) / max(parts - 1, 1))
        elif style == "one_row":
            cuts[:] = np.minimum(k, rows)
        else:
            inner = sorted(style)[:parts - 1]
            inner += [(len(inner) + 1 + j) / parts for j in range(parts - 1 - len(inner))]
            cuts[:] = np.floor(rows * np.array([0.0, *sorted(inner), 1.0]))
        cuts[parts] = rows

    def cut(cb, height, width, ho, wo, near, cuts, row_cuts):
        cut_rows(height + 1, cuts)
        cut_rows(ho, row_cuts)
        # the bands finished in either order
        return style in ("skewed", "one_row") or (isinstance(style, tuple) and style[0] > 0.5)

    def even(rows, parts):
        cuts = np.empty(parts + 1, dtype=np.int64)
        cut_rows(rows, cuts)
        return cuts

    even_cuts = splat_cpu._even_cuts
    mesh_cpu._balanced_cuts = cut
    splat_cpu._even_cuts = even
    try:
        yield
    finally:
        mesh_cpu._balanced_cuts = balanced
        splat_cpu._even_cuts = even_cuts


def _assert_same_bits(one, other, context) -> None:
    for name in OUTPUTS:
        a, b = getattr(one, name), getattr(other, name)
        if a is None:
            assert b is None, (name, context)
            continue
        assert a.dtype == b.dtype and a.shape == b.shape, (name, context)
        # NaN (empty coords) compared as a value: the same bits, not "both unequal"
        assert torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0)), (name, context)
        assert torch.equal(a.isnan(), b.isnan()), (name, context)


def _render_on_threads(render, counts=(1, *THREADS)):
    results = {}
    for count in counts:
        with torch_threads(count), engines.forced("compiled", stages=("visibility",)):
            results[count] = render()
    return results


def _check(render, context, min_seen: int = 50) -> None:
    results = _render_on_threads(render)
    assert int(results[1].mask.sum()) >= min_seen, context
    for count in THREADS:
        _assert_same_bits(results[1], results[count], (count, *context))


def _world(handedness: str, side: str, batch: int, dtype, mask: bool = False):
    world = relation_world(side=side, size=(14, 18), mask=mask)
    if handedness == "right":  # u x v against the height axis
        world = swap_uv(world)
    cam = world.cam
    world.cam = ro.Camera(cam.K[:batch], cam.R[:batch], cam.t[:batch], cam.size)
    return to_dtype(world, dtype)


MATRIX = list(itertools.product(["left", "right"], ["front", "back"], ["auto", 3],
                                [1, 2], [torch.float32, torch.float64], [False, True]))


@pytest.mark.parametrize("method", ["mesh", "splat"])
@pytest.mark.parametrize(("handedness", "side", "margin", "batch", "dtype", "masked"), MATRIX,
                         ids=lambda x: str(x).replace("torch.", ""))
@pytest.mark.parametrize("cuts", [None, "skewed"])
def test_one_view_on_several_threads_is_the_single_threaded_view(method, handedness, side,
                                                                 margin, batch, dtype, masked,
                                                                 cuts):
    """Batch 1 and 2 (fewer views than 3 threads: the split path, the texture broadcast to
    every view), every output."""
    world = _world(handedness, side, batch, dtype, masked)

    def render():
        return ro.render(world.tex, world.frame, world.cam, method=method, side=side,
                         margin=margin)

    with forced_cuts(cuts):
        _check(render, (method, cuts))


@pytest.mark.parametrize("cuts", CUTS)
def test_split_views_with_lateral_offsets_and_a_batch_of_textures(cuts):
    """Vertex offsets and a mask per view (not broadcast), two views on three threads."""
    world = _world("left", "front", 2, torch.float64)
    h, w = world.tex.size
    gen = torch.Generator().manual_seed(4)
    offset = (torch.rand(2, 2, h, w, generator=gen, dtype=torch.float64) - 0.5) * 0.8
    mask = torch.rand(2, 1, h, w, generator=gen) > 0.15
    tex = ro.ReliefTexture(world.tex.color.expand(2, -1, -1, -1),
                           world.tex.displacement.expand(2, -1, -1, -1).clone(), None, mask,
                           offset)

    def render():
        return ro.render(tex, world.frame, world.cam, method="mesh")

    with forced_cuts(cuts):
        _check(render, ("offsets", cuts))


def _close_cameras(dtype):
    """A magnified close-up (the scanline path), a camera inside the relief volume with
    vertices behind it (the near-plane crossing path), and a grazing one."""
    world = relation_world(size=(14, 18))
    frame = world.frame
    cams = {"magnified": orbit_camera(frame, (14, 18), 30.0, 60.0, 0.45, magnification=6.0),
            "grazing": orbit_camera(frame, (14, 18), 120.0, 4.0, 1.6, magnification=3.0)}
    # inside the relief volume, looking along the quad: vertices behind the camera
    K = torch.tensor([[[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]]], dtype=torch.float64)
    eye = frame.origin[0] + 0.1 * frame.u_axis[0] + 0.4 * frame.v_axis[0] + 0.12 * frame.height[0]
    target = frame.origin[0] + 0.8 * frame.u_axis[0] + 0.5 * frame.v_axis[0]
    up = -frame.v_axis[0]
    cams["inside"] = ro.Camera.look_at(eye, target, up, K[0], (60, 80))
    return to_dtype(world, dtype), cams


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("view", ["magnified", "grazing", "inside"])
@pytest.mark.parametrize("method", ["mesh", "splat"])
def test_close_grazing_and_inside_cameras(dtype, view, method):
    world, cams = _close_cameras(dtype)
    cam = cams[view].to(dtype)
    if method == "splat" and view == "inside":
        pytest.skip("the splat refuses a camera inside the relief volume")

    def render():
        return ro.render(world.tex, world.frame, cam, method=method)

    for cuts in CUTS:
        with forced_cuts(cuts):
            _check(render, (view, method, cuts), min_seen=20)


@pytest.mark.parametrize("method", ["mesh", "splat"])
@pytest.mark.parametrize("placement", ["top_rows", "part_of_the_rows", "nothing"])
def test_quad_on_few_rows_or_none(method, placement):
    """A far view whose quad fills a few rows (at the top, inside the first thread's band
    of output rows, or a part of the image), and a view that looks away (every thread's
    cells drawing nothing)."""
    world = relation_world(size=(14, 18))
    frame = world.frame
    base = orbit_camera(frame, (14, 18), 35.0, 50.0, 2.2, magnification=1.0)
    K = base.K.clone()
    size = (96, 64)
    if placement == "top_rows":  # a smaller image of the quad, near the top
        K[:, :2, :2] *= 0.5
    K[:, 0, 2] = size[1] / 2
    K[:, 1, 2] = {"top_rows": 7.0, "part_of_the_rows": 40.0, "nothing": 40.0}[placement]
    R = base.R
    if placement == "nothing":  # turned half round: the quad is behind the camera
        flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=R.dtype))
        R = flip @ R
    cam = ro.Camera(K, R, base.t, size)

    def render():
        return ro.render(world.tex, world.frame, cam, method=method)

    results = _render_on_threads(render)
    rows_seen = results[1].mask[0, 0].any(1).nonzero()
    if placement == "nothing":
        assert not results[1].mask.any()
    else:
        assert rows_seen.numel() > 3
        if placement == "top_rows":
            assert int(rows_seen.max()) < size[0] // 3
        else:
            assert rows_seen.numel() < size[0] * 3 // 4
    for count in THREADS:
        _assert_same_bits(results[1], results[count], (placement, count))


def test_empty_batch_and_more_threads_than_rows_of_cells():
    """No views at all, and a texture of one and of two texel rows (two and three rows of
    cells, the border ring's included) on five threads, at the engine level and through
    ``render``."""
    disp = np.random.default_rng(0).random((1, 6, 7)).astype(np.float32)
    coeffs = np.zeros((0, 4, 3))
    out, grid, mask = mesh_cpu.render_mesh(disp, None, coeffs, np.zeros(0), (20, 10), 1e-6,
                                           np.float32, threads=3)
    assert out.shape == (0, 4, 20, 10) and grid.shape == (0, 20, 10, 2)
    assert mask.shape == (0, 1, 20, 10)
    for rows in (1, 2):
        world = relation_world(size=(rows, 18))
        cam = orbit_camera(world.frame, (rows, 18), 35.0, 50.0, 2.2, magnification=1.0)

        def render(world=world, cam=cam):
            return ro.render(world.tex, world.frame, cam, method="mesh")

        results = _render_on_threads(render, (1, 3, 5))
        assert results[1].mask.any()
        for count in (3, 5):
            _assert_same_bits(results[1], results[count], (rows, count))


@pytest.mark.parametrize("method", ["mesh", "splat"])
@settings(max_examples=25, deadline=None)
@given(azimuth=st.floats(0.0, 360.0), elevation=st.floats(8.0, 85.0),
       distance=st.floats(0.8, 3.0), magnification=st.floats(0.5, 4.0),
       cuts=st.one_of(st.sampled_from(CUTS),
                      st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0))),
       right_handed=st.booleans(),
       back=st.booleans())
def test_random_views_split_between_threads_are_bit_identical(method, azimuth, elevation,
                                                              distance, magnification, cuts,
                                                              right_handed, back):
    try:
        world, cam, side = orbit_world((10, 12), azimuth, elevation, distance, magnification,
                                       right_handed, back)
    except ValueError:  # the relief box not wholly in front of the camera: no framing
        reject()

    def render():
        return ro.render(world.tex, world.frame, cam, method=method, side=side)

    if method == "splat":
        try:
            render()
        except ValueError:  # the splat refuses a camera inside the relief volume
            reject()

    with forced_cuts(cuts):
        results = _render_on_threads(render)
    for count in THREADS:
        _assert_same_bits(results[1], results[count], (count, cuts))


@pytest.mark.parametrize("failing", ["first", "last"])
def test_a_part_that_fails_raises_and_leaves_the_pool_working(monkeypatch, failing):
    """The threads wait for every range to be drawn before finishing: a participant that
    raises must not leave the others waiting (a hang), its error must be the one raised,
    and the next call must run as usual.  (The participants' own claims and waits after an
    error inside a compiled call are tested in tests/engines/test_sync.py.)"""
    world = _world("left", "front", 1, torch.float64)
    participant = mesh_cpu._split_view
    raised = threading.Event()

    def failing_participant(state, bases, slots, spins, me, last, *args):
        if (me == 0) == (failing == "first"):
            raised.set()
            raise RuntimeError(f"part {failing} failed")
        if failing == "last":
            # the caller starts once the pool's participant has failed (else it could
            # draw the whole view before the pool thread starts)
            raised.wait(10)
        return participant(state, bases, slots, spins, me, last, *args)

    def render():
        return ro.render(world.tex, world.frame, world.cam, method="mesh")

    monkeypatch.setattr(mesh_cpu, "_split_view", failing_participant)
    with torch_threads(2), engines.forced("compiled", stages=("visibility",)):
        with pytest.raises(RuntimeError, match=f"part {failing} failed"):
            render()
    monkeypatch.setattr(mesh_cpu, "_split_view", participant)
    results = _render_on_threads(render, (1, 2))
    _assert_same_bits(results[1], results[2], failing)


def _splat_features(args) -> dict[str, int]:
    """What a view of ``splat_cpu.render_splat(*args)`` (its first view) draws besides
    footprints, found with the kernel's own passes over the whole view: its wall triangles,
    its folded vertices and the holes its fill closes."""
    disp, valid, coeffs, depth_coeffs, in_front, size, near = args[:7]
    height, width = disp.shape[1:]
    us, vs, us_pad, vs_pad = splat_cpu._vertex_coordinates(height, width)
    ho, wo = size
    shared = splat_cpu._Scratch(height + 2, width + 2, ho, wo)
    part = splat_cpu._Part(height + 2, width + 2, ho, wo)
    (px, py, pz, pd, ok, tu, tv, row_turn, away, link_row, link_col, stretch_row, stretch_col,
     best_z, zbits, best_id, cover) = shared.arrays()
    valid = np.zeros((1, 0, 0), dtype=np.bool_) if valid is None else valid
    hp, hv = height + 4, height + 2
    ranges = np.empty((1, 2))
    splat_cpu._prepare_part(np.ascontiguousarray(disp[0]), valid[0], coeffs[0], near,
                            bool(in_front[0]), us, vs, px, py, pz, pd, ok, tu, tv, part.terms,
                            row_turn, 0, hp)
    splat_cpu._link_part(px, py, pd, ok, tu, tv, us_pad, vs_pad, link_row, link_col,
                         stretch_row, stretch_col, away, row_turn, ranges, 0, 0, hp)
    out = np.empty((4, ho, wo))
    splat_cpu._draw_part(px, py, pz, pd, ok, us_pad, vs_pad, link_row, link_col, stretch_row,
                         stretch_col, away, row_turn, 0, hv, part.fold, part.model, part.box,
                         part.listed, part.tris, best_z, best_id, out[0], out[1], out[2])
    walls = splat_cpu._wall_triangles(ok, pd, link_row, link_col, stretch_row, stretch_col,
                                      part.fold, part.tris, 0, hp)
    drawn = best_id >= 0
    splat_cpu._cover_rows(best_id, cover, 0, ho)
    splat_cpu._finish_part(zbits, best_id, cover, *part.fill_arrays(), px, py, pz, pd, ok,
                           us_pad, vs_pad, link_row, link_col, out, np.empty((ho, wo, 2)),
                           np.empty((1, ho, wo), dtype=np.bool_), depth_coeffs[0], ranges,
                           float(width), float(height), 0, ho, np.zeros((0, 1, 1)),
                           np.zeros((0, 1, 1)))
    return {"walls": int(walls), "folded": int(part.fold.sum()),
            "holes": int(((best_id >= 0) & ~drawn).sum())}


@pytest.mark.parametrize("cuts", CUTS)
def test_splat_split_with_walls_folds_and_holes(monkeypatch, cuts):
    """The splat's own passes split between threads (its vertex rows' projection, links and
    folds, its parts' footprints and walls, the merge, the fill and the output pass by bands
    of output rows) on views that draw walls, fold (the relief's own silhouette) and fill
    holes, each of which is checked to happen: the single-threaded result bit for bit."""
    captured = []
    real = splat_cpu.render_splat

    def capturing(*args, **kwargs):
        captured.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(splat_cpu, "render_splat", capturing)
    world = relation_world(size=(30, 40))
    frame = world.frame
    cams = [orbit_camera(frame, (30, 40), 35.0, 50.0, 2.2, magnification=2.5),
            orbit_camera(frame, (30, 40), 120.0, 6.0, 1.6, magnification=2.0),
            orbit_camera(frame, (30, 40), 300.0, 70.0, 1.3, magnification=4.0)]
    totals = {"walls": 0, "folded": 0, "holes": 0}
    for cam in cams:
        def render(cam=cam):
            return ro.render(world.tex, world.frame, cam, method="splat")

        with forced_cuts(cuts):
            _check(render, ("splat features", cuts))
        for name, count in _splat_features(captured[0]).items():
            totals[name] += count
        captured.clear()
    assert all(count > 0 for count in totals.values()), totals


def test_split_views_rendered_from_several_threads_at_once():
    """Four user threads at once, each rendering split views (mesh and splat, two sizes of
    texture and view, so the kernels' scratch pools hand out sets of several keys at once)
    on the shared pool: every result is its single-threaded one bit for bit, and nothing
    waits forever (the pool's threads are busy with the other calls' phases)."""
    import concurrent.futures

    worlds = [relation_world(size=(14, 18)), relation_world(size=(20, 12), seed=5)]
    jobs = []
    for world in worlds:
        for method in ("mesh", "splat"):
            for view in range(world.cam.batch):
                cam = world.cam
                one = ro.Camera(cam.K[view:view + 1], cam.R[view:view + 1],
                                cam.t[view:view + 1], cam.size)
                jobs.append((world, one, method))

    def render(job):
        world, cam, method = job
        return ro.render(world.tex, world.frame, cam, method=method)

    with engines.forced("compiled", stages=("visibility",)):
        with torch_threads(1):
            expected = [render(job) for job in jobs]

        def on_two_threads(job):
            torch.set_num_threads(2)  # (this worker thread's own count)
            return [render(job) for _ in range(3)]

        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            results = list(pool.map(on_two_threads, jobs * 2, timeout=300))
    for k, repeats in enumerate(results):
        for result in repeats:
            _assert_same_bits(expected[k % len(jobs)], result, ("concurrent", k))
