"""Every render engine on a CUDA GPU, against the same calls on the CPU.

For each method (``mesh``, ``splat``, ``two_pass``, ``raymarch``; colour shading) and for
``shading="reflect"`` with ``mesh``, and for ``warp_frame``, at 256x256 and 1024x1024 views
(textures of the same size) with batch 1 and 64:

- the median GPU time of the call (``torch.cuda.synchronize`` around each run, after warm-up;
  a time budget per row stops long rows early, the runs are counted);
- the CPU time of the same call (the engine ``reliefops.engines.select`` picks there: the
  compiled kernels where they exist), batch 1 only for the 1024x1024 rows and the ray-march
  (the CPU would take minutes);
- the agreement of the GPU result with the CPU one: coverage IoU, PSNR of the colour over the
  pixels both draw, and the largest relative depth difference there.

Where no CUDA device is present the script says so and measures nothing (no figure is
invented). Run: ``python benchmarks/gpu.py [--quick] [--out PATH]``; writes
``benchmarks/results/gpu.json``.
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

METHODS = ("mesh", "splat", "two_pass", "raymarch")


def _time(fn, device: str, repeats: int, budget_s: float) -> dict:
    def synced():
        out = fn()
        if device == "cuda":
            torch.cuda.synchronize()
        return out

    return C.time_call(synced, repeats=repeats, warmup=1, budget_s=budget_s)


def _agreement(gpu: ro.RenderResult, cpu: ro.RenderResult) -> dict:
    gpu = ro.RenderResult(*(x.cpu() if x is not None else None for x in (
        gpu.color, gpu.depth, gpu.mask, gpu.coords)))
    both = gpu.mask & cpu.mask
    depth = ((gpu.depth - cpu.depth).abs() / cpu.depth)[both]
    return {"iou": C.iou(gpu.mask, cpu.mask), "psnr_db": C.psnr(gpu.color, cpu.color, both),
            "depth_max_relative": float(depth.max()) if depth.numel() else 0.0}


def _calls(size: int, batch: int, device: str):
    """``name -> (call on device)`` for one size and batch."""
    tex = C.bench_texture(size).to(device)
    frame = C.bench_frame().to(device=device)
    azimuths = [35.0 + 300.0 * k / max(batch, 1) for k in range(batch)]
    cam = C.bench_camera(size, azimuth_deg=azimuths).to(device=device)
    env = ro.CubeMap(torch.rand(1, 6, 3, 64, 64, generator=torch.Generator().manual_seed(0))
                     ).to(device)
    calls = {f"render {m}": (lambda m=m: ro.render(tex, frame, cam, method=m))
             for m in METHODS}
    calls["render mesh reflect"] = lambda: ro.render(tex, frame, cam, method="mesh",
                                                     shading="reflect", env=env)
    # An RGB-D frame: the first view's render, re-projected into the others.
    source = ro.render(tex, frame, cam)
    depth = torch.where(source.mask, source.depth, torch.zeros_like(source.depth))
    pose = torch.eye(4, device=device).repeat(batch, 1, 1)
    pose[:, 0, 3] = 0.02
    calls["warp_frame"] = lambda: ro.warp_frame(source.color, depth, cam.K, pose)
    return calls


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    if not torch.cuda.is_available():
        return {"benchmark": "gpu", "quick": quick, "machine": C.machine_info(),
                "cuda": False, "rows": [], "seconds": time.perf_counter() - started}
    sizes = (256,) if quick else (256, 1024)
    batches = (1, 8) if quick else (1, 64)
    rows = []
    for size in sizes:
        for batch in batches:
            gpu_calls = _calls(size, batch, "cuda")
            cpu_batch = batch if size <= 256 else 1
            cpu_calls = _calls(size, cpu_batch, "cpu")
            for name, call in gpu_calls.items():
                gpu_t = _time(call, "cuda", repeats=10, budget_s=10 if quick else 30)
                row = {"call": name, "size": size, "batch": batch,
                       "gpu_median_ms": gpu_t["median_ms"], "gpu_runs": gpu_t["runs"]}
                slow_on_cpu = "raymarch" in name and (size > 256 or batch > 1)
                if not slow_on_cpu:
                    cpu_t = _time(cpu_calls[name], "cpu", repeats=3, budget_s=20)
                    row.update(cpu_batch=cpu_batch, cpu_median_ms=cpu_t["median_ms"])
                    gpu_result, cpu_result = call(), cpu_calls[name]()
                    if cpu_batch != batch:
                        gpu_result = ro.RenderResult(*(x[:1] for x in (
                            gpu_result.color, gpu_result.depth, gpu_result.mask,
                            gpu_result.coords)))
                    row.update(_agreement(gpu_result, cpu_result))
                rows.append(row)
                torch.cuda.empty_cache()
    return {"benchmark": "gpu", "quick": quick, "machine": C.machine_info(), "cuda": True,
            "device": torch.cuda.get_device_name(0), "rows": rows,
            "seconds": time.perf_counter() - started}


def report(result: dict) -> str:
    if not result["cuda"]:
        return ("## reliefops on CUDA: no CUDA device on this machine, nothing measured\n\n"
                + C.machine_line(result["machine"]))
    table = [[r["call"], f"{r['size']}^2", r["batch"], r["gpu_median_ms"],
              r.get("cpu_batch", "-"), r.get("cpu_median_ms", "-"), r.get("iou", "-"),
              r.get("psnr_db", "-"), r.get("depth_max_relative", "-")] for r in result["rows"]]
    return "\n".join([
        f"## reliefops on CUDA ({result['device']}) against the CPU", "",
        C.table(table, ["call", "view", "batch", "GPU ms", "CPU batch", "CPU ms", "IoU",
                        "PSNR dB", "max rel. depth diff"]), "",
        "CPU rows of the 1024^2 views and of the ray-march beyond one 256^2 view are "
        "skipped (minutes); the agreement compares the first view where the CPU ran one.",
        "", C.machine_line(result["machine"])])


def main(argv=None) -> int:
    return C.script_main("gpu", __doc__, run, report, "256^2 only, batch 1 and 8", argv)


if __name__ == "__main__":
    raise SystemExit(main())
