"""Image quality against supersampled ray-traced truths: antialiasing and filtered reflections.

Three tables, each against an independent truth that is box-filtered over 8 x 8 ordered
sub-pixel rays per pixel:

* **antialiasing** (``render(..., samples=S)``, S = 1, 4, 16). The truth is
  ``tests/groundtruth.py: supersampled``. For each scene of ``tests/scenes.py`` (first view,
  float64) the table gives the colour PSNR over the whole image, silhouettes included, and
  the share of edge pixels whose coverage (``RenderResult.alpha``) is within 0.1 of the
  truth's. Edge pixels are those whose true coverage lies strictly between 0 and 1. Targets
  at S = 16: PSNR >= 35 dB on every scene, coverage within 0.1 on >= 97 % of edge pixels.
* **reflections** (``shading="reflect"``, ``env_filter`` point or mip, S = 1, 4, 16). The
  truth is ``tests/groundtruth.py: reflection_supersampled``: ray-marched hits reflected about
  the normal map, with an analytic environment looked up along each sub-pixel ray's mirror
  direction (``tests/environments.py``: a sky of small stars, a high-contrast checker).
  * The table gives the PSNR over the covered interior and the speckle count: pixels more
    than 0.25 from their 3 x 3 median, counted where the whole neighbourhood is covered.
  * Target: the filtered count within 2x of the truth's.
  * Also the demo's reflective relief (``reliefops demo``'s settings, six 256 x 256 views),
    against its own 8 x 8 supersampled point-lookup render.
* **OpenImageIO**: ``TextureSystem.environment`` on a lat-long map with the same R,
  dR/dx, dR/dy, against the filtered cube-map lookup, on a mirror sphere in an analytic
  checker.

And the cost: the median milliseconds of one 256 x 256 view, single-threaded. The rows are
``samples=4`` and ``samples=16`` against ``samples=1`` (target for S = 4: < 4.5x), and the
filtered reflection against the point lookup.

Run: ``python benchmarks/quality.py [--quick]`` (about 4 minutes on 2 cores; ``--quick``
about 1); writes ``benchmarks/results/quality.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for path in (str(ROOT), str(ROOT / "benchmarks"), str(ROOT / "tests")):
    if path not in sys.path:
        sys.path.insert(0, path)

import torch  # noqa: E402
from _common import machine_info, machine_line, table, threads, time_paired  # noqa: E402

import reliefops as ro  # noqa: E402
from reliefops.app import demo  # noqa: E402
from tests.environments import (  # noqa: E402
    bumpy_mirror,
    checker_environment,
    cube_of,
    openimageio_comparison,
    star_environment,
)
from tests.groundtruth import reflection_supersampled, supersampled  # noqa: E402
from tests.scenes import SCENES, orbit_camera, psnr, scene, speckle_count  # noqa: E402

F64 = torch.float64
SAMPLES = (1, 4, 16)


def _one_view(name: str, size: int):
    sc = scene(name, size=size)
    cam = ro.Camera(sc.cam.K[:1], sc.cam.R[:1], sc.cam.t[:1], sc.cam.size)
    return sc.tex.to(F64), sc.frame.to(F64), cam.to(F64)


def antialiasing(quick: bool) -> list[dict]:
    rows = []
    for name in (list(SCENES)[:3] if quick else SCENES):
        tex, frame, cam = _one_view(name, 24)
        truth_color, truth_alpha = supersampled(tex, frame, cam)
        edge = (truth_alpha > 0) & (truth_alpha < 1)
        row = {"scene": name, "edge_pixels": int(edge.sum())}
        for samples in SAMPLES:
            out = ro.render(tex, frame, cam, samples=samples)
            mse = ((out.color - truth_color) ** 2).mean()
            row[f"psnr_{samples}"] = float(10 * torch.log10(1 / mse))
            close = ((out.alpha - truth_alpha).abs() <= 0.1)[edge]
            row[f"alpha_ok_{samples}"] = float(close.double().mean())
        rows.append(row)
    return rows


def reflections(quick: bool) -> list[dict]:
    tex, frame = bumpy_mirror()
    cam = orbit_camera(frame, tex.size, azimuth=30.0, elevation=55.0, distance=2.2,
                       magnification=1.2)
    rows = []
    for env_name, function in (("stars", star_environment), ("checker", checker_environment)):
        truth, coverage = reflection_supersampled(tex, frame, cam, function)
        env = cube_of(function, 128)
        for samples in ((1, 16) if quick else SAMPLES):
            renders = {f: ro.render(tex, frame, cam, shading="reflect", env=env, env_filter=f,
                                    samples=samples) for f in ("point", "mip")}
            inside = coverage >= 1
            for r in renders.values():
                inside = inside & r.mask
            row = {"scene": f"bumpy mirror, {env_name}", "samples": samples,
                   "truth_speckles": int(speckle_count(truth, inside)[0])}
            for name, r in renders.items():
                row[f"psnr_{name}"] = float(psnr(r.color, truth, inside)[0])
                row[f"speckles_{name}"] = int(speckle_count(r.color, inside)[0])
            rows.append(row)
    return rows


def demo_speckles(quick: bool) -> dict:
    """The demo's relief views (its reflect settings), against 8 x 8 supersampled point
    lookups of the same renderer."""
    views = 2 if quick else 6
    tex, frame, env = demo.demo_texture(128), demo.demo_frame(), demo.demo_environment(64)
    cams = demo.orbit_cameras(views, 2.2, 35.0, (256, 256))
    result = {}
    for label, options in (("mirror", {}),
                           ("demo (reflectivity 0.35 over Lambert)",
                            {"lights": demo.demo_lights(), "reflectivity": 0.35})):
        counts = {"point": [], "mip": [], "mip16": [], "truth": []}
        for v in range(views):
            cam = ro.Camera(cams.K[v:v + 1], cams.R[v:v + 1], cams.t[v:v + 1], cams.size)
            n = 8
            offsets = torch.tensor([((j + 0.5) / n - 0.5, (i + 0.5) / n - 0.5)
                                    for i in range(n) for j in range(n)], dtype=F64)
            sub = ro.render(tex, frame, cam.expand(n * n).with_principal_offset(offsets),
                            shading="reflect", env=env, env_filter="point", **options)
            truth = sub.color.mean(0, keepdim=True)
            full = sub.mask.all(0, keepdim=True)
            for f in ("point", "mip"):
                out = ro.render(tex, frame, cam, shading="reflect", env=env, env_filter=f,
                                **options)
                counts[f].append(int(speckle_count(out.color, full & out.mask)[0]))
            out = ro.render(tex, frame, cam, shading="reflect", env=env, samples=16, **options)
            counts["mip16"].append(int(speckle_count(out.color, full & out.mask)[0]))
            counts["truth"].append(int(speckle_count(truth, full)[0]))
        result[label] = counts
    return result


def openimageio(tmp: Path) -> dict | None:
    try:
        import OpenImageIO as oiio
    except ImportError:
        return None
    return openimageio_comparison(tmp, oiio)


def _cost_of(tex, frame, cam, env, rounds: int) -> dict:
    def view(**options):
        return lambda: ro.render(tex, frame, cam, **options)

    colour = {f"color, samples={s}": view(samples=s) for s in SAMPLES}
    reflect = {"reflect, point lookup": view(shading="reflect", env=env, env_filter="point"),
               "reflect, filtered (default)": view(shading="reflect", env=env),
               "reflect, glossy 0.3": view(shading="reflect", env=env, roughness=0.3)}
    return {**time_paired(colour, "color, samples=1", rounds=rounds, block=5),
            **time_paired(reflect, "reflect, point lookup", rounds=rounds, block=5)}


def cost(quick: bool) -> dict:
    """Paired timings (``_common.time_paired``: the calls take turns, each ratio is to the
    same round's reference) of one 256 x 256 view, single-threaded, on two scenes: the
    demo's relief (128 texels) and the benchmarks' 256-texel relief."""
    import _common as C
    scenes = {"demo relief": (demo.demo_texture(128), demo.demo_frame(),
                              demo.orbit_cameras(1, 2.2, 35.0, (256, 256))),
              "256-texel relief": (C.bench_texture(256), C.bench_frame(), C.bench_camera(256))}
    env = demo.demo_environment(64)
    rounds = 8 if quick else 30
    out = {}
    with threads(1):
        for label, (tex, frame, cam) in scenes.items():
            out[label] = _cost_of(tex, frame, cam, env, rounds)
    return out


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        oiio_figures = openimageio(Path(tmp))
    return {"benchmark": "quality", "quick": quick, "machine": machine_info(),
            "antialiasing": antialiasing(quick), "reflections": reflections(quick),
            "demo_speckles": demo_speckles(quick), "openimageio": oiio_figures,
            "cost_ms": cost(quick), "seconds": time.perf_counter() - started}


def report(result: dict) -> str:
    aa = result["antialiasing"]
    lines = ["## antialiasing: PSNR (dB, whole image) and coverage within 0.1 of the truth "
             "(share of edge pixels)", "",
             table([[r["scene"], r["edge_pixels"]] + [r[f"psnr_{s}"] for s in SAMPLES]
                    + [r[f"alpha_ok_{s}"] for s in SAMPLES] for r in aa],
                   ["scene", "edge px"] + [f"PSNR S={s}" for s in SAMPLES]
                   + [f"alpha ok S={s}" for s in SAMPLES]), ""]
    edge_total = sum(r["edge_pixels"] for r in aa)
    share = sum(r["alpha_ok_16"] * r["edge_pixels"] for r in aa) / max(edge_total, 1)
    lines += [f"S=16: min PSNR {min(r['psnr_16'] for r in aa):.2f} dB (target >= 35), "
              f"coverage within 0.1 on {100 * share:.1f} % of {edge_total} edge pixels "
              "(target >= 97 %)", ""]
    lines += ["## reflections: PSNR over the covered interior, speckles (> 0.25 from the 3x3 "
              "median)", "",
              table([[r["scene"], r["samples"], r["psnr_point"], r["psnr_mip"],
                      r["speckles_point"], r["speckles_mip"], r["truth_speckles"]]
                     for r in result["reflections"]],
                    ["scene", "S", "PSNR point", "PSNR filtered", "speckles point",
                     "speckles filtered", "speckles truth"]), ""]
    lines += ["### the demo's relief, 256x256 views, speckles per view", ""]
    lines += [table([[label, counts["point"], counts["mip"], counts["mip16"], counts["truth"]]
                     for label, counts in result["demo_speckles"].items()],
                    ["shading", "point", "filtered", "filtered, samples=16",
                     "8x8 supersampled point"]), "",
              "(the filtered render's excess over the truth at samples=1 sits on the ring's "
              "and the plinths' occlusion edges: geometric aliasing, which samples=16 "
              "resolves)", ""]
    if result["openimageio"]:
        o = result["openimageio"]
        lines += ["## OpenImageIO TextureSystem.environment (mirror sphere, checker, dB "
                  "against the 8x8 truth)", "",
                  table([[o["filtered"], o["oiio"], o["point"], o["filtered_vs_oiio"]]],
                        ["filtered cube map", "OpenImageIO", "point lookup",
                         "filtered vs OpenImageIO"]), ""]
    lines += ["## cost: one 256x256 view, 1 thread (paired rounds: median ms, and the median "
              "of the per-round ratios to samples=1 / to the point lookup)", ""]
    rows = []
    for label, calls in result["cost_ms"].items():
        rows += [[label, name, figures["median_ms"], figures["ratio_median"]]
                 for name, figures in calls.items()]
    lines += [table(rows, ["scene", "call", "ms", "ratio"]), ""]
    lines += [", ".join(f"{label}: samples=4 costs {calls['color, samples=4']['ratio_median']:.2f}x"
                        for label, calls in result["cost_ms"].items())
              + " samples=1 (target < 4.5x)", "", machine_line(result["machine"])]
    return "\n".join(lines)


def main(argv=None) -> int:
    from _common import script_main
    return script_main("quality", __doc__, run, report, "fewer scenes and views (~1 min)",
                       argv)


if __name__ == "__main__":
    raise SystemExit(main())
