"""Where a ``render(method="splat")`` spends its time, and what the issue's ``<= 1.5x
cv2.warpFrame`` would leave for the splat itself.

One thread, the speed benchmark's scene (a 256x256 relief texture into a 256x256 view from
40 degrees; ``benchmarks/speed.py``).  Four measurements:

* **Paired ratios** (``_common.time_paired``: every round times each call in turn, in blocks
  of 10, and takes its ratio to warpFrame's):
  ``cv2.warpFrame``; ``render`` with ``method="splat"`` and ``"mesh"``; and the **nearest
  floor**: the same ``render`` call with the splat kernel swapped for the cheapest splat with
  hole filling there is, a warpFrame-grade one (every vertex z-tested at its nearest pixel
  only, the splat kernel's own one ring of hole filling and output pass, each pixel given its
  winning vertex's texel: no sub-texel model, no footprint, no walls; the few filled pixels
  get their winner's model, as the splat's do).  The floor is what
  any splat pays in this pipeline before it does the work that makes it accurate.
* **The render's split**, medians inside the same calls: the kernel (which fetches the
  colour itself, in its output pass) and the rest (argument checks, the NumPy set-up of the
  camera coefficients, wrapping the outputs).
* **The kernel's passes**, each timed alone on the scene's own data.
* **Fidelity** against the ray-traced truth (PSNR over pixels both cover, mask IoU) of the
  splat, the floor and warpFrame.

Run: ``python benchmarks/splat_budget.py [--quick] [--out PATH]``.
"""

from __future__ import annotations

import contextlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402
import speed  # noqa: E402

import reliefops as ro  # noqa: E402
from reliefops.engines import splat_cpu as S  # noqa: E402
from reliefops.engines.mesh_cpu import AVAILABLE, _njit  # noqa: E402

# -- the nearest floor -------------------------------------------------------------------------

@_njit
def _nearest_splat(px, py, pz, pd, ok, us, vs, best_z, best_id, out_u, out_v, out_d):
    """Every usable vertex z-tested at its nearest pixel only (``cv2.warpFrame``'s splat),
    with the splat kernel's key (float32 ``z``, then the padded flat id); a pixel a vertex
    wins gets that vertex's own texel (no sub-texel model)."""
    hp, wp = px.shape
    ho, wo = best_z.shape
    for i in range(hp):
        for j in range(wp):
            c, r = np.rint(px[i, j]), np.rint(py[i, j])
            if ok[i, j] and c >= 0 and c <= wo - 1 and r >= 0 and r <= ho - 1:
                z32 = np.float32(pz[i, j])
                rr, cc = int(r), int(c)
                if z32 < best_z[rr, cc]:
                    best_z[rr, cc] = z32
                    best_id[rr, cc] = i * wp + j
                    out_u[rr, cc], out_v[rr, cc], out_d[rr, cc] = us[j], vs[i], pd[i, j]


@_njit
def _nearest_floor(disp, valid_tex, coeffs, depth_coeffs, in_front, near, us, vs, us_pad,
                   vs_pad, out, grid, mask, px, py, pz, pd, ok, tu, tv, row_turn, away,
                   link_row, link_col, stretch_row, stretch_col, best_z, zbits, best_id, cover,
                   terms, fold, model, box, listed, tris, rowwise, dilated, eroded, holes,
                   color, out_color):
    """``splat_cpu._render_splat``'s signature and outputs: its projection, hole filling
    (a filled pixel gets its winner's model, as in the splat, its cell a point: no links)
    and output pass with its colour fetch around :func:`_nearest_splat`."""
    bd, height, width = disp.shape
    bm = valid_tex.shape[0]
    ho = best_id.shape[0]
    hv = px.shape[0] - 2
    fetch = color.shape[1] > 0
    link_row[:, :] = False
    link_col[:, :] = False
    for b in range(coeffs.shape[0]):
        out_u, out_v, out_d = out[b, 0], out[b, 1], out[b, 2]
        S._project(disp[b if bd > 1 else 0], valid_tex[b if bm > 1 else 0], coeffs[b], near,
                   in_front[b], us, vs, px, py, pz, pd, ok, 0, hv)
        lo, hi = S._value_range(pd, ok, 0, px.shape[0])
        ranges = np.empty((1, 2))
        ranges[0, 0], ranges[0, 1] = lo, hi
        best_z[:, :] = np.inf
        best_id[:, :] = -1
        _nearest_splat(px, py, pz, pd, ok, us_pad, vs_pad, best_z, best_id, out_u, out_v,
                       out_d)
        S._cover_rows(best_id, cover, 0, ho)
        S._finish_part(zbits, best_id, cover, rowwise, dilated, eroded, holes, px, py, pz, pd,
                       ok, us_pad, vs_pad, link_row, link_col, out[b], grid[0 if fetch else b],
                       mask[b], depth_coeffs[b], ranges, float(width), float(height), 0, ho,
                       color[b if color.shape[0] > 1 else 0],
                       out_color[b if out_color.shape[0] > 1 else 0])


@contextlib.contextmanager
def _swapped_kernel(kernel):
    """``render(method="splat")`` with its CPU kernel swapped (module attribute, restored)."""
    real = S._render_splat
    S._render_splat = kernel
    try:
        yield
    finally:
        S._render_splat = real


def _floor_call(tex, frame, cam):
    def call():
        with _swapped_kernel(_nearest_floor):
            return ro.render(tex, frame, cam, method="splat")
    return call


# -- the render's split ------------------------------------------------------------------------

def render_split(tex, frame, cam, rounds: int) -> dict[str, float]:
    """Median ms of the splat kernel (with its colour fetch, in its output pass) and the
    rest, inside the same ``render`` calls (the kernel wrapped with a timer for the
    duration)."""
    spent = []
    real_kernel = S._render_splat

    def timed(*args):
        start = time.perf_counter()
        result = real_kernel(*args)
        spent.append((time.perf_counter() - start) * 1e3)
        return result

    totals = []
    for _ in range(3):
        ro.render(tex, frame, cam, method="splat")
    S._render_splat = timed
    try:
        for _ in range(rounds):
            start = time.perf_counter()
            ro.render(tex, frame, cam, method="splat")
            totals.append((time.perf_counter() - start) * 1e3)
    finally:
        S._render_splat = real_kernel
    rest = [t - k for t, k in zip(totals, spent, strict=True)]
    return {"render": statistics.median(totals), "kernel": statistics.median(spent),
            "rest": statistics.median(rest)}


# -- the kernel's passes -----------------------------------------------------------------------

@_njit
def _block_steps(steps, px, py, pz, pd, ok, us, vs, link_row, link_col, away, orientation,
                 fold, model, box, best_z, best_id, listed, out_u, out_v, out_d, ho, wo):
    """The kernel's block loop (``splat_cpu._draw_part`` on the whole view) with its first
    ``steps`` steps of each block (1: the folds once, then models; 2: + footprints; 3: +
    z-test, after clearing the z-buffer): each step needs the block's earlier ones."""
    if steps >= 3:
        best_z[:, :] = np.inf
        best_id[:, :] = -1
    S._fold_rows(away, ok, fold, 0, px.shape[0])
    for i0 in range(0, px.shape[0] - 2, S._BLOCK):
        i1 = min(i0 + S._BLOCK, px.shape[0] - 2)
        S._model_rows(px, py, pd, ok, us, vs, i0, i1, model)
        if steps >= 2:
            S._footprint_rows(px, py, ok, us, vs, link_row, link_col, model, box, ho, wo, i0,
                              i1, orientation, fold)
        if steps >= 3:
            S._splat_rows(px, py, pz, pd, us, vs, link_row, link_col, model, box, best_z,
                          best_id, listed, out_u, out_v, out_d, i0, i1)


def kernel_passes(tex, frame, cam, repeats: int) -> list[dict]:
    """Each pass of ``splat_cpu._render_splat`` timed alone (median and min ms) on the
    arguments of a real call, captured once.  The models, footprints and z-test run block of
    rows by block, each needing the block's earlier steps, so they are timed cumulatively
    (models; models + footprints; models + footprints + z-test): a step's own cost is the
    difference from the line above."""
    captured = {}

    def capture(*args):
        captured["args"] = args
        return real(*args)

    real = S._render_splat
    with _swapped_kernel(capture):
        ro.render(tex, frame, cam, method="splat")
    (disp, valid_tex, coeffs, depth_coeffs, in_front, near, us, vs, us_pad, vs_pad, out, grid,
     mask, px, py, pz, pd, ok, tu, tv, row_turn, away, link_row, link_col, stretch_row,
     stretch_col, best_z, zbits, best_id, cover, terms, fold, model, box, listed, tris,
     rowwise, dilated, eroded, holes, color, out_color) = captured["args"]
    ho, wo = best_id.shape
    height, width = disp.shape[1:]
    hp = px.shape[0]
    out_u, out_v, out_d = out[0, 0], out[0, 1], out[0, 2]
    ranges = np.empty((1, 2))
    orientation = S._orientation(row_turn)
    S._link_part(px, py, pd, ok, tu, tv, us_pad, vs_pad, link_row, link_col, stretch_row,
                 stretch_col, away, row_turn, ranges, 0, 0, hp)

    def blocks(steps):
        return lambda: _block_steps(steps, px, py, pz, pd, ok, us_pad, vs_pad, link_row,
                                    link_col, away, orientation, fold, model, box, best_z,
                                    best_id, listed, out_u, out_v, out_d, ho, wo)

    def walls():
        count = S._wall_triangles(ok, pd, link_row, link_col, stretch_row, stretch_col, fold,
                                  tris, 0, hp)
        S._draw_walls(px.ravel(), py.ravel(), pz.ravel(), pd.ravel(), us_pad, vs_pad, tris,
                      count, orientation, ho, wo, best_z, best_id, out_u, out_v, out_d)

    blocks(3)()
    walls()
    drawn = best_id.copy()

    def fill():
        best_id[:] = drawn
        S._cover_rows(best_id, cover, 0, ho)
        S._fill_rows(zbits, best_id, cover, rowwise, dilated, eroded, holes, 0, ho, px.ravel(),
                     py.ravel(), pz.ravel(), pd.ravel(), ok.ravel(), us_pad, vs_pad, link_row,
                     link_col, out_u, out_v, out_d)

    d_lo, d_hi = S._range_of(ranges)
    fetch = color.shape[1] > 0
    texture, fetched = color[0], out_color[0]

    passes = {
        "projection + tangents": lambda: S._prepare_part(
            disp[0], valid_tex[0], coeffs[0], near, in_front[0], us, vs, px, py, pz, pd, ok,
            tu, tv, terms, row_turn, 0, hp),
        "links + folds' cells + range": lambda: S._link_part(
            px, py, pd, ok, tu, tv, us_pad, vs_pad, link_row, link_col, stretch_row,
            stretch_col, away, row_turn, ranges, 0, 0, hp),
        "folds + models": blocks(1),
        "+ footprints": blocks(2),
        "+ z-test (and its clear)": blocks(3),
        "wall triangles + their scan": walls,
        "coverage + hole filling (copy + fill)": fill,
        "output pass" + (" + colour fetch" if fetch else ""): lambda: S._finish(
            best_id, depth_coeffs[0], d_lo, d_hi, float(width), float(height), out[0],
            grid[0], mask[0], 0, ho, texture, fetched),
        "whole kernel": lambda: real(*captured["args"]),
    }
    rows = []
    for name, fn in passes.items():
        timing = C.time_call(fn, repeats, 3)
        rows.append({"pass": name, "median_ms": timing["median_ms"], "min_ms": timing["min_ms"]})
    real(*captured["args"])  # leave the captured state as the kernel left it
    return rows


# -- main --------------------------------------------------------------------------------------

def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    machine_before = C.machine_info()
    rounds = 8 if quick else 40
    tex, frame = C.bench_texture(256), C.bench_frame()
    cam, ref_cam = C.bench_camera(256), C.head_on_camera(256)
    if not AVAILABLE:
        raise SystemExit("splat_budget measures the compiled splat kernel: install numba")
    groundtruth = C.import_groundtruth()
    if groundtruth is None:
        raise SystemExit("splat_budget needs tests/groundtruth.py (the RGB-D frame and truth)")
    truth = C.cached_truth(tex, frame, cam, groundtruth)
    rgbd = speed.rgbd_frame(tex, frame, ref_cam, groundtruth)
    K, Rt = cam.K[0].double().numpy(), speed.relative_pose(ref_cam, cam)
    calls = {"cv2.warpFrame": speed.warpframe_call(rgbd, Rt, K),
             "render splat": speed.reliefops_call(tex, frame, cam, "splat", "torch"),
             "render mesh": speed.reliefops_call(tex, frame, cam, "mesh", "torch"),
             "nearest floor": _floor_call(tex, frame, cam)}
    fidelity = {"cv2.warpFrame": speed.warpframe_fidelity(rgbd, Rt, K, truth)}
    with C.threads(1):
        # (one thread: on more, one view is split between them and the floor's swapped
        # kernel, a single-threaded one, is not called)
        for name in ("render splat", "render mesh", "nearest floor"):
            out = calls[name]()
            fidelity[name] = speed.fidelity(out.color, out.mask, truth)
        paired = C.time_paired(calls, "cv2.warpFrame", rounds, 5)
        split = render_split(tex, frame, cam, 5 * rounds)
        passes = kernel_passes(tex, frame, cam, 50 if quick else 300)
    warp_ms = paired["cv2.warpFrame"]["median_ms"]
    return {
        "benchmark": "splat_budget",
        "quick": quick,
        "machine": machine_before,
        "load_average_after": C.machine_info()["load_average"],
        "setup": {"texture": [256, 256], "view": [256, 256], "threads": 1,
                  "rounds": rounds, "camera": "as benchmarks/speed.py"},
        "paired": [{"call": name, **timing, **fidelity[name]} for name, timing in paired.items()],
        "split": split,
        "budget_at_1_5x_ms": 1.5 * warp_ms,
        "passes": passes,
        "seconds": time.perf_counter() - started,
    }


def report(result: dict) -> str:
    machine = C.machine_line(result["machine"])
    rows = [[p["call"], p["median_ms"], p["min_ms"], p["ratio_median"],
             f"{p['ratio_q1']:.2f}-{p['ratio_q3']:.2f}", p["ratio_of_minima"], p["psnr_db"],
             p["iou"]] for p in result["paired"]]
    split = result["split"]
    split_rows = [[part, split[part], 100 * split[part] / split["render"]]
                  for part in ("kernel", "rest")] + [["render", split["render"], 100.0]]
    pass_rows = [[p["pass"], p["median_ms"], p["min_ms"]] for p in result["passes"]]
    return "\n".join([
        f"## splat budget: 256x256 relief texture -> 256x256 view, 1 thread ({machine})", "",
        f"load average before: {result['machine'].get('load_average')}, after: "
        f"{result.get('load_average_after')}; {result['setup']['rounds']} paired rounds", "",
        "### paired with cv2.warpFrame (each round times every call in turn, in blocks of 10)",
        "",
        C.table(rows, ["call", "median ms", "min ms", "x warpFrame (median)", "quartiles",
                       "x warpFrame (min/min)", "PSNR dB", "IoU"]), "",
        f"1.5x warpFrame is {result['budget_at_1_5x_ms']:.2f} ms here.", "",
        "### render(method='splat') split (medians inside the same calls)", "",
        C.table(split_rows, ["part", "median ms", "% of render"]), "",
        "### the splat kernel's passes, each alone", "",
        C.table(pass_rows, ["pass", "median ms", "min ms"]),
    ])


def main(argv=None) -> int:
    return C.script_main("splat_budget", __doc__, run, report, "fewer rounds (~10 s)", argv)


if __name__ == "__main__":
    raise SystemExit(main())
