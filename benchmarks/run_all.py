"""Run every benchmark script and merge their results: one command, one JSON, all tables.

    python benchmarks/run_all.py [--quick] [--only speed fidelity ...]

Runs, each in its own process (so thread settings and imports never leak between scripts),
``speed.py``, ``fidelity.py``, ``seed_table.py``, ``objects.py`` and any other
``benchmarks/*.py`` script not starting with ``_`` (helpers) or named ``run_all.py``; each
script prints its tables and writes ``benchmarks/results/<script>.json``.  The results are
merged into ``benchmarks/results/summary.json`` (``summary_quick.json`` with ``--quick``,
which also puts every script's previous full ``<script>.json`` back afterwards)::

    {"machine": {...}, "quick": bool, "scripts": {"speed": {"status": "ok", "seconds": 12.3,
     "results": {...the script's JSON...}}, "fidelity": {"status": "missing"}, ...}}

``status`` is ``ok``, ``failed`` (non-zero exit; the tail of its stderr is kept),
``missing`` (no such script yet) or ``no-json`` (ran but wrote no results).  The exit code is
non-zero when any script that exists failed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _common as C  # noqa: E402

# The scripts in their documented order; other non-helper scripts found are run after them.
KNOWN = ("speed", "splat_budget", "fidelity", "seed_table", "objects")
# Tools beside the benchmarks, run by hand with their own arguments (kernel_profile needs
# Linux perf and names the call to profile): never run here.
TOOLS = ("kernel_profile",)


def discover() -> list[str]:
    found = sorted(p.stem for p in HERE.glob("*.py")
                   if not p.stem.startswith("_") and p.stem not in ("run_all", *TOOLS))
    return list(KNOWN) + [name for name in found if name not in KNOWN]


def run_script(name: str, quick: bool, timeout_s: float) -> dict:
    script = HERE / f"{name}.py"
    if not script.exists():
        return {"status": "missing"}
    result_path = C.RESULTS / f"{name}.json"
    before = result_path.stat().st_mtime if result_path.exists() else None
    # A --quick run must not replace the full results kept in results/ (they are what the
    # README quotes): its figures go to summary_quick.json only, the file is put back.
    kept = result_path.read_bytes() if (quick and result_path.exists()) else None
    try:
        return _run(name, script, result_path, before, quick, timeout_s)
    finally:
        if kept is not None:
            result_path.write_bytes(kept)


def _run(name, script, result_path, before, quick, timeout_s) -> dict:
    command = [sys.executable, str(script)] + (["--quick"] if quick else [])
    print(f"\n===== {name}: {' '.join(command[1:])} =====", flush=True)
    started = time.perf_counter()
    try:
        # stdout streams straight through (the script's tables); stderr is kept for the JSON.
        proc = subprocess.run(command, cwd=str(C.ROOT), stderr=subprocess.PIPE, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": "failed", "seconds": time.perf_counter() - started,
                "error": f"timed out after {timeout_s:.0f} s"}
    seconds = time.perf_counter() - started
    if proc.stderr:
        sys.stderr.write(proc.stderr)
    if proc.returncode != 0:
        return {"status": "failed", "seconds": seconds, "returncode": proc.returncode,
                "error": proc.stderr[-2000:]}
    fresh = result_path.exists() and (before is None or result_path.stat().st_mtime > before)
    if not fresh:
        return {"status": "no-json", "seconds": seconds,
                "error": f"{name}.py wrote no new {result_path.relative_to(C.ROOT)}"}
    return {"status": "ok", "seconds": seconds, "results": json.loads(result_path.read_text())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Run every benchmark and merge the JSON.")
    parser.add_argument("--quick", action="store_true",
                        help="pass --quick to every script (about 30 s each)")
    parser.add_argument("--only", nargs="+", metavar="NAME",
                        help="run only these scripts (names without .py)")
    parser.add_argument("--timeout", type=float, default=None,
                        help="seconds per script (default 120 with --quick, else 600)")
    args = parser.parse_args(argv)
    names = args.only or discover()
    timeout_s = args.timeout or (120.0 if args.quick else 600.0)
    started = time.perf_counter()
    scripts = {name: run_script(name, args.quick, timeout_s) for name in names}
    summary = {"benchmark": "summary", "quick": args.quick, "machine": C.machine_info(),
               "seconds": time.perf_counter() - started, "scripts": scripts}
    path = C.write_json("summary_quick" if args.quick else "summary", summary)
    rows = [[name, info["status"], info.get("seconds"),
             (info.get("error") or "").strip().splitlines()[-1][:80] if info.get("error")
             else ""] for name, info in scripts.items()]
    print("\n## benchmarks run\n")
    print(C.table(rows, ["script", "status", "seconds", "error"]))
    print(f"\n{C.machine_line(summary['machine'])}\nwrote {path}")
    return 1 if any(info["status"] in ("failed", "no-json") for info in scripts.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
