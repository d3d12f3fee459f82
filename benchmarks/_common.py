"""Shared helpers of the benchmark scripts: thread control, warm-up + median timing, machine
information, the standard benchmark scene, PSNR/IoU against a truth, JSON and tables.

Every script in ``benchmarks/`` follows one methodology (see ``benchmarks/README.md``):

* **Threads.** ``threads(1)`` pins torch (intra- and inter-op) and OpenCV to one thread;
  ``threads(None)`` restores the process defaults (torch's default intra-op count, OpenCV's
  default pool).  Both are measured in the same process, on the same inputs.
* **Warm-up and medians.** :func:`time_call` runs the callable ``warmup`` times untimed (first
  calls allocate, fill caches and lazily import), then ``repeats`` timed runs with
  ``time.perf_counter``; the figure reported is the **median**, with min and max kept in the
  JSON.
* **Machine.** :func:`machine_info` records the CPU model, core count, thread defaults and the
  versions of Python, torch, OpenCV, kornia and NumPy into every JSON file.

Each script takes ``--quick`` (fewer repeats, under ~30 s) and writes
``benchmarks/results/<script>.json``; ``benchmarks/run_all.py`` runs them all and merges the
files into ``benchmarks/results/summary.json``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"

# The process defaults, read before any script changes them.
_DEFAULT_TORCH_THREADS = torch.get_num_threads()
_DEFAULT_CV2_THREADS = cv2.getNumThreads()


# -- threads and timing ------------------------------------------------------------------------

@contextlib.contextmanager
def threads(count: int | None) -> Iterator[int]:
    """Run the block with ``count`` threads in torch and OpenCV (``None``: process defaults).

    Yields the torch intra-op thread count in force.  The previous settings are restored on
    exit.  (torch's inter-op pool cannot be resized once used, so only the intra-op count,
    which is what CPU kernels parallelise over, is changed.)
    """
    before_torch, before_cv2 = torch.get_num_threads(), cv2.getNumThreads()
    torch_count = _DEFAULT_TORCH_THREADS if count is None else int(count)
    # cv2.setNumThreads(-1) resets OpenCV to its default pool.
    cv2.setNumThreads(-1 if count is None else int(count))
    torch.set_num_threads(torch_count)
    try:
        yield torch_count
    finally:
        torch.set_num_threads(before_torch)
        cv2.setNumThreads(before_cv2)


def thread_label(count: int | None) -> str:
    """``"1"`` or ``"default (N)"`` for the tables."""
    return "1" if count == 1 else f"default ({_DEFAULT_TORCH_THREADS})"


def time_call(fn: Callable[[], Any], repeats: int = 20, warmup: int = 3,
              budget_s: float | None = None) -> dict[str, float]:
    """Median wall time of ``fn()`` in milliseconds, after ``warmup`` untimed calls.

    Args:
        fn: the work, called with no arguments.
        repeats: timed runs (at least 1).
        warmup: untimed runs before timing.
        budget_s: optional time budget for the timed runs: stop early once it is spent (after
            at least one run) so slow baselines stay bounded; a first warm-up call longer
            than a quarter of it is the only warm-up.

    Returns:
        ``{"median_ms", "min_ms", "max_ms", "runs"}``.
    """
    start_all = time.perf_counter()
    for done in range(max(0, warmup)):
        fn()
        # A slow call warms up once: further warm-ups would only spend the budget.
        if budget_s is not None and done == 0 and time.perf_counter() - start_all > budget_s / 4:
            break
    samples: list[float] = []
    start_all = time.perf_counter()
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
        spent = time.perf_counter() - start_all
        if budget_s is not None and spent > budget_s:
            break
    return {"median_ms": statistics.median(samples), "min_ms": min(samples),
            "max_ms": max(samples), "runs": len(samples)}



def time_paired(calls: dict[str, Callable[[], Any]], reference: str, rounds: int = 100,
                warmup: int = 3, budget_s: float | None = None, block: int = 10
                ) -> dict[str, dict[str, float]]:
    """Paired timing in alternating blocks: every round runs each call in turn, once
    untimed and then ``block`` times timed, and divides each call's block median by the
    ``reference``'s of the same round.

    On a shared machine whose speed drifts by up to 2x over seconds (seen here), the medians
    of separately timed rows compare different moments; a ratio within one round compares
    the same moment (a fraction of a second), and the median of those ratios is what a
    target is judged on.  Blocks rather than single calls: a call timed straight after the
    other's also pays for the caches and allocator state the other left (see
    ``benchmarks/README.md``); the untimed call and the block keep each call as warm as in a
    row of its own.

    Args:
        calls: name -> callable, the reference among them.
        reference: the name of the peer every ratio is taken to.
        rounds: timed rounds (at least 1).
        warmup: untimed rounds before.
        budget_s: optional time budget for the timed rounds (stops after at least 3).
        block: timed runs of each call per round (at least 1).

    Returns:
        per name ``{"median_ms", "min_ms", "runs", "ratio_median", "ratio_q1", "ratio_q3",
        "ratio_of_minima"}`` (times over all timed runs; ratios per round, see
        :func:`paired_ratios`).
    """
    if reference not in calls:
        raise ValueError(f"time_paired: reference {reference!r} is not one of the calls "
                         f"{sorted(calls)}")
    for _ in range(max(0, warmup)):
        for fn in calls.values():
            fn()
    block = max(1, int(block))
    samples: dict[str, list[float]] = {name: [] for name in calls}
    per_round: dict[str, list[float]] = {name: [] for name in calls}
    start_all = time.perf_counter()
    for done in range(max(1, rounds)):
        for name, fn in calls.items():
            fn()  # back to this call's own working set
            times = []
            for _ in range(block):
                start = time.perf_counter()
                fn()
                times.append((time.perf_counter() - start) * 1e3)
            samples[name] += times
            per_round[name].append(statistics.median(times))
        if budget_s is not None and done >= 2 and time.perf_counter() - start_all > budget_s:
            break
    return {name: {"median_ms": statistics.median(samples[name]), "min_ms": min(samples[name]),
                   "runs": len(samples[name]), "rounds": len(per_round[name]),
                   **paired_ratios(per_round[name], per_round[reference]),
                   "ratio_of_minima": min(samples[name]) / min(samples[reference])}
            for name in calls}


def paired_ratios(times: Sequence[float], reference: Sequence[float]) -> dict[str, float]:
    """Ratios of paired samples (the same round's): their median and quartiles (linear
    interpolation between order statistics, ``statistics.quantiles(method="inclusive")``)."""
    if len(times) != len(reference) or not times:
        raise ValueError(f"paired_ratios: expected two equally long, non-empty sequences, "
                         f"but got {len(times)} and {len(reference)} samples")
    ratios = [t / r for t, r in zip(times, reference, strict=True)]
    q1, _, q3 = (statistics.quantiles(ratios, n=4, method="inclusive") if len(ratios) > 1
                 else (ratios[0],) * 3)
    return {"ratio_median": statistics.median(ratios), "ratio_q1": q1, "ratio_q3": q3}


# -- machine -----------------------------------------------------------------------------------

def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    import kornia

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        affinity = os.cpu_count()
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # not on Unix
        load = None
    return {
        "cpu": _cpu_model(),
        # Other processes' load when the figures were taken (1, 5, 15 min averages): on a
        # shared machine with load above its core count, timings are inflated and the
        # threaded ones stall (a descheduled worker holds up every parallel region).
        "load_average": load,
        "logical_cores": os.cpu_count(),
        "usable_cores": affinity,
        "torch_default_threads": _DEFAULT_TORCH_THREADS,
        "opencv_default_threads": _DEFAULT_CV2_THREADS,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "opencv": cv2.__version__,
        "kornia": kornia.__version__,
        "numpy": np.__version__,
    }


def machine_line(info: dict[str, Any] | None = None) -> str:
    info = info or machine_info()
    load = info.get("load_average")
    load_text = f", load average {load[0]:.1f}" if load else ""
    return (f"{info['cpu']}, {info['usable_cores']} usable cores{load_text}; python "
            f"{info['python']}, torch {info['torch']}, opencv {info['opencv']}, kornia "
            f"{info['kornia']}")


# -- the standard benchmark scene ------------------------------------------------------------

def bench_texture(size: int | tuple[int, int] = 256, dtype=torch.float32):
    """The benchmark's relief texture: a textured height field with smooth bumps, a sharp-
    walled plateau and a thin pillar, and a colour pattern with detail at several scales
    (smooth gradients, stripes, a checker), so PSNR reflects geometry, not noise.

    Deterministic (no random numbers).  Returns a ``ReliefTexture`` of batch 1.
    """
    import reliefops as ro

    height, width = (size, size) if isinstance(size, int) else size
    v, u = torch.meshgrid((torch.arange(height, dtype=torch.float64) + 0.5) / height,
                          (torch.arange(width, dtype=torch.float64) + 0.5) / width,
                          indexing="ij")
    bumps = 0.25 + 0.15 * torch.sin(2 * math.pi * 2 * u) * torch.cos(2 * math.pi * 1.5 * v)
    plateau = ((u - 0.68).abs() < 0.14) & ((v - 0.32).abs() < 0.12)
    pillar = (u - 0.3) ** 2 + (v - 0.7) ** 2 < 0.045 ** 2
    disp = torch.where(plateau, torch.full_like(u, 0.7), bumps)
    disp = torch.where(pillar, torch.full_like(u, 0.95), disp).clamp(0, 1)
    checker = ((torch.floor(u * 8) + torch.floor(v * 8)) % 2)
    stripes = 0.5 + 0.5 * torch.sin(2 * math.pi * 12 * (u + 0.5 * v))
    red = 0.25 + 0.5 * u + 0.2 * checker
    green = 0.2 + 0.5 * v * stripes + 0.1 * checker
    blue = 0.3 + 0.4 * (1 - u) * (1 - v) + 0.25 * disp
    color = torch.stack([red, green, blue]).clamp(0, 1)
    return ro.ReliefTexture(color[None].to(dtype), disp[None, None].to(dtype))


def bench_frame(dtype=torch.float32):
    """A unit quad at the world origin (z = 0 plane), relief rising 0.2 toward -z."""
    import reliefops as ro

    return ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0), height_scale=0.2)


def bench_intrinsics(view: int = 256, distance: float = 1.6, fill: float = 0.75,
                     dtype=torch.float32) -> torch.Tensor:
    """``K`` for a ``view x view`` image in which the unit quad seen head-on from
    ``distance`` spans ``fill`` of the width (so an oblique view at that distance stays in
    the image and sees about one texel of a 256 texture per pixel)."""
    focal = fill * view * distance
    centre = (view - 1) / 2
    return torch.tensor([[focal, 0, centre], [0, focal, centre], [0, 0, 1]], dtype=dtype)


def orbit_eye(azimuth_deg: float, tilt_deg: float, distance: float = 1.6) -> list[float]:
    """Camera centre at ``tilt`` degrees from the quad's normal (-z), ``azimuth`` around it."""
    az, tilt = math.radians(azimuth_deg), math.radians(tilt_deg)
    return [distance * math.sin(tilt) * math.cos(az), distance * math.sin(tilt) * math.sin(az),
            -distance * math.cos(tilt)]


def bench_camera(view: int = 256, azimuth_deg: float | Sequence[float] = 35.0,
                 tilt_deg: float = 40.0, distance: float = 1.6, dtype=torch.float32):
    """The typical oblique view: ``tilt`` from the normal, looking at the quad's centre.

    ``azimuth_deg`` may be a sequence: a batched camera, one view per azimuth.
    """
    import reliefops as ro

    azimuths = [azimuth_deg] if isinstance(azimuth_deg, (int, float)) else list(azimuth_deg)
    eyes = torch.tensor([orbit_eye(a, tilt_deg, distance) for a in azimuths], dtype=dtype)
    K = bench_intrinsics(view, distance, dtype=dtype)
    return ro.Camera.look_at(eyes, torch.zeros(3, dtype=dtype),
                             torch.tensor([0.0, -1.0, 0.0], dtype=dtype), K, (view, view))


def head_on_camera(view: int = 256, fill: float = 0.98, dtype=torch.float32):
    """The reference camera straight above the quad's centre, with the same ``K`` as
    :func:`bench_camera` (``cv2.warpFrame`` takes one camera matrix for both frames), placed
    so the base quad spans ``fill`` of the image: one pixel per texel at 256, the RGB-D frame
    the warp peers start from."""
    focal = float(bench_intrinsics(view, dtype=torch.float64)[0, 0])
    distance = focal / (fill * view)
    import reliefops as ro

    eye = torch.tensor([0.0, 0.0, -distance], dtype=dtype)
    return ro.Camera.look_at(eye, torch.zeros(3, dtype=dtype),
                             torch.tensor([0.0, -1.0, 0.0], dtype=dtype),
                             bench_intrinsics(view, dtype=dtype), (view, view))


def import_groundtruth():
    """``tests/groundtruth.py``'s ray-marcher module, or None if it is not there."""
    tests = str(ROOT / "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)
    try:
        import groundtruth
    except ImportError:
        return None
    return groundtruth


def cached_truth(tex, frame, cam, groundtruth=None):
    """``groundtruth.raymarch(tex, frame, cam)``, cached on disk.

    The ray-marcher is exact but slow at 256x256 (seconds to tens of seconds on a loaded
    2-core machine); its result depends only on its own source and the inputs, so it is
    stored under ``$TMPDIR/reliefops-bench/<sha1 of both>.pt`` and reused by later runs.
    Returns None when ``tests/groundtruth.py`` is not there.
    """
    import dataclasses
    import hashlib
    import tempfile

    groundtruth = groundtruth or import_groundtruth()
    if groundtruth is None:
        return None
    digest = hashlib.sha1(Path(groundtruth.__file__).read_bytes())
    tensors = [tex.color, tex.displacement, frame.origin, frame.u_axis, frame.v_axis,
               frame.height, cam.K, cam.R, cam.t]
    if tex.mask is not None:
        tensors.append(tex.mask)
    for tensor in tensors:
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        digest.update(str(tuple(tensor.shape)).encode())
    digest.update(str(tuple(cam.size)).encode())
    path = Path(tempfile.gettempdir()) / "reliefops-bench" / f"{digest.hexdigest()}.pt"
    if path.exists():
        try:
            return groundtruth.Truth(**torch.load(path))
        except Exception:  # a stale or truncated cache file: recompute
            pass
    truth = groundtruth.raymarch(tex, frame, cam)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save({f.name: getattr(truth, f.name) for f in dataclasses.fields(truth)}, tmp)
    tmp.replace(path)
    return truth


# -- quality -----------------------------------------------------------------------------------

def psnr(color: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> float:
    """PSNR (dB, peak 1) of ``color`` against ``truth`` over the pixels of ``mask``
    (``(B, 1, h, w)``, both covering), NaN if ``mask`` is empty, +inf if exact."""
    mask = mask.expand_as(color)
    if not bool(mask.any()):
        return float("nan")
    err = (color.double() - truth.double())[mask]
    mse = float((err ** 2).mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


def iou(mask: torch.Tensor, truth: torch.Tensor) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    union = int((mask | truth).sum())
    return 1.0 if union == 0 else int((mask & truth).sum()) / union


# -- output ------------------------------------------------------------------------------------

def fmt(value: Any, digits: int = 2) -> str:
    """Table cell: floats rounded, None/NaN as ``n/a``."""
    if value is None:
        return "n/a"
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        if math.isinf(value):
            return "inf"
        return f"{value:.{digits}f}"
    return str(value)


def table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> str:
    """A GitHub-markdown table (pastes into the README as is)."""
    cells = [[str(h) for h in header]] + [[fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |"
             for r in cells]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and (math.isnan(value) or math.isinf(value)):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return _jsonable(value.item())
    return value


def write_json(name: str, payload: dict[str, Any], path: str | Path | None = None) -> Path:
    """Write ``payload`` (NaN -> null, inf -> "inf") to ``results/<name>.json`` or ``path``,
    atomically (temp file then rename)."""
    target = Path(path) if path is not None else RESULTS / f"{name}.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(target.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(payload), indent=2) + "\n")
    tmp.replace(target)
    return target


def script_main(name: str, doc: str, run: Callable[..., dict], report: Callable[[dict], str],
                quick_help: str, argv: Sequence[str] | None = None) -> int:
    """The command line of a benchmark whose ``run(quick=...)`` returns its JSON payload
    (with ``"seconds"``) and ``report(payload)`` its tables: parse ``--quick`` / ``--out``,
    print the tables, write ``results/<name>.json``."""
    import argparse

    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--out", default=None, help=f"JSON path (default results/{name}.json)")
    args = parser.parse_args(argv)
    result = run(quick=args.quick)
    print(report(result))
    path = write_json(name, result, args.out)
    print(f"\nwrote {path} in {result['seconds']:.1f} s")
    return 0
