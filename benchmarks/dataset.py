"""``reliefops dataset``: throughput, worker speed-up, peak memory and the cost of writing files.

One seeded procedural relief texture, random views of 256x256 pixels (``--quick``: 96x96),
rendered with ``method="mesh"``, colour shading, and written as colour PNG and EXR
(``outputs = ["png", "exr"]``), ``--batch 8``.  Every measurement runs in a fresh Python
process (``python benchmarks/dataset.py --child ...``), so each peak RSS is that run's own
high-water mark and no run inherits another's caches or pool:

- **views/s with 1 and 2 workers** (``run_dataset(workers=1)`` renders in the calling
  process; ``workers=2`` spawns a pool): wall time of the whole ``run_dataset`` call, so it
  includes planning, the manifest and, with 2 workers, the pool's start-up (each spawned
  worker imports torch and reliefops, a second or two); the speed-up is the 2-worker rate
  over the 1-worker rate on the same spec.  Since the pool's start-up dominates a short
  run, the 2-worker *marginal* rate is given too: the views the large spec has beyond the
  small one over the extra seconds it took (start-up cancels), and the speed-up by it; and
  the large spec runs with 1 and 2 workers too, whose whole-run ratio is what a user making
  a dataset at scale sees.
- **Ray** (where the ``ray`` extra is installed): the same small and large specs through
  ``run_dataset(ray_address="local")``, a local Ray instance started by the call (its
  start-up included, as the pool's is in the local rows).
- **peak RSS** (``resource.getrusage``: ``RUSAGE_SELF`` for the main process,
  ``RUSAGE_CHILDREN`` for the largest reaped worker) of a 2-worker run of a large spec
  (2,000 views; ``--quick``: 200) against a small one (200; ``--quick``: 50).  The dataset
  command keeps a bounded window of batches in flight, so neither figure should grow with
  the view count; the plan itself (one small record per view) is the only part that does.
- **write overhead**: the same views rendered in-process with ``ro.render`` (same batches,
  same textures, one thread, nothing written) against ``run_dataset(workers=1)`` with its
  outputs; the overhead is ``dataset / render-only - 1``.

Run: ``python benchmarks/dataset.py [--quick] [--out PATH]``; writes
``benchmarks/results/dataset.json``.  On the 2-core development machine the full run takes
about 2-3 minutes (the 2,000-view run is most of it; over the contract's ~2 minutes when the
machine is busy), ``--quick`` 30-45 s (the pool's start-up, twice, is most of it).
"""

from __future__ import annotations

import importlib.util
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402

import reliefops as ro  # noqa: E402
from reliefops.app import dataset as D  # noqa: E402

BATCH = 8
FULL = {"size": 256, "small": 200, "large": 2000}
QUICK = {"size": 96, "small": 50, "large": 200}

SPEC = """\
[render]
method = "mesh"
shading = "color"

[dataset]
seed = 7
shard_size = 256
outputs = ["png", "exr"]

[dataset.textures]
procedural = {{ count = 1, seed = 0, size = 128 }}

[[dataset.views]]
name = "band"
kind = "random"
count = {count}
size = [{size}, {size}]
distance = [1.8, 2.6]
elevation_deg = [30, 85]
azimuth_deg = [0, 360]
fov_deg = [35, 50]
"""


def write_spec(folder: Path, count: int, size: int) -> Path:
    """A dataset spec of ``count`` random ``size x size`` views of one texture."""
    path = folder / f"spec_{count}_{size}.toml"
    path.write_text(SPEC.format(count=count, size=size))
    return path


def _peak_mib(who: int) -> float:
    # Linux reports ru_maxrss in KiB.
    return resource.getrusage(who).ru_maxrss / 1024


def render_only(spec_path: Path) -> int:
    """Render every view of the spec with ``ro.render`` in this process, in the dataset's
    batches, writing nothing; returns the number of views."""
    spec = D.parse_dataset(spec_path)
    views = D.plan_views(spec)
    dtype = torch.float32
    loaded: dict[int, tuple] = {}
    for group in D.batches(views, BATCH):
        index = group[0].texture
        if index not in loaded:
            loaded[index] = D.load_texture(spec, index)
        tex, frame = loaded[index]

        def stack(key, group=group):
            return torch.tensor([getattr(v, key) for v in group], dtype=dtype)

        cam = ro.Camera(stack("K"), stack("R"), stack("t"), group[0].size)
        ro.render(tex, frame, cam, method="mesh")
    return len(views)


def child(argv: list[str]) -> int:
    """One measurement in this fresh process; prints its figures as one JSON line."""
    mode, spec_path, workers = argv[0], Path(argv[1]), int(argv[2])
    torch.set_num_threads(1)  # as the dataset command's workers
    started = time.perf_counter()
    if mode == "render":
        views = render_only(spec_path)
    else:
        with tempfile.TemporaryDirectory(prefix="reliefops-bench-dataset-") as out:
            summary = D.run_dataset(spec_path, out, workers=workers, batch=BATCH,
                                    progress=False,
                                    ray_address="local" if mode == "ray" else None)
            views = summary.rendered
    seconds = time.perf_counter() - started
    print(json.dumps({"mode": mode, "workers": workers, "views": views, "seconds": seconds,
                      "views_per_s": views / seconds,
                      "rss_main_mib": _peak_mib(resource.RUSAGE_SELF),
                      "rss_workers_mib": _peak_mib(resource.RUSAGE_CHILDREN)}))
    return 0


def measure(mode: str, spec_path: Path, workers: int) -> dict:
    """Run :func:`child` in a fresh interpreter and return its figures."""
    done = subprocess.run([sys.executable, __file__, "--child", mode, str(spec_path),
                           str(workers)], check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    plan = QUICK if quick else FULL
    with tempfile.TemporaryDirectory(prefix="reliefops-bench-dataset-") as folder:
        small = write_spec(Path(folder), plan["small"], plan["size"])
        large = write_spec(Path(folder), plan["large"], plan["size"])
        # A first untimed run: numba compiles its kernels into its cache once, here (a cold
        # cache would otherwise land on the first timed row).
        measure("render", write_spec(Path(folder), 1, 16), 1)
        runs = {"render_only_small": measure("render", small, 1),
                "workers1_small": measure("dataset", small, 1),
                "workers2_small": measure("dataset", small, 2),
                "workers1_large": measure("dataset", large, 1),
                "workers2_large": measure("dataset", large, 2)}
        if importlib.util.find_spec("ray") is not None:
            # A local Ray instance started by run_dataset (its start-up included, as the
            # pool's is in the local rows); on a cluster the shards spread over its nodes.
            runs["ray_small"] = measure("ray", small, 2)
            runs["ray_large"] = measure("ray", large, 2)
    w1, w2 = runs["workers1_small"], runs["workers2_small"]
    big = runs["workers2_large"]
    extra = big["seconds"] - w2["seconds"]
    # Start-up varies by seconds from run to run on a busy machine: the marginal rate means
    # something only when the extra views took most of the large run (n/a otherwise).
    marginal = ((big["views"] - w2["views"]) / extra if extra > 0.5 * big["seconds"]
                else float("nan"))
    return {"benchmark": "dataset", "quick": quick, "machine": C.machine_info(),
            "view": [plan["size"], plan["size"]], "views_small": plan["small"],
            "views_large": plan["large"], "batch": BATCH, "outputs": ["png", "exr"],
            "method": "mesh", "threads_per_process": 1, "runs": runs,
            "speedup_2_over_1": w2["views_per_s"] / w1["views_per_s"],
            "speedup_2_over_1_large": (big["views_per_s"]
                                       / runs["workers1_large"]["views_per_s"]),
            "marginal_views_per_s_2": marginal,
            "speedup_2_over_1_marginal": marginal / w1["views_per_s"],
            "write_overhead": w1["seconds"] / runs["render_only_small"]["seconds"] - 1,
            "rss_growth_main": runs["workers2_large"]["rss_main_mib"] / w2["rss_main_mib"],
            "rss_growth_workers": (runs["workers2_large"]["rss_workers_mib"]
                                   / w2["rss_workers_mib"]),
            "seconds": time.perf_counter() - started}


def _times(value: float) -> str:
    return "n/a" if value != value else f"{value:.2f}x"  # NaN: the marginal rate was n/a


def report(result: dict) -> str:
    size = f"{result['view'][0]}x{result['view'][1]}"
    runs = result["runs"]
    labels = {"render_only_small": "ro.render only, in-process (nothing written)",
              "workers1_small": "dataset --workers 1 (png + exr)",
              "workers2_small": "dataset --workers 2 (png + exr)",
              "workers1_large": "dataset --workers 1 (png + exr)",
              "workers2_large": "dataset --workers 2 (png + exr)",
              "ray_small": "dataset --ray (local Ray, png + exr)",
              "ray_large": "dataset --ray (local Ray, png + exr)"}
    rows = [[labels[k], r["views"], r["seconds"], r["views_per_s"], r["rss_main_mib"],
             r["rss_workers_mib"] if r["workers"] > 1 and r["mode"] != "ray" else "-"]
            for k, r in runs.items()]
    note = (" (--quick: fewer, smaller views than the full run's 200 / 2,000 at 256x256)"
            if result["quick"] else "")
    lines = [f"## reliefops dataset: {size} views, colour PNG + EXR, mesh, batch "
             f"{result['batch']}, 1 thread per process{note}", "",
             C.table(rows, ["run", "views", "seconds", "views/s", "peak RSS main MiB",
                            "peak RSS worker MiB"]), "",
             C.table([["speed-up, 2 workers over 1 (whole runs, small spec)",
                       f"{result['speedup_2_over_1']:.2f}x"],
                      [f"speed-up, 2 workers over 1 (whole runs, {result['views_large']} "
                       f"views)", f"{result['speedup_2_over_1_large']:.2f}x"],
                      ["2 workers, marginal views/s (large - small, start-up cancels)",
                       C.fmt(result["marginal_views_per_s_2"])],
                      ["speed-up, 2 workers (marginal) over 1",
                       _times(result["speedup_2_over_1_marginal"])],
                      ["write overhead (dataset --workers 1 over render only)",
                       f"{100 * result['write_overhead']:+.0f} %"],
                      [f"peak RSS main, {result['views_large']} over "
                       f"{result['views_small']} views", f"{result['rss_growth_main']:.2f}x"],
                      [f"peak RSS worker, {result['views_large']} over "
                       f"{result['views_small']} views",
                       f"{result['rss_growth_workers']:.2f}x"]],
                     ["figure", "value"]), "",
             "Seconds are the whole run_dataset call (worker start-up included); each row is "
             "a fresh process. The dataset rows also compute view-space normals for each "
             "view (part of the overhead).", "", C.machine_line(result["machine"])]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--child"]:
        return child(argv[1:])
    return C.script_main("dataset", __doc__, run, report,
                         "200 vs 50 views of 96x96 (~30-45 s)", argv)


if __name__ == "__main__":
    raise SystemExit(main())
