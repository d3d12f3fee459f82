"""Every render method against the independent ray-marcher (tests/groundtruth.py).

Figures over the scenes of tests/scenes.py at 40 texels, 1x magnification: PSNR over the
pixels both cover, mask IoU, median relative camera-depth error over common pixels.  The
targets for ``method="mesh"`` are the core issue's; ``two_pass`` and ``splat`` are held to
what they were measured to reach, minus a margin (benchmarks/fidelity.py prints the full
table at 100-250 texels).
"""

from __future__ import annotations

import functools
import math

import pytest
import torch

import reliefops as ro
from tests.groundtruth import frame_matrix, raymarch
from tests.scenes import SCENES, compare, iou, psnr, scene

SIZE = 40
METHODS = ("mesh", "two_pass", "splat", "raymarch")


@functools.cache
def case(name: str):
    """The scene (float64) and its ray-traced truth, computed once per session."""
    sc = scene(name, size=SIZE)
    return sc, raymarch(sc.tex, sc.frame, sc.cam)


def render(sc, method="mesh", dtype=torch.float32, cam=None, **kwargs):
    """Render a scene in ``dtype``; a method whose code has not landed yet is skipped."""
    cam = sc.cam if cam is None else cam
    try:
        return ro.render(sc.tex.to(dtype), sc.frame.to(dtype), cam.to(dtype), method=method,
                         **kwargs)
    except (ModuleNotFoundError, NotImplementedError) as err:
        pytest.skip(f"method {method!r} is not implemented yet ({err})")


@functools.cache
def figures(method: str):
    """{scene: {figure: [per view]}} of a method over all scenes (computed once)."""
    rows = {}
    for name in SCENES:
        sc, truth = case(name)
        rows[name] = {k: v.tolist() for k, v in compare(render(sc, method), truth).items()}
    return rows


def flat(rows, key):
    return torch.tensor([x for r in rows.values() for x in r[key]], dtype=torch.float64)


def table(rows):
    return "\n".join(f"{n:15s} psnr {[round(x, 1) for x in r['psnr']]} "
                     f"iou {[round(x, 4) for x in r['iou']]} "
                     f"depth {[f'{x:.2e}' for x in r['depth_median']]}" for n, r in rows.items())


# -- mesh: the core issue's targets ---------------------------------------------------------


def test_mesh_reaches_the_fidelity_targets():
    rows = figures("mesh")
    p, i, d = flat(rows, "psnr"), flat(rows, "iou"), flat(rows, "depth_median")
    report = table(rows)
    assert float(p.median()) >= 36.0, report
    assert float(p.min()) >= 30.0, report
    assert float(i.min()) >= 0.99, report
    assert float(d.max()) <= 0.002, report
    # Regression floors below what it measures (median ~58 dB, worst ~35 dB, IoU >= 0.997,
    # median depth error ~1e-7): an exact method must stay far above the targets.
    assert float(p.median()) >= 50.0, report
    assert float(flat(rows, "depth_p99").max()) <= 0.05, report
    assert float(flat(rows, "coverage").min()) >= 0.995, report


def test_mesh_float64_and_opencv_backend_match_the_truth_alike():
    sc, truth = case("steps")
    ref = compare(render(sc), truth)
    for kwargs in ({"dtype": torch.float64}, {"backend": "opencv"}):
        got = compare(render(sc, **kwargs), truth)
        assert bool((got["psnr"] >= ref["psnr"] - 0.1).all()), (kwargs, got, ref)
        assert bool((got["iou"] >= ref["iou"] - 1e-3).all()), (kwargs, got, ref)
        assert bool((got["depth_median"] <= 0.002).all()), (kwargs, got)


# -- two_pass and splat: measured bounds ----------------------------------------------------

# (median PSNR, worst PSNR, worst IoU, worst median depth error) each must reach; the measured
# figures are in benchmarks/results/fidelity.json and the report.
BOUNDS = {
    # measured at 40 texels: median 37.1 dB, worst 23.8 dB (pillars), IoU >= 0.974, median
    # depth error <= 3e-4 (IoU was >= 0.929 before sample_offset_map cut the quad's border
    # where the source crosses it; it used to land up to half a cell off)
    "two_pass": (33.0, 21.0, 0.96, 0.001),
    # splat (drawn in the view) measured at 40 texels: median 37.0 dB, worst 28.4 dB
    # (pillars), IoU >= 0.983, median depth error <= 2.7e-4 (in texture space and read at P
    # it measured 35.3 dB, 28.3 dB, IoU >= 0.984, 5e-4).
    "splat": (34.0, 26.5, 0.978, 0.001),
    # raymarch measured at 40 texels: median 43 dB, worst 36.9 dB (pillars), IoU >= 0.9946
    # (a linear search of 2 steps per texel can step over the thinnest features).
    "raymarch": (38.0, 33.0, 0.99, 0.001),
}


@pytest.mark.parametrize("method", ["two_pass", "splat", "raymarch"])
def test_approximate_methods_reach_their_measured_fidelity(method):
    rows = figures(method)
    median_psnr, worst_psnr, worst_iou, worst_depth = BOUNDS[method]
    report = table(rows)
    p = flat(rows, "psnr")
    assert float(p.median()) >= median_psnr, report
    assert float(p.min()) >= worst_psnr, report
    assert float(flat(rows, "iou").min()) >= worst_iou, report
    assert float(flat(rows, "depth_median").max()) <= worst_depth, report


def test_two_pass_loses_a_thin_tall_pillar_seen_obliquely():
    """Oliveira's serial warp resolves visibility row by row before the column pass has moved
    samples apart: a thin tall pillar seen obliquely loses samples (DESIGN.md).  Measured at
    40 texels: mesh covers 100 % of the pillar's pixels (IoU 1.000, 43 dB), two_pass 79 %
    (IoU 0.992, 33 dB): the pillar breaks into pieces.  (The whole view's IoU says little:
    the pillar is a few dozen pixels of it.)"""
    sc, truth = case("pillar_oblique")
    mesh_out, two_out = render(sc, "mesh"), render(sc, "two_pass")
    mesh, two_pass = compare(mesh_out, truth), compare(two_out, truth)
    assert float(mesh["iou"][0]) >= 0.99, mesh
    assert float(two_pass["iou"][0]) < float(mesh["iou"][0]), (mesh, two_pass)
    assert float(two_pass["psnr"][0]) <= float(mesh["psnr"][0]) - 5.0, (mesh, two_pass)
    # Where the pillar is (the truth sees its upper part), not elsewhere.
    pillar = truth.mask & (truth.displacement > 0.3)
    assert int(pillar.sum()) >= 20
    cover_mesh = float((mesh_out.mask & pillar).sum() / pillar.sum())
    cover_two = float((two_out.mask & pillar).sum() / pillar.sum())
    assert cover_mesh >= 0.98, cover_mesh
    assert cover_two <= cover_mesh - 0.12, (cover_mesh, cover_two)


# -- margins --------------------------------------------------------------------------------


def _base_plane_inside(sc):
    """(B, 1, h, w) bool: the pixel's ray meets the base plane inside the quad (the classical
    quad-bounded domain)."""
    height, width = sc.tex.size
    M = frame_matrix(sc.frame, sc.tex.size)[0]
    K, R = sc.cam.K.double(), sc.cam.R.double()
    h, w = sc.cam.size
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                            torch.arange(w, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)
    cam_dir = torch.einsum("bij,pj->bpi", torch.linalg.inv(K), pix)
    dirs = torch.einsum("bji,bpj->bpi", R, cam_dir)  # R^T: world directions (B, P, 3)
    eye = torch.linalg.solve(M, (sc.cam.center.double() - sc.frame.origin.double()).T).T
    delta = torch.linalg.solve(M, dirs.reshape(-1, 3).T).T.reshape(dirs.shape)
    s = -eye[:, None, 2] / delta[..., 2]
    u = eye[:, None, 0] + s * delta[..., 0]
    v = eye[:, None, 1] + s * delta[..., 1]
    inside = (s > 0) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    return inside.reshape(-1, 1, h, w)


@pytest.mark.parametrize("method", METHODS)
def test_margin_zero_clips_the_overhanging_plateau_and_auto_does_not(method):
    sc, truth = case("plateau_edge")
    auto = render(sc, method, margin="auto")
    zero = render(sc, method, margin=0)
    iou_auto, iou_zero = iou(auto.mask, truth.mask), iou(zero.mask, truth.mask)
    clipped = truth.mask & ~_base_plane_inside(sc)
    assert int(clipped[0].sum()) > 0.03 * int(truth.mask[0].sum())  # the scene overhangs
    floor = 0.99 if method == "mesh" else BOUNDS[method][2]
    assert float(iou_auto.min()) >= floor, iou_auto
    assert float(iou_zero[0]) <= float(iou_auto[0]) - 0.02, (iou_zero, iou_auto)
    # margin=0 is exactly the quad-bounded result: it keeps the pixels whose ray meets the
    # base plane inside the quad, and those are rendered like margin="auto" renders them.
    expected = auto.mask & _base_plane_inside(sc)
    mismatch = (zero.mask ^ expected).sum(dim=(1, 2, 3)).double()
    assert bool((mismatch <= 0.005 * expected.sum(dim=(1, 2, 3))).all()), mismatch
    both = zero.mask & auto.mask
    assert bool((psnr(zero.color, auto.color, both) >= 40).all())


# -- degenerate viewers ---------------------------------------------------------------------


def _mirrored_camera(sc):
    """The scene's first camera reflected through the base plane: it looks at the quad from
    behind."""
    n = sc.frame.normal[0].double()
    center = (sc.frame.origin[0] + 0.5 * sc.frame.u_axis[0] + 0.5 * sc.frame.v_axis[0]).double()
    eye = sc.cam.center[0].double()
    eye = eye - 2 * ((eye - center) @ n) * n
    return ro.Camera.look_at(eye, center, n, sc.cam.K[0].double(), size=sc.cam.size)


@pytest.mark.parametrize("method", METHODS)
def test_viewer_behind_the_plane_gets_an_empty_result(method):
    sc, _ = case("bumps")
    cam = _mirrored_camera(sc)
    assert not raymarch(sc.tex, sc.frame, cam).mask.any()
    out = render(sc, method, cam=cam)
    assert not out.mask.any()
    assert not torch.isnan(out.color).any() and (out.color == 0).all()
    assert torch.isinf(out.depth).all() and (out.depth > 0).all()
    assert torch.isnan(out.coords).all()


def _camera_inside_the_volume(sc):
    """A camera at half the relief's height over a low corner of the texture (below the
    tallest texel, above the local surface), looking down across it."""
    height, width = sc.tex.size
    M = frame_matrix(sc.frame, sc.tex.size)[0]
    origin = sc.frame.origin[0].double()
    eye = origin + M @ torch.tensor([0.12 * width, 0.1 * height, 0.5], dtype=torch.float64)
    target = origin + M @ torch.tensor([0.6 * width, 0.65 * height, 0.0], dtype=torch.float64)
    K = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    return ro.Camera.look_at(eye, target, sc.frame.normal[0].double(), K, size=(48, 64))


@pytest.mark.parametrize("name, min_iou, min_psnr", [("bumps", 0.99, 36.0),
                                                     ("pillars", 0.93, 28.0)])
def test_viewer_inside_the_relief_volume_mesh_draws_it(name, min_iou, min_psnr):
    """render's docstring: "mesh" rasterises the relief directly, so a camera below the
    relief's top (inside the volume, above the local surface) is drawn.  On smooth bumps it
    matches the truth like any view; among 1-texel pillars seen from below their tops the
    two triangles per cell differ visibly from the bilinear surface (a ridge along the cell
    diagonal where the bilinear patch has a saddle): measured IoU 0.960, 31.2 dB, so the
    bound there is looser.  Depth on common pixels stays exact."""
    sc, _ = case(name)
    cam = _camera_inside_the_volume(sc)
    eye_h = float(torch.linalg.solve(frame_matrix(sc.frame, sc.tex.size)[0],
                                     cam.center[0] - sc.frame.origin[0].double())[2])
    assert eye_h < float(sc.tex.displacement.max())  # really inside the volume
    truth = raymarch(sc.tex, sc.frame, cam)
    assert int(truth.mask.sum()) > 500
    got = compare(render(sc, "mesh", cam=cam), truth)
    assert float(got["iou"][0]) >= min_iou, got
    assert float(got["psnr"][0]) >= min_psnr, got
    assert float(got["depth_median"][0]) <= 0.002, got


@pytest.mark.parametrize("method, why", [("two_pass", r"1 \+ k3 d <= 0"),
                                         ("splat", "footprints reach a few pixels")])
def test_viewer_inside_the_relief_volume_is_an_error_for_prewarp_methods(method, why):
    """render's docstring: two_pass's pre-warp is undefined there (1 + k3 d <= 0), and the
    splat's footprints cannot reach the texels magnified next to the camera: a ValueError
    that says which, on the CPU kernel and on the torch path alike."""
    sc, _ = case("pillars")
    cam = _camera_inside_the_volume(sc)
    with pytest.raises(ValueError, match=f"above the relief for method='{method}' .*{why}"):
        render(sc, method, cam=cam)
    with pytest.raises(ValueError, match="batch item 0 with the camera at h = "):
        render(sc, method, cam=cam)


def test_viewer_inside_the_relief_volume_is_an_error_for_the_torch_splat(monkeypatch):

    sc, _ = case("pillars")
    cam = _camera_inside_the_volume(sc)
    monkeypatch.setenv("RELIEFOPS_ENGINE", "torch")
    with pytest.raises(ValueError, match="above the relief for method='splat'"):
        render(sc, "splat", cam=cam)


def test_scene_figures_are_finite():
    """The comparison itself: every scene has a non-empty truth, common pixels, finite
    figures (guards the figures above against vacuous NaN comparisons)."""
    rows = figures("mesh")
    for key in ("psnr", "iou", "depth_median"):
        values = flat(rows, key)
        assert all(math.isfinite(x) for x in values.tolist()), (key, rows)


@pytest.mark.parametrize("method", ["mesh", "two_pass", "splat"])
def test_raised_border_is_covered_exactly(method):
    """A constant plateau d = 0.5 over the whole quad: its border is a plane edge, not a
    wall, so every method should cover exactly the quad's [0, W] x [0, H] at that height.
    The texture-space methods used to draw it to the nearest half cell of their offset map
    (IoU 0.947: 76 truth pixels missed along two edges, 28 extra along the other two, 31 of
    them with source coords outside the texture); sample_offset_map now cuts the border where
    the source crosses it (see its docstring)."""
    H = W = 16
    f64 = {"dtype": torch.float64}
    gen = torch.Generator().manual_seed(0)
    tex = ro.ReliefTexture(torch.rand(1, 3, H, W, generator=gen, **f64),
                           torch.full((1, 1, H, W), 0.5, **f64))
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, **f64), (1.0, 1.0), height_scale=0.2)
    K = torch.tensor([[64.0, 0, 31.5], [0, 64.0, 31.5], [0, 0, 1]], **f64)
    cam = ro.Camera.look_at(torch.tensor([0.3, 0.2, -1.5], **f64), torch.zeros(3, **f64),
                            torch.tensor([0.0, -1, 0], **f64), K, (64, 64))
    truth = raymarch(tex, frame, cam)
    out = ro.render(tex, frame, cam, method=method)
    u, v = out.coords[:, 0:1][out.mask], out.coords[:, 1:2][out.mask]
    assert int(((u < 0) | (u > W) | (v < 0) | (v > H)).sum()) == 0
    assert float(iou(out.mask, truth.mask)[0]) >= 0.99


@pytest.mark.parametrize("name", ["bumps", "pillars"])
def test_viewer_inside_the_relief_volume_raymarch_finds_the_truth(name):
    """The per-pixel search needs no pre-warp, so a camera inside the volume is an ordinary
    view for it: it finds the same first crossings as the ground truth."""
    sc, _ = case(name)
    cam = _camera_inside_the_volume(sc)
    truth = raymarch(sc.tex, sc.frame, cam)
    got = compare(render(sc, "raymarch", cam=cam), truth)
    assert float(got["iou"].min()) >= 0.99, got
    assert float(got["psnr"].min()) >= 35.0, got
    assert float(got["depth_median"].max()) <= 1e-4, got
