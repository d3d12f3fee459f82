"""Speed (and cheap fidelity) of reliefops against the peers a user would reach for.

One process, one piece of work: a 256x256 relief texture rendered into a 256x256 view from a
typical oblique camera (40 degrees from the normal), measured single-threaded
(``torch.set_num_threads(1)``, ``cv2.setNumThreads(1)``) and with the default threads; the
median of N runs after warm-up (see ``benchmarks/README.md``).

Rows:

* ``reliefops`` ``render(method=..., backend=...)`` for ``mesh``, ``two_pass``, ``splat``
  (methods not implemented yet are reported ``n/a``) and the ``torch`` / ``opencv`` fetch;
* ``cv2.warpFrame``: forward warp of a 256x256 RGB-D frame (uint8 RGB + float32 depth, nearest
  splat with a z-test, no hole filling);
* ``kornia warp_frame_depth``: backward warp of the same frame's colour, *given the target
  view's depth* (here the ray-traced truth's: the peer is handed the hardest part for free);
* ``software loop``: Oliveira's serial two-pass pre-warp as a plain per-texel Python loop plus
  ``cv2.warpPerspective`` texture mapping (``benchmarks/_oliveira_loop.py``).

The RGB-D frame: the relief ray-traced (``tests/groundtruth.py``) from a head-on reference
camera with the view's ``K`` (warpFrame takes one camera matrix), placed so the quad spans 98 %
of the frame (one pixel per texel); its camera-z depth, its colour quantised to uint8, its mask.
The peers then warp that frame into the oblique view with ``Rt = T_view * T_ref^-1``.

Fidelity (where cheap): PSNR (dB) of each result against the ray-traced truth of the view, over
the pixels both cover, and the IoU of the coverage masks.

Also: batched throughput (16 views of one texture in one call against 16 single calls), the
ratios to warpFrame set as targets (mesh <= 2.5x, issue 15's, tightened from issue 2's 3x;
splat <= 1.5x, issue 2's), and a profile
of ``render(method="mesh")`` single-threaded (torch.profiler ops + cProfile functions), and
one view's thread scaling: ``mesh``, ``splat``, ``raymarch`` and ``two_pass`` on 2 threads
over 1, in paired rounds (the JSON's ``one_view_threads``; targets: <= 0.65, two_pass <= 1), and
what the machine gives a second thread on work of that length without reliefops
(``machine_parallelism``: square roots split in two on the kernels' pool).  The
targets are judged on paired rounds (``_common.time_paired``: warpFrame and each targeted call
timed in alternating blocks of 10, the median of the rounds' ratios), which a machine whose
speed drifts between rows does not bias.

Run: ``python benchmarks/speed.py [--quick] [--out PATH]``.
"""

from __future__ import annotations

import cProfile
import functools
import io
import math
import pstats
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402
import _oliveira_loop as software  # noqa: E402

import reliefops as ro  # noqa: E402

METHODS = ("mesh", "two_pass", "splat", "raymarch")
BACKENDS = ("torch", "opencv")
BATCH_VIEWS = 16


# -- the peers' inputs -------------------------------------------------------------------------

def rgbd_frame(tex, frame, ref_cam, groundtruth):
    """The reference RGB-D frame the warp peers start from (ray-traced, head-on)."""
    truth = C.cached_truth(tex, frame, ref_cam, groundtruth)
    mask = truth.mask[0, 0].numpy()
    depth = torch.where(truth.mask, truth.depth, torch.zeros_like(truth.depth))[0, 0]
    color = truth.color[0].permute(1, 2, 0).numpy()
    color_u8 = np.clip(np.rint(color * 255.0), 0, 255).astype(np.uint8)
    return {
        "depth": np.ascontiguousarray(depth.numpy().astype(np.float32)),
        "color_u8": np.ascontiguousarray(color_u8),
        "color_float": truth.color.to(torch.float32) * truth.mask,
        "mask_u8": mask.astype(np.uint8) * 255,
        "mask": truth.mask,
    }


def relative_pose(ref_cam, cam) -> np.ndarray:
    """``4 x 4`` transform from the reference camera's coordinates to the view's."""
    def pose(c):
        T = np.eye(4)
        T[:3, :3] = c.R[0].double().numpy()
        T[:3, 3] = c.t[0].double().numpy()
        return T

    return pose(cam) @ np.linalg.inv(pose(ref_cam))


# -- one row each ------------------------------------------------------------------------------

def thread_scaling(tex, frame, cam, rounds: int, budget_s: float) -> list[dict]:
    """One view on 2 threads against 1 (the compiled engines split one view between their
    threads; two_pass runs on one torch thread): paired rounds, each timing both counts in
    turn, so a drifting machine compares the same moment.  For the compiled engines also
    two views on 2 threads (one view per thread, nothing split, nothing shared) in the same
    rounds: over one view on 1 thread, it says what the machine gives a second thread on
    this very work (1.0: a full core), and half of it is the best a split of one view could
    reach here."""
    results = []
    two_cams = ro.Camera(cam.K.expand(2, -1, -1), cam.R.expand(2, -1, -1),
                         cam.t.expand(2, -1), cam.size)
    for method, target in (("mesh", 0.65), ("splat", 0.65), ("raymarch", 0.65), ("two_pass", 1.0)):
        def on_threads(count, method=method, cams=cam):
            def call():
                with C.threads(count):
                    return ro.render(tex, frame, cams, method=method)
            return call

        load_before = C.machine_info()["load_average"]
        calls = {"1": on_threads(1), "2": on_threads(2)}
        if method != "two_pass":
            calls["2 views"] = on_threads(2, cams=two_cams)
        timing = C.time_paired(calls, "1", rounds, warmup=2, budget_s=budget_s, block=5)
        two = timing["2"]
        views = timing.get("2 views")
        results.append({"method": method, "ms_1_thread": timing["1"]["median_ms"],
                        "ms_2_threads": two["median_ms"], "ratio_median": two["ratio_median"],
                        "ratio_q1": two["ratio_q1"], "ratio_q3": two["ratio_q3"],
                        "two_views_ms": None if views is None else views["median_ms"],
                        "two_views_ratio_median": (None if views is None
                                                   else views["ratio_median"]),
                        "rounds": two["rounds"], "target": target,
                        "load_average_before": load_before,
                        "load_average_after": C.machine_info()["load_average"]})
    return results


@functools.lru_cache(maxsize=1)
def _busy_loop():
    """A numba loop of independent square roots (no memory traffic, releases the GIL)."""
    import numba

    @numba.njit(nogil=True)
    def busy(count):
        total = 0.0
        for k in range(count):
            total += math.sqrt(k + 1.0)
        return total

    busy(10)
    return busy


def machine_parallelism(rounds: int, budget_s: float) -> list[dict]:
    """What the machine gives a second thread, without reliefops: the same number of square
    roots on one thread, or split in two halves on the kernels' thread pool
    (``reliefops.engines._threads.run_tasks``), for work of about 3 ms (one ``mesh`` view) and
    20 ms (one ``raymarch`` view) on one thread; paired rounds.  A 2 / 1 ratio near 0.5 says
    the second core is there for such work, near 1 that it is not (a virtual core that
    wakes slowly, or shares its physical core)."""
    from reliefops.engines._threads import run_tasks

    busy = _busy_loop()
    start = time.perf_counter()
    busy(1_000_000)
    per_count = (time.perf_counter() - start) / 1_000_000
    results = []
    for work_ms in (3.0, 20.0):
        count = max(int(work_ms * 1e-3 / per_count), 2)

        def one(count=count):
            busy(count)

        def two(count=count):
            run_tasks(lambda part: busy(count // 2), 2)

        timing = C.time_paired({"1": one, "2": two}, "1", rounds, warmup=2, budget_s=budget_s,
                               block=5)
        results.append({"work_ms_1_thread": timing["1"]["median_ms"],
                        "ms_2_threads": timing["2"]["median_ms"],
                        "ratio_median": timing["2"]["ratio_median"],
                        "ratio_q1": timing["2"]["ratio_q1"],
                        "ratio_q3": timing["2"]["ratio_q3"], "rounds": timing["2"]["rounds"]})
    return results


def reliefops_call(tex, frame, cam, method, backend):
    return lambda: ro.render(tex, frame, cam, method=method, backend=backend)


def fidelity(color, mask, truth) -> dict[str, float]:
    if truth is None:
        return {"psnr_db": float("nan"), "iou": float("nan")}
    both = mask & truth.mask
    return {"psnr_db": C.psnr(color, truth.color.to(color.dtype), both),
            "iou": C.iou(mask, truth.mask)}


def warpframe_call(rgbd, Rt, K):
    depth, color, mask = rgbd["depth"], rgbd["color_u8"], rgbd["mask_u8"]
    return lambda: cv2.warpFrame(depth, color, mask, Rt, K)


def warpframe_fidelity(rgbd, Rt, K, truth):
    warped_depth, warped_color, warped_mask = cv2.warpFrame(
        rgbd["depth"], rgbd["color_u8"], rgbd["mask_u8"], Rt, K)
    color = torch.from_numpy(warped_color.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    valid = (warped_mask > 0) & np.isfinite(warped_depth) & (warped_depth > 0)
    return fidelity(color, torch.from_numpy(valid)[None, None], truth)


def kornia_inputs(rgbd, Rt, K, truth_depth, truth_mask):
    # Background depth is +inf in the truth; kornia needs finite depths: any value works
    # there since those pixels are masked out of the comparison.
    depth = torch.where(truth_mask, truth_depth, torch.ones_like(truth_depth)).to(torch.float32)
    src_trans_dst = torch.from_numpy(np.linalg.inv(Rt)).to(torch.float32)[None]
    return depth, src_trans_dst, torch.from_numpy(K).to(torch.float32)[None]


def kornia_call(image, depth, pose, K):
    from kornia.geometry.depth import warp_frame_depth

    return lambda: warp_frame_depth(image, depth, pose, K)


def kornia_fidelity(rgbd, depth, pose, K, truth):
    from kornia.geometry.depth import warp_frame_depth

    rgba = torch.cat([rgbd["color_float"], rgbd["mask"].to(torch.float32)], dim=1)
    warped = warp_frame_depth(rgba, depth, pose, K)
    alpha = warped[:, 3:4]
    mask = truth.mask & (alpha > 0.5)
    color = warped[:, :3] / alpha.clamp_min(1e-6)
    return fidelity(color, mask, truth)


def software_call(tex, frame, cam):
    color = tex.color[0].permute(1, 2, 0).numpy().copy()
    disp = tex.displacement[0, 0].numpy().copy()
    args = (color, disp, frame.origin.numpy(), frame.u_axis.numpy(), frame.v_axis.numpy(),
            frame.height.numpy(), cam.K[0].numpy(), cam.R[0].numpy(), cam.t[0].numpy(),
            cam.size)
    return lambda: software.render_software(*args)


def software_fidelity(call, truth):
    rgb, mask = call()
    color = torch.from_numpy(rgb).permute(2, 0, 1)[None]
    return fidelity(color, torch.from_numpy(mask)[None, None], truth)


# -- profile -----------------------------------------------------------------------------------

def profile_mesh(tex, frame, cam, top: int = 12) -> dict:
    """Where ``render(method="mesh")`` spends its time, single-threaded: torch operators by
    self CPU time (torch.profiler) and Python functions by cumulative time (cProfile)."""
    call = reliefops_call(tex, frame, cam, "mesh", "torch")
    with C.threads(1):
        for _ in range(3):
            call()
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(5):
                call()
        events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
        total_us = sum(e.self_cpu_time_total for e in events) / 5
        ops = [{"op": e.key, "calls_per_render": e.count / 5,
                "self_ms_per_render": e.self_cpu_time_total / 5e3,
                "share": e.self_cpu_time_total / 5 / max(total_us, 1e-9)} for e in events[:top]]
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(5):
            call()
        profiler.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profiler, stream=stream)
    functions = []
    for (filename, line, name), (_, ncalls, tottime, cumtime, _) in stats.stats.items():
        if "reliefops" in filename or "numba" in filename:
            functions.append({"function": f"{Path(filename).name}:{line}({name})",
                              "calls_per_render": ncalls / 5, "self_ms": tottime / 5e-3,
                              "cumulative_ms": cumtime / 5e-3})
    functions.sort(key=lambda f: f["cumulative_ms"], reverse=True)
    return {"torch_ops_total_ms": total_us / 1e3, "torch_ops": ops, "functions": functions[:top]}


# -- main --------------------------------------------------------------------------------------

def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    machine_before = C.machine_info()
    repeats, warmup = (5, 1) if quick else (20, 3)
    # Each row stops early once this much time is spent (slow methods stay bounded).
    row_budget_s = 0.5 if quick else 2.0
    tex_size, view = 256, 256
    tex = C.bench_texture(tex_size)
    frame = C.bench_frame()
    cam = C.bench_camera(view)
    ref_cam = C.head_on_camera(view)
    groundtruth = C.import_groundtruth()
    truth = C.cached_truth(tex, frame, cam, groundtruth)
    K = cam.K[0].double().numpy()
    Rt = relative_pose(ref_cam, cam)
    rgbd = rgbd_frame(tex, frame, ref_cam, groundtruth) if groundtruth is not None else None

    rows: list[dict] = []

    def add(name, variant, call, threads, fid, budget_s=row_budget_s, reps=repeats,
            warm=warmup, note=""):
        with C.threads(threads):
            timing = C.time_call(call, reps, warm, budget_s=budget_s)
        rows.append({"name": name, "variant": variant, "threads": C.thread_label(threads),
                     **timing, **fid, "note": note})

    fidelity_cache: dict = {}
    for threads in (1, None):
        for method in METHODS:
            for backend in BACKENDS:
                call = reliefops_call(tex, frame, cam, method, backend)
                key = (method, backend)
                if key not in fidelity_cache:
                    try:
                        out = call()
                        fidelity_cache[key] = fidelity(out.color, out.mask, truth)
                    except Exception as error:  # a method still being written
                        fidelity_cache[key] = error
                result = fidelity_cache[key]
                if isinstance(result, Exception):
                    rows.append({"name": f"reliefops {method}", "variant": backend,
                                 "threads": C.thread_label(threads), "median_ms": None,
                                 "min_ms": None, "max_ms": None, "runs": 0,
                                 "psnr_db": None, "iou": None,
                                 "note": f"n/a ({type(result).__name__}: {result})"[:120]})
                    continue
                add(f"reliefops {method}", backend, call, threads, result)
        if rgbd is not None:
            key = "warpFrame"
            if key not in fidelity_cache:
                fidelity_cache[key] = warpframe_fidelity(rgbd, Rt, K, truth)
            add("cv2.warpFrame", "RGB-D u8, nearest", warpframe_call(rgbd, Rt, K), threads,
                fidelity_cache[key])
            depth, pose, K_t = kornia_inputs(rgbd, Rt, K, truth.depth, truth.mask)
            if "kornia" not in fidelity_cache:
                fidelity_cache["kornia"] = kornia_fidelity(rgbd, depth, pose, K_t, truth)
            add("kornia warp_frame_depth", "given target depth",
                kornia_call(rgbd["color_float"], depth, pose, K_t), threads,
                fidelity_cache["kornia"])
        soft = software_call(tex, frame, cam)
        if threads == 1:
            fidelity_cache["software"] = software_fidelity(soft, truth)
            add("software loop", "Oliveira 2-pass, per texel", soft, threads,
                fidelity_cache["software"], budget_s=4.0 if quick else 6.0,
                reps=1 if quick else 5, warm=0)
        else:
            # Pure Python: threads change nothing; report the single-threaded figure.
            previous = next(r for r in rows if r["name"] == "software loop")
            rows.append({**previous, "threads": C.thread_label(threads),
                         "note": "pure Python: same as 1 thread"})

    # Ratios to warpFrame, per thread setting and backend.  The targeted methods (mesh,
    # splat) are judged on paired rounds (C.time_paired), the others on the medians of
    # their own rows.
    ratios = []
    targets = {"mesh": 2.5, "splat": 1.5, "two_pass": None, "raymarch": None}
    paired_rounds = 6 if quick else 20
    for threads in (1, None):
        label = C.thread_label(threads)
        peer = next((r for r in rows if r["name"] == "cv2.warpFrame" and r["threads"] == label),
                    None)
        # One paired series per targeted call (warpFrame and that call only): a call timed
        # in rounds with other heavy calls would pay for their working sets too.
        paired = {}
        if rgbd is not None:
            for method in ("mesh", "splat"):
                for backend in BACKENDS:
                    if isinstance(fidelity_cache.get((method, backend)), Exception):
                        continue
                    calls = {"warpFrame": warpframe_call(rgbd, Rt, K),
                             "call": reliefops_call(tex, frame, cam, method, backend)}
                    with C.threads(threads):
                        paired[(method, backend)] = C.time_paired(
                            calls, "warpFrame", paired_rounds, warmup,
                            budget_s=row_budget_s)["call"]
        for method, target in targets.items():
            for backend in BACKENDS:
                row = next(r for r in rows if r["name"] == f"reliefops {method}"
                           and r["variant"] == backend and r["threads"] == label)
                entry = {"method": method, "backend": backend, "threads": label,
                         "target": target}
                if (method, backend) in paired:
                    timing = paired[(method, backend)]
                    entry.update(how=f"paired, {timing['rounds']} rounds",
                                 ratio_to_warpFrame=timing["ratio_median"],
                                 ratio_q1=timing["ratio_q1"], ratio_q3=timing["ratio_q3"],
                                 ratio_of_minima=timing["ratio_of_minima"])
                else:
                    ok = peer is not None and row["median_ms"] is not None
                    entry.update(how="row medians", ratio_q1=None, ratio_q3=None,
                                 ratio_to_warpFrame=(row["median_ms"] / peer["median_ms"]
                                                     if ok else None),
                                 ratio_of_minima=row["min_ms"] / peer["min_ms"] if ok else None)
                ratio = entry["ratio_to_warpFrame"]
                entry["meets_target"] = (None if ratio is None or target is None
                                         else ratio <= target)
                ratios.append(entry)

    # Batched throughput: 16 views of one texture in one call vs 16 single calls.
    azimuths = [360.0 * k / BATCH_VIEWS for k in range(BATCH_VIEWS)]
    cams = C.bench_camera(view, azimuths)
    singles = [C.bench_camera(view, a) for a in azimuths]
    batched = []
    batch_reps = 2 if quick else 5
    # --quick times the default method only; the full run the offset-map methods (the
    # ray search's 16 views would take seconds and show nothing new about batching).
    batch_methods = ("mesh",) if quick else ("mesh", "two_pass", "splat")
    for threads in (1, None):
        for method in batch_methods:
            if isinstance(fidelity_cache.get((method, "torch")), Exception):
                batched.append({"method": method, "threads": C.thread_label(threads),
                                "batched_ms": None, "singles_ms": None, "single_ms": None,
                                "batched_over_single": None, "batched_over_singles": None})
                continue

            def one_call(method=method):
                return ro.render(tex, frame, cams, method=method)

            def sixteen_calls(method=method):
                return [ro.render(tex, frame, c, method=method) for c in singles]

            with C.threads(threads):
                t_batch = C.time_call(one_call, batch_reps, 1,
                                      budget_s=row_budget_s)["median_ms"]
                t_singles = C.time_call(sixteen_calls, batch_reps, 1,
                                        budget_s=row_budget_s)["median_ms"]
            single = next(r for r in rows if r["name"] == f"reliefops {method}"
                          and r["variant"] == "torch"
                          and r["threads"] == C.thread_label(threads))["median_ms"]
            batched.append({"method": method, "threads": C.thread_label(threads),
                            "batched_ms": t_batch, "singles_ms": t_singles,
                            "single_ms": single, "batched_over_single": t_batch / single,
                            "batched_over_singles": t_batch / t_singles})

    one_view_threads = thread_scaling(tex, frame, cam, rounds=6 if quick else 30,
                                      budget_s=row_budget_s * (1 if quick else 5))
    parallelism = machine_parallelism(rounds=6 if quick else 30,
                                      budget_s=row_budget_s * (1 if quick else 3))
    profile = profile_mesh(tex, frame, cam)

    return {
        "benchmark": "speed",
        "quick": quick,
        "machine": machine_before,
        "load_average_after": C.machine_info()["load_average"],
        "setup": {
            "texture": [tex_size, tex_size], "view": [view, view],
            "camera": "look-at, 40 deg from the quad normal, azimuth 35 deg, distance 1.6",
            "rgbd_frame": "ray-traced head-on reference view, same K, quad spans 98 %",
            "repeats": repeats, "warmup": warmup, "statistic": "median",
            "mesh_raster_engine": ro.engines.select("visibility", device="cpu",
                                                    method="mesh").engine,
            "fidelity_truth": "tests/groundtruth.py raymarch" if truth is not None else None,
        },
        "rows": rows,
        "ratios": ratios,
        "batched": batched,
        "one_view_threads": one_view_threads,
        "machine_parallelism": parallelism,
        "profile_mesh_1_thread": profile,
        "seconds": time.perf_counter() - started,
    }


def report(result: dict) -> str:
    rows = [[r["name"], r["variant"], r["threads"], r["median_ms"], r["min_ms"], r["runs"],
             r["psnr_db"], r["iou"], r["note"]] for r in result["rows"]]
    machine = C.machine_line(result["machine"])
    lines = [f"## speed: 256x256 relief texture -> 256x256 view ({machine})", "",
             f"load average (1/5/15 min) before: {result['machine'].get('load_average')}, "
             f"after: {result.get('load_average_after')}; mesh rasteriser engine: "
             f"{result['setup']['mesh_raster_engine']}; median of up to "
             f"{result['setup']['repeats']} runs after {result['setup']['warmup']} warm-ups",
             "",
             C.table(rows, ["method", "variant", "threads", "median ms", "min ms", "runs",
                                "PSNR dB", "IoU", "note"]), ""]
    ratio_rows = [[r["method"], r["backend"], r["threads"], r["ratio_to_warpFrame"],
                   "n/a" if r["ratio_q1"] is None else
                   f"{r['ratio_q1']:.2f}-{r['ratio_q3']:.2f}",
                   r["ratio_of_minima"], r["how"], r["target"],
                   {None: "n/a", True: "yes", False: "NO"}[r["meets_target"]]]
                  for r in result["ratios"]]
    lines += ["### ratio to cv2.warpFrame (target judged on the median ratio)", "",
              "Paired: one series per targeted call, each round timing warpFrame and the call "
              "in turn (one untimed call, then a block of 10); the target is judged on the "
              "median of the rounds' ratios, their quartiles beside it.", "",
              C.table(ratio_rows, ["method", "backend", "threads", "x warpFrame (median)",
                                   "quartiles", "x warpFrame (min/min)", "measured", "target",
                                   "met"]), ""]
    batch_rows = [[b["method"], b["threads"], b["single_ms"], b["batched_ms"], b["singles_ms"],
                   b["batched_over_single"], b["batched_over_singles"]]
                  for b in result["batched"]]
    lines += [f"### batched: {BATCH_VIEWS} views of one texture (torch fetch)", "",
              C.table(batch_rows, ["method", "threads", "1 view ms", f"{BATCH_VIEWS} in 1 call ms",
                                   f"{BATCH_VIEWS} calls ms", "x single view",
                                   f"1 call / {BATCH_VIEWS} calls"]), ""]
    scaling = result.get("one_view_threads") or []
    def views(r, key):
        value = r.get(key)
        return "-" if value is None else value

    scale_rows = [[r["method"], r["ms_1_thread"], r["ms_2_threads"], r["ratio_median"],
                   f"{r['ratio_q1']:.2f}-{r['ratio_q3']:.2f}",
                   views(r, "two_views_ratio_median"),
                   "-" if r.get("two_views_ratio_median") is None
                   else r["two_views_ratio_median"] / 2, r["rounds"], r["target"]]
                  for r in scaling]
    if scale_rows:
        lines += ["### one view, 2 threads / 1 thread (paired rounds)", "",
                  f"load average before: {scaling[0]['load_average_before']}, after: "
                  f"{scaling[-1]['load_average_after']}", "",
                  C.table(scale_rows, ["method", "1 thread ms", "2 threads ms",
                                       "2 / 1 (median)", "quartiles",
                                       "2 views on 2 threads / 1 view on 1",
                                       "best split here (half of it)", "rounds",
                                       "target"]), ""]
    probe = result.get("machine_parallelism") or []
    if probe:
        probe_rows = [[r["work_ms_1_thread"], r["ms_2_threads"], r["ratio_median"],
                       f"{r['ratio_q1']:.2f}-{r['ratio_q3']:.2f}", r["rounds"]] for r in probe]
        lines += ["### the machine's second thread: square roots split in two on the kernels' "
                  "pool (no reliefops work)", "",
                  C.table(probe_rows, ["1 thread ms", "2 threads ms", "2 / 1 (median)",
                                       "quartiles", "rounds"]), ""]
    prof = result["profile_mesh_1_thread"]
    op_rows = [[o["op"], o["calls_per_render"], o["self_ms_per_render"], 100 * o["share"]]
               for o in prof["torch_ops"]]
    lines += ["### profile: render(method='mesh'), 1 thread, torch operators by self time", "",
              C.table(op_rows, ["op", "calls", "self ms", "% of op time"]), ""]
    fn_rows = [[f["function"], f["calls_per_render"], f["self_ms"], f["cumulative_ms"]]
               for f in prof["functions"]]
    lines += ["### profile: Python functions by cumulative time (cProfile)", "",
              C.table(fn_rows, ["function", "calls", "self ms", "cumulative ms"])]
    return "\n".join(lines)


def main(argv=None) -> int:
    return C.script_main("speed", __doc__, run, report, "fewer repeats (~30 s)", argv)


if __name__ == "__main__":
    raise SystemExit(main())
