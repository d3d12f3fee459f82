"""Fidelity of every render method against the ray-traced truth: the full table.

For each scene of ``tests/scenes.py`` (smooth bumps, sharp steps and walls, thin pillars, an
overhanging plateau, a non-square texture, a tilted frame with rolled cameras, grazing views,
the epipole inside the texture) at 100-250 texels and 1-2x magnification, every method of
``reliefops.render`` (``mesh``, ``two_pass``, ``splat``, ``margin="auto"``, float32) is
compared with ``tests/groundtruth.py``'s exact ray-marcher of the bilinear height field:

* PSNR (dB, peak 1) of the colour over the pixels both cover,
* IoU of the masks,
* median relative camera-depth error over the common pixels (and its 99th percentile).

Every scene is also rendered **mirrored**: the world reflected in ``x = 0`` and the image
flipped (``tests/relations.py: mirror``), which flips the frame's handedness and leaves the
surface the same; it is compared with the flipped truth (the truth of the mirrored world, by
the same identity).  Both columns are reported; they must agree within 0.5 dB on every view
below 80 dB (above it a render is the truth to rounding, whose dB figure is noise).

Targets for ``mesh`` (both handednesses): median PSNR >= 50 dB, every view >= 33 dB, IoU
>= 0.995, median camera depth error within 0.05 %.  For ``splat``: IoU >= 0.98 against
``mesh`` at every magnification up to 8 pixels per texel (the ``magnification`` table, full
run only).  The tables are printed (markdown) and written to
``benchmarks/results/fidelity.json``.

Usage::

    python benchmarks/fidelity.py            # the full table (under ~3 minutes on 2 cores)
    python benchmarks/fidelity.py --quick    # one size, ~30 s
    python benchmarks/fidelity.py --images /tmp/fidelity   # also render | truth | diff PNGs
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for path in (str(ROOT), str(ROOT / "benchmarks")):
    if path not in sys.path:
        sys.path.insert(0, path)

import torch  # noqa: E402
from _common import machine_info, machine_line, table, threads, write_json  # noqa: E402

import reliefops as ro  # noqa: E402
from tests.groundtruth import raymarch  # noqa: E402
from tests.relations import World, mirror  # noqa: E402
from tests.scenes import SCENES, compare, iou, scene  # noqa: E402

METHODS = ("mesh", "two_pass", "splat", "raymarch")
# (texels along H, magnification): 100-250 texels at 1-2x.
FULL = ((100, 2.0), (160, 1.5), (250, 1.0))
QUICK = ((100, 1.0),)
TARGETS = {"median_psnr": 50.0, "min_psnr": 33.0, "min_iou": 0.995, "max_depth": 0.0005,
           "mirror_db": 0.5, "splat_iou_vs_mesh": 0.98}
# Views whose PSNR exceeds this agree with the truth to rounding: the mirrored columns'
# difference is judged below it.
MIRROR_DB_CEILING = 80.0
# splat against mesh by magnification (pixels per texel), on these scenes at 48 texels
MAGNIFICATIONS = (1.0, 2.0, 4.0, 6.0, 8.0)
MAGNIFIED_SCENES = ("bumps", "steps", "pillars", "tilted_rolled")


def _save_images(directory: Path, label: str, result, truth) -> None:
    """``render | truth | 4 x |diff| | mask diff`` per view (mask diff: red = truth only,
    blue = render only)."""
    import cv2
    import numpy as np

    def to8(x):
        return (x.clamp(0, 1).permute(1, 2, 0).cpu().numpy()[..., ::-1] * 255).astype(np.uint8)

    directory.mkdir(parents=True, exist_ok=True)
    for b in range(result.color.shape[0]):
        got, want = result.color[b].double(), truth.color[b]
        only_truth = (truth.mask[b] & ~result.mask[b]).double()[0]
        only_render = (result.mask[b] & ~truth.mask[b]).double()[0]
        masks = torch.stack([only_truth, torch.zeros_like(only_truth), only_render])
        strip = np.concatenate([to8(got), to8(want), to8((got - want).abs() * 4), to8(masks)], 1)
        cv2.imwrite(str(directory / f"{label}_{b}.png"), strip)


def run(configs, methods, images: Path | None = None) -> dict:
    rows = []
    for size, magnification in configs:
        for name in SCENES:
            sc = scene(name, size=size, magnification=magnification)
            start = time.perf_counter()
            truth = raymarch(sc.tex, sc.frame, sc.cam)
            truth_s = time.perf_counter() - start
            tex32, frame32, cam32 = (x.to(torch.float32) for x in (sc.tex, sc.frame, sc.cam))
            for method in methods:
                row = {"scene": name, "texels": list(sc.tex.size), "magnification": magnification,
                       "view": list(sc.cam.size), "views": sc.cam.batch, "method": method,
                       "truth_s": truth_s}
                try:
                    start = time.perf_counter()
                    result = ro.render(tex32, frame32, cam32, method=method)
                    row["render_s"] = time.perf_counter() - start
                except Exception as err:  # a method that cannot render a scene is reported
                    row["error"] = f"{type(err).__name__}: {err}"
                    rows.append(row)
                    print(f"  {name} {method}: {row['error']}", file=sys.stderr)
                    continue
                figures = compare(result, truth)
                row.update({k: [float(x) for x in v] for k, v in figures.items()})
                # the same surface in the mirrored world (other handedness), image flipped
                mirrored = mirror(World(tex32, frame32, cam32, []))
                flipped = mirrored.expect(
                    ro.render(mirrored.tex, mirrored.frame, mirrored.cam, method=method))
                row["psnr_mirrored"] = [float(x) for x in compare(flipped, truth)["psnr"]]
                row["iou_mirrored"] = [float(x) for x in compare(flipped, truth)["iou"]]
                rows.append(row)
                if images is not None:
                    _save_images(images, f"{name}_{size}_{method}", result, truth)
            print(f"  {name:15s} {size:4d} texels x{magnification:g} view {sc.cam.size} "
                  f"truth {truth_s:.2f} s", file=sys.stderr)
    return {"rows": rows, "summary": summarise(rows, methods)}


def summarise(rows, methods) -> dict:
    out = {}
    for method in methods:
        mine = [r for r in rows if r["method"] == method and "psnr" in r]
        if not mine:
            out[method] = {"error": "no scene rendered"}
            continue
        psnr = [x for r in mine for x in r["psnr"]]
        ious = [x for r in mine for x in r["iou"]]
        depth = [x for r in mine for x in r["depth_median"]]
        mirrored = [x for r in mine for x in r["psnr_mirrored"]]
        # Above ~80 dB both renders are the truth to rounding, and their dB moves with it.
        finite = [abs(a - b) for a, b in zip(psnr, mirrored, strict=True)
                  if math.isfinite(a) and math.isfinite(b) and min(a, b) < MIRROR_DB_CEILING]
        entry = {"views": len(psnr), "median_psnr": statistics.median(psnr),
                 "median_psnr_mirrored": statistics.median(mirrored),
                 "min_psnr_mirrored": min(mirrored),
                 "min_iou_mirrored": min(x for r in mine for x in r["iou_mirrored"]),
                 "max_mirror_db": max(finite) if finite else 0.0,
                 "min_psnr": min(psnr), "min_iou": min(ious), "median_iou": statistics.median(ious),
                 "max_depth": max(depth), "median_depth": statistics.median(depth),
                 "failed_scenes": sorted({r["scene"] for r in rows
                                          if r["method"] == method and "error" in r})}
        entry["meets_mesh_targets"] = (
            entry["median_psnr"] >= TARGETS["median_psnr"] and entry["min_psnr"] >= TARGETS[
                "min_psnr"] and entry["min_iou"] >= TARGETS["min_iou"]
            and entry["max_depth"] <= TARGETS["max_depth"] and not entry["failed_scenes"]
            and entry["max_mirror_db"] <= TARGETS["mirror_db"]
            and entry["min_psnr_mirrored"] >= TARGETS["min_psnr"])
        out[method] = entry
    return out


def print_tables(payload) -> None:
    rows = payload["rows"]
    header = ["scene", "texels", "view", "method", "PSNR min", "PSNR med", "mirrored min",
              "mirrored med", "IoU min", "depth med %", "depth p99 %", "render s"]
    body = []
    for r in rows:
        texels = f"{r['texels'][1]}x{r['texels'][0]} x{r['magnification']:g}"
        view = f"{r['view'][1]}x{r['view'][0]}x{r['views']}"
        if "error" in r:
            body.append([r["scene"], texels, view, r["method"], "error", r["error"][:40], "",
                         "", "", "", "", ""])
            continue
        body.append([r["scene"], texels, view, r["method"], min(r["psnr"]),
                     statistics.median(r["psnr"]), min(r["psnr_mirrored"]),
                     statistics.median(r["psnr_mirrored"]), f"{min(r['iou']):.4f}",
                     f"{100 * max(r['depth_median']):.4f}", f"{100 * max(r['depth_p99']):.2f}",
                     r["render_s"]])
    print(table(body, header))
    print()
    header = ["method", "views", "PSNR median", "PSNR min", "mirrored median",
              "mirrored min", "max |dB| mirrored", "IoU min", "IoU median",
              "depth med % (worst view)", "meets mesh targets"]
    body = []
    for method, s in payload["summary"].items():
        if "error" in s:
            body.append([method, 0, "n/a", "n/a", "n/a", "n/a", "n/a", "n/a", "n/a", "n/a",
                         False])
            continue
        body.append([method, s["views"], s["median_psnr"], s["min_psnr"],
                     s["median_psnr_mirrored"], s["min_psnr_mirrored"], s["max_mirror_db"],
                     f"{s['min_iou']:.4f}",
                     f"{s['median_iou']:.4f}", f"{100 * s['max_depth']:.4f}",
                     s["meets_mesh_targets"]])
    print(table(body, header))
    print(f"\ntargets (mesh): median PSNR >= {TARGETS['median_psnr']} dB, every view >= "
          f"{TARGETS['min_psnr']} dB, IoU >= {TARGETS['min_iou']}, depth <= "
          f"{100 * TARGETS['max_depth']} %, mirrored within {TARGETS['mirror_db']} dB")
    if payload.get("magnification"):
        print()
        header = ["scene", "px/texel", "view", "splat IoU vs mesh (per view)", "min"]
        body = [[m["scene"], m["magnification"], f"{m['view'][1]}x{m['view'][0]}",
                 ", ".join(f"{x:.4f}" for x in m["iou_vs_mesh"]), f"{min(m['iou_vs_mesh']):.4f}"]
                for m in payload["magnification"]]
        print(table(body, header))
        worst = min(min(m["iou_vs_mesh"]) for m in payload["magnification"])
        print(f"\nsplat IoU against mesh, worst view at <= 8 px/texel: {worst:.4f} "
              f"(target >= {TARGETS['splat_iou_vs_mesh']})")


def magnification_table() -> list[dict]:
    """splat's coverage against mesh's at 1-8 pixels per texel (48-texel scenes)."""
    rows = []
    for name in MAGNIFIED_SCENES:
        for magnification in MAGNIFICATIONS:
            sc = scene(name, size=48, magnification=magnification)
            tex32, frame32, cam32 = (x.to(torch.float32) for x in (sc.tex, sc.frame, sc.cam))
            mesh = ro.render(tex32, frame32, cam32, method="mesh")
            splat = ro.render(tex32, frame32, cam32, method="splat")
            rows.append({"scene": name, "magnification": magnification,
                         "view": list(sc.cam.size),
                         "iou_vs_mesh": [float(x) for x in iou(splat.mask, mesh.mask)]})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="one size (100 texels, 1x)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma-separated methods (default: all)")
    parser.add_argument("--images", type=Path, default=None,
                        help="also write render | truth | diff PNGs to this folder")
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON path (default benchmarks/results/fidelity.json)")
    args = parser.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    configs = QUICK if args.quick else FULL
    start = time.perf_counter()
    # One thread: the figures do not depend on it, and on a shared machine it is the fastest
    # and steadiest setting (speed is measured in benchmarks/speed.py).
    with threads(1):
        payload = run(configs, methods, args.images)
        if not args.quick and "splat" in methods:
            payload["magnification"] = magnification_table()
    payload.update({"machine": machine_info(), "quick": args.quick, "targets": TARGETS,
                    "configs": [list(c) for c in configs], "dtype": "float32",
                    "margin": "auto", "threads": 1, "wall_s": time.perf_counter() - start})
    print_tables(payload)
    path = write_json("fidelity", payload, args.out)
    print(f"\n{machine_line(payload['machine'])}\nwrote {path} in {payload['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
