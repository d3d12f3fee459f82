"""The compiled CPU ray-march against its torch reference and against ``mesh``.

The benchmark scene (``_common.bench_texture`` / ``bench_camera``: a 256x256 relief into a
256x256 view, 35 degrees from the normal), ``render(method=...)`` with colour shading:

- **speed**: ``raymarch`` on the compiled engine, paired with ``mesh`` in one process
  (``_common.time_paired``: alternating blocks, the median and quartiles of the rounds'
  ratios), with 1 thread and with 2; the 2-thread time over the 1-thread time of the same
  call (one view: the rays are split over the threads); the torch reference, timed a few
  times (it takes seconds);
- **agreement** of the compiled engine with the torch reference on the same view, in
  float64 and float32: pixels whose coverage differs, the largest texel-coordinate
  difference and the largest relative depth difference over the pixels both draw.

Run: ``python benchmarks/raymarch.py [--quick] [--out PATH]``; writes
``benchmarks/results/raymarch.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402

import reliefops as ro  # noqa: E402
from reliefops import engines  # noqa: E402


def _agreement(dtype: torch.dtype, size: int, view: int) -> dict:
    tex = C.bench_texture(size, dtype=dtype)
    frame = C.bench_frame(dtype=dtype)
    cam = C.bench_camera(view, dtype=dtype)
    with engines.forced("compiled"):
        kernel = ro.visible_surface(tex, frame, cam, method="raymarch")
    with engines.forced("torch"):
        reference = ro.visible_surface(tex, frame, cam, method="raymarch")
    both = kernel["mask"] & reference["mask"]
    coords = (kernel["coords"] - reference["coords"]).abs()[both.expand_as(kernel["coords"])]
    depth = ((kernel["depth"] - reference["depth"]).abs() / reference["depth"])[both]
    return {"dtype": str(dtype).replace("torch.", ""), "pixels": int(both.sum()),
            "mask_differs": int((kernel["mask"] != reference["mask"]).sum()),
            "coords_max_texel": float(coords.max()) if coords.numel() else 0.0,
            "depth_max_relative": float(depth.max()) if depth.numel() else 0.0}


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    size = view = 128 if quick else 256
    tex, frame, cam = C.bench_texture(size), C.bench_frame(), C.bench_camera(view)
    calls = {"mesh": lambda: ro.render(tex, frame, cam, method="mesh"),
             "raymarch (compiled)": lambda: ro.render(tex, frame, cam, method="raymarch")}
    speed = {}
    for count in (1, 2):
        with C.threads(count):
            speed[count] = C.time_paired(calls, "mesh", rounds=8 if quick else 30, block=3,
                                         budget_s=20 if quick else 60)
    with C.threads(1), engines.forced("torch"):
        torch_ms = C.time_call(calls["raymarch (compiled)"], repeats=2 if quick else 3,
                               warmup=1)["median_ms"]
    # 2 threads over 1 for the same call: per round of the 2-thread run against the median
    # 1-thread time (the rounds of different thread counts are not paired).
    scaling = {name: speed[2][name]["median_ms"] / speed[1][name]["median_ms"]
               for name in calls}
    return {"benchmark": "raymarch", "quick": quick, "machine": C.machine_info(),
            "texture": size, "view": view, "speed": {str(k): v for k, v in speed.items()},
            "torch_reference_ms_1_thread": torch_ms, "two_threads_over_one": scaling,
            "agreement": [_agreement(dtype, size, view)
                          for dtype in (torch.float64, torch.float32)],
            "seconds": time.perf_counter() - started}


def report(result: dict) -> str:
    rows = []
    for count, figures in result["speed"].items():
        for name, f in figures.items():
            rows.append([name, count, f["median_ms"], f["ratio_median"], f["ratio_q1"],
                         f["ratio_q3"]])
    rows.append(["raymarch (torch reference)", 1, result["torch_reference_ms_1_thread"],
                 result["torch_reference_ms_1_thread"]
                 / result["speed"]["1"]["mesh"]["median_ms"], "-", "-"])
    agreement = [[a["dtype"], a["pixels"], a["mask_differs"], f"{a['coords_max_texel']:.2e}",
                  f"{a['depth_max_relative']:.2e}"] for a in result["agreement"]]
    scaling = [[name, f"{value:.2f}x"] for name, value in result["two_threads_over_one"].items()]
    return "\n".join([
        f"## raymarch: {result['texture']}^2 texture into a {result['view']}^2 view", "",
        C.table(rows, ["call", "threads", "median ms", "x mesh (paired median)", "q1", "q3"]),
        "", C.table(scaling, ["call", "2 threads / 1 thread (median times)"]), "",
        C.table(agreement, ["dtype", "pixels compared", "coverage differs",
                            "max coords diff (texel)", "max relative depth diff"]), "",
        C.machine_line(result["machine"])])


def main(argv=None) -> int:
    return C.script_main("raymarch", __doc__, run, report, "128^2 texture and view", argv)


if __name__ == "__main__":
    raise SystemExit(main())
