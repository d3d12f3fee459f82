"""What refusing an oversized request costs: time and peak memory above the baseline.

Issue 14 asks that a request past the memory budget (:mod:`reliefops.budget`) is refused in
under 50 ms and under 100 MB of RSS above the process's baseline.  Each case runs in its own
process (a clean peak): imports and inputs first, then the baseline RSS is read and the
kernel's peak-RSS counter reset (``/proc/self/clear_refs``, value 5; where that is refused the
peak since start is used, which can only over-state the cost), then the oversized call is
made ``repeats`` times, each raising ``ReliefValueError``; the table gives the median and the
worst time and the peak RSS above the baseline.

Cases: ``render`` at 100000 x 100000 and at 20000 x 20000 (the sizes of the issue), a
``two_pass`` render with ``margin=10**6``, a 2000-view batch at 4096 x 4096, ``warp_frame``
to 100000 x 100000, ``object_from_sdf`` at resolution 100000, and the CLI's ``demo --size
100000`` and a scene with ``size = [100000, 100000]`` (``main(argv)`` in process, exit 2).

Run: ``python benchmarks/budget.py [--quick] [--out PATH]``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402

CASES = ("render_100000", "render_20000", "two_pass_margin_1e6", "batch_2000_views_4096",
         "warp_frame_100000", "object_resolution_100000", "cli_demo_size_100000",
         "cli_scene_size_100000")
TIME_LIMIT_MS = 50.0
RSS_LIMIT_MB = 100.0


def _status_kib(key: str) -> int:
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as refs:
            refs.write("5")
        return True
    except OSError:
        return False


def _case(name: str):
    """The oversized call of case ``name`` (inputs built here, before the baseline)."""
    import torch

    import reliefops as ro
    from reliefops.app.cli import main
    from reliefops.app.demo import demo_frame, demo_texture, orbit_cameras

    tex, frame = demo_texture(128), demo_frame()
    K = torch.tensor([[50.0, 0, 50], [0, 50.0, 50], [0, 0, 1]])
    if name == "render_100000":
        cam = ro.Camera(K, torch.eye(3), torch.tensor([0.0, 0, 2]), (100000, 100000))
        return lambda: ro.render(tex, frame, cam)
    if name == "render_20000":
        cam = ro.Camera(K, torch.eye(3), torch.tensor([0.0, 0, 2]), (20000, 20000))
        return lambda: ro.render(tex, frame, cam, shading="lambert",
                                 lights=ro.DirectionalLight(torch.tensor([0.0, 0, -1]),
                                                            torch.ones(3)))
    if name == "two_pass_margin_1e6":
        cam = orbit_cameras(1, 2.2, 35.0, (64, 64))
        return lambda: ro.render(tex, frame, cam, method="two_pass", margin=10**6)
    if name == "batch_2000_views_4096":
        cam = orbit_cameras(2000, 2.2, 35.0, (4096, 4096))
        return lambda: ro.render(tex, frame, cam)
    if name == "warp_frame_100000":
        color, depth = torch.rand(1, 3, 64, 64), torch.full((1, 1, 64, 64), 2.0)
        return lambda: ro.warp_frame(color, depth, K, torch.eye(4), size=(100000, 100000))
    if name == "object_resolution_100000":
        return lambda: ro.object_from_sdf(lambda p: p.norm(dim=1) - 0.5, torch.zeros(3),
                                          torch.ones(3), resolution=100000)
    folder = Path(tempfile.mkdtemp())
    if name == "cli_demo_size_100000":
        argv = ["demo", "--size", "100000", "--quiet", "--out", str(folder / "demo")]
    else:
        scene = folder / "s.toml"
        scene.write_text('[[object]]\nbuiltin = "demo"\n[[camera]]\nsize = [100000, 100000]\n'
                         'fov_deg = 50\neye = [0, 0, -3]\n')
        argv = ["render", str(scene), "--quiet", "--out", str(folder / "out")]

    def cli():
        import contextlib
        import io

        with contextlib.redirect_stderr(io.StringIO()):
            status = main(argv)
        if status != 2:
            raise RuntimeError(f"exit status {status}, not 2")
        raise ro.ReliefValueError("refused")  # the CLI's refusal, as the others'
    return cli


def child(name: str, repeats: int) -> dict:
    """Run case ``name`` in this process; print its measurement as JSON."""
    import reliefops as ro

    call = _case(name)
    baseline_kib = _status_kib("VmRSS")
    exact = _reset_peak()
    times = []
    message = ""
    for _ in range(repeats):
        start = time.perf_counter()
        try:
            call()
        except ro.ReliefValueError as err:
            message = str(err)
        else:
            raise RuntimeError(f"{name}: not refused")
        times.append((time.perf_counter() - start) * 1e3)
    peak_kib = _status_kib("VmHWM")
    return {"case": name, "median_ms": statistics.median(times), "max_ms": max(times),
            "repeats": repeats, "baseline_rss_mb": baseline_kib / 1024,
            "peak_above_baseline_mb": max(peak_kib - baseline_kib, 0) / 1024,
            "peak_reset": exact, "message": message[:300]}


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    repeats = 5 if quick else 20
    rows = []
    for name in CASES:
        proc = subprocess.run([sys.executable, __file__, "--case", name, "--repeats",
                               str(repeats)], capture_output=True, text=True, timeout=600,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"})
        if proc.returncode != 0:
            raise RuntimeError(f"{name} failed: {proc.stderr[-2000:]}")
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    ok = all(r["max_ms"] < TIME_LIMIT_MS and r["peak_above_baseline_mb"] < RSS_LIMIT_MB
             for r in rows)
    return {"machine": C.machine_info(), "quick": quick, "cases": rows,
            "limits": {"time_ms": TIME_LIMIT_MS, "rss_mb": RSS_LIMIT_MB}, "all_within": ok,
            "seconds": time.perf_counter() - started}


def report(result: dict) -> str:
    rows = [[r["case"], C.fmt(r["median_ms"], 2), C.fmt(r["max_ms"], 2),
             C.fmt(r["peak_above_baseline_mb"], 1), "yes" if r["peak_reset"] else "no"]
            for r in result["cases"]]
    verdict = ("all within" if result["all_within"] else "NOT all within") + (
        f" {TIME_LIMIT_MS:.0f} ms and {RSS_LIMIT_MB:.0f} MB")
    return "\n".join([
        "Refusing an oversized request (each case in its own process; "
        f"{result['cases'][0]['repeats']} calls)", C.machine_line(result["machine"]), "",
        C.table(rows, ["case", "median ms", "max ms", "peak RSS above baseline MB",
                       "peak reset"]), "", verdict])


if __name__ == "__main__":
    if "--case" in sys.argv:
        case = sys.argv[sys.argv.index("--case") + 1]
        count = int(sys.argv[sys.argv.index("--repeats") + 1])
        print(json.dumps(child(case, count)))
        sys.exit(0)
    sys.exit(C.script_main("budget", __doc__, run, report,
                           "5 calls per case instead of 20"))
