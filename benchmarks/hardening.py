"""Hardening (issue 14): the fuzz generators of ``tests/fuzz`` at larger counts, and the table
the issue asks for: per category, the cases tried, how many ended clean (a documented
``ReliefValueError`` / ``ReliefTypeError`` / ``ReliefIOError`` / ``SceneError`` on one
line, or success) and how many bad (any other exception, a hang, a crash of the loader
worker, a native line on stderr, a file left by a failed write).

The categories (``tests/fuzz/cases.py``):

* ``scene-trees``: random TOML trees shaped like scene files, through ``parse_scene``;
* ``scene-mutations``: line and byte mutations of docs/scene-file.md's example and
  examples/*.toml, through ``parse_scene`` / ``parse_dataset``;
* ``files``: truncations, bit flips and header edits of EXR, PNG and TIFF files reliefops
  wrote, each through every loader (``load_relief``, ``load_image``, ``load_cubemap``,
  ``load_object``, ``describe``, ``load_render``, ``load_depth_png``) in a worker process
  (a segfault counts as bad);
* ``ops``: every public op with one or two arguments replaced by bad values.

Run: ``python benchmarks/hardening.py [--quick] [--out PATH]``; ``--quick`` runs about a
tenth of the cases.
"""

from __future__ import annotations

import collections
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402

from tests.fuzz import cases  # noqa: E402

# Cases per category (a file case is one mutated file through every loader).
COUNTS = {"scene-trees": 3000, "scene-mutations": 3000, "files": 2000, "ops": 3000}
SEED = 14


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="reliefops_hardening_") as tmp:
        worker = cases.LoaderWorker()
        try:
            for category in cases.CATEGORIES:
                count = max(10, COUNTS[category] // (10 if quick else 1))
                began = time.perf_counter()
                tried = clean = 0
                bad: list[dict] = []
                by_label: collections.Counter = collections.Counter()
                for label, outcome in cases.run_category(category, count, SEED,
                                                         Path(tmp) / category, worker):
                    tried += 1
                    by_label[label] += 1
                    if outcome.clean:
                        clean += 1
                    else:
                        bad.append({"label": label, "detail": outcome.detail})
                rows.append({"category": category, "cases": count, "tried": tried,
                             "clean": clean, "bad": len(bad), "bad_cases": bad[:50],
                             "calls_by_label": dict(by_label),
                             "seconds": time.perf_counter() - began})
        finally:
            worker.close()
    return {"machine": C.machine_info(), "seed": SEED, "quick": quick, "rows": rows,
            "seconds": time.perf_counter() - started}


def report(result: dict) -> str:
    rows = [[r["category"], r["tried"], r["clean"], r["bad"], r["seconds"]]
            for r in result["rows"]]
    lines = [f"## hardening: fuzz cases by category ({C.machine_line(result['machine'])})", "",
             "tried counts calls: a file case is one mutated file through each of the "
             f"{len(cases.LOADERS)} loaders.", "",
             C.table(rows, ["category", "tried", "clean", "bad", "seconds"])]
    for r in result["rows"]:
        for case in r["bad_cases"][:10]:
            lines.append(f"- bad {r['category']} / {case['label']}: {case['detail']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    return C.script_main("hardening", __doc__, run, report, "a tenth of the cases (~1 min)",
                         argv)


if __name__ == "__main__":
    raise SystemExit(main())
