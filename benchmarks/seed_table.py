"""The seed's own performance table (Fujita and Kanai 2003): two 256x256 relief textures,
rendered with plain colour and with cube-map reflection mapping, in frames per second.

The seed measured (software / their hardware method): plain colour 14.0 / 13.0 fps,
reflection mapping 8.3 / 10.4 fps.  Here one frame renders both textures, each into its own
256x256 view from the benchmark's oblique camera (``benchmarks/_common.py``), with
``render(tex, frame, cam)`` (plain colour) and
``render(..., shading="reflect", env=cube, eye=...)`` (mirror reflection of a 128-per-face
cube map, through the texture's normal map), single-threaded (``torch.set_num_threads(1)``,
``cv2.setNumThreads(1)``).

Methodology: warm-up calls, then rounds in which every mode renders one frame in turn
(interleaved, so a change of machine load hits all modes alike); the figure is the median
over rounds of the wall-clock time (``time.perf_counter``), reported as frames per second;
the process CPU time (``time.process_time``) is kept beside it, as the load-robust measure on a
shared machine.  The target of issue 3: reflection costs less than 1.5x plain colour, for
the seed's reflection mapping (one cube-map lookup per pixel, ``env_filter="point"``);
render's default filtered lookup (each pixel's footprint on the cube map's mip pyramid,
anisotropic) is reported beside it, not judged.

Reflection is rendered by the compiled CPU kernel (``reliefops/engines/shade_cpu.py``) that
``render`` runs on the CPU when no gradient is asked for; a fourth row times the
differentiable torch ops path (what ``render`` runs with gradients or on another device) on
the same frames, for reference (not judged against the target).

Also: a breakdown of one reflection frame into the extra stages (normal conversion, normal
fetch, torch shading, the compiled reflection) measured the same way.

Run: ``python benchmarks/seed_table.py [--quick] [--out PATH]``; writes
``benchmarks/results/seed_table.json``.
"""

from __future__ import annotations

import importlib
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402

import reliefops as ro  # noqa: E402
from reliefops.ops import cubemap as cm  # noqa: E402
from reliefops.ops import fetch as fetch_ops  # noqa: E402
from reliefops.ops import shading as shading_ops  # noqa: E402

render_module = importlib.import_module("reliefops.render")  # the module, not ro.render
fragments_module = importlib.import_module("reliefops.fragments")

SEED = {"plain colour": {"software": 14.0, "seed hardware": 13.0},
        "reflection mapping": {"software": 8.3, "seed hardware": 10.4}}
TARGET_RATIO = 1.5
VIEW = 256
TEXELS = 256
FACE = 128


def environment(size: int = FACE) -> ro.CubeMap:
    """A smooth procedural sky/ground environment (no files), ``size`` per face."""
    d = cm.face_directions(size, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    x, y, z = d.unbind(1)
    sky = 0.5 + 0.5 * (-y).clamp(min=0)  # world -y is up in the benchmark scene
    rgb = torch.stack([0.3 + 0.4 * sky + 0.1 * x, 0.35 + 0.35 * sky + 0.1 * z,
                       0.4 + 0.5 * sky - 0.1 * x * z], dim=1).clamp(0, 1)
    return ro.CubeMap(rgb[None].float())


def with_normal_map(tex: ro.ReliefTexture, frame: ro.ReliefFrame) -> ro.ReliefTexture:
    """The texture with a tangent-space normal map (from its displacement), as the seed's
    reflection mapping reads a normal-map texture."""
    world = shading_ops.normals_from_displacement(tex.displacement, frame)
    axes = [getattr(frame, a) / getattr(frame, a).norm(dim=-1, keepdim=True)
            for a in ("u_axis", "v_axis", "height")]
    tangent = torch.cat([(world * a[:, :, None, None]).sum(1, keepdim=True) for a in axes], 1)
    return ro.ReliefTexture(tex.color, tex.displacement, normal=tangent)


def scene():
    """Two different 256x256 relief textures (the second mirrored and recoloured)."""
    frame = C.bench_frame()
    first = C.bench_texture(TEXELS)
    second = ro.ReliefTexture(first.color.flip(-1).roll(1, dims=1),
                              first.displacement.flip(-2))
    textures = [with_normal_map(t, frame) for t in (first, second)]
    cameras = [C.bench_camera(VIEW, azimuth_deg=35.0), C.bench_camera(VIEW, azimuth_deg=215.0)]
    return textures, frame, cameras


def interleaved(modes: dict, rounds: int, warmup: int) -> dict:
    """Median wall and CPU milliseconds per call of each mode, the modes taking turns."""
    for fn in modes.values():
        for _ in range(warmup):
            fn()
    wall = {name: [] for name in modes}
    cpu = {name: [] for name in modes}
    for _ in range(rounds):
        for name, fn in modes.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            cpu[name].append((time.process_time() - c0) * 1e3)
            wall[name].append((time.perf_counter() - w0) * 1e3)
    return {name: {"wall_ms": statistics.median(wall[name]), "cpu_ms": statistics.median(cpu[name]),
                   "wall_min_ms": min(wall[name]), "runs": rounds} for name in modes}


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    textures, frame, cameras = scene()
    env = environment()
    rounds, warmup = (8, 2) if quick else (40, 4)

    def frame_of(**options):
        def draw():
            for tex, cam in zip(textures, cameras, strict=True):
                ro.render(tex, frame, cam, **options)
        return draw

    def torch_path(draw):
        # The differentiable torch ops path (what render runs when a gradient is asked for,
        # or on another device): the compiled CPU reflection switched off.
        def run_torch():
            with ro.engines.forced("torch", stages=("reflect",)):
                draw()
        return run_torch

    # The seed's reflection mapping: one cube-map lookup per pixel (env_filter="point"),
    # judged against the target; render's default filtered lookup (footprint, mip levels,
    # anisotropy) is the extra row, for what its quality costs.
    point = dict(shading="reflect", env=env, env_filter="point")
    modes = {
        "plain colour": frame_of(),
        "reflection (constant eye)": frame_of(**point, eye="constant"),
        "reflection (per-pixel eye)": frame_of(**point, eye="per_pixel"),
        "reflection (per-pixel eye), torch ops path": torch_path(
            frame_of(**point, eye="per_pixel")),
        "reflection (per-pixel eye), filtered (render's default)": frame_of(
            shading="reflect", env=env, eye="per_pixel"),
    }
    # Stages of the reflection path beyond plain colour, for one texture and view.
    tex, cam = textures[0], cameras[0]
    plain = ro.render(tex, frame, cam)
    normals = shading_ops.texel_normals(tex, frame)
    captured = {}
    original = shading_ops.shade

    def spy(shading, surface, **kw):
        captured["surface"] = surface
        return original(shading, surface, **kw)

    shading_ops.shade = spy
    try:
        torch_path(lambda: ro.render(tex, frame, cam, shading="reflect", env=env,
                                     eye="constant"))()
    finally:
        shading_ops.shade = original
    surface = captured["surface"]
    call = fragments_module.make_call("render", tex, frame, cam, "mesh", "auto", "front", "back")
    _, options = render_module._reflect_choice(call, env, None, "torch", "reflect",
                                               {"env_filter": "point"})

    def reflect_kernel():
        return render_module._reflect_cpu(call, env, "per_pixel", **options)

    stages = {
        "texel_normals (cached)": lambda: shading_ops.texel_normals(tex, frame),
        "normal fetch alone (the torch ops path fuses it with colour)":
            lambda: fetch_ops.sample_texels(normals, plain.coords),
        "shade(reflect, constant eye), torch ops": lambda: original(
            "reflect", surface, env=env, eye="constant", env_filter="point"),
        "  of which sample_cubemap": lambda: cm.sample_cubemap(env.faces, surface.normal),
        "compiled CPU reflection, the mesh kernel's normal fetch included (render's path)":
            lambda: reflect_kernel(),
        "plain render, one texture": lambda: ro.render(tex, frame, cam),
    }
    with C.threads(1):
        frames = interleaved(modes, rounds, warmup)
        parts = interleaved(stages, max(10, rounds // 2), 2)
    base = frames["plain colour"]
    rows = {}
    for name, figures in frames.items():
        rows[name] = dict(figures, fps=1e3 / figures["wall_ms"], fps_cpu=1e3 / figures["cpu_ms"],
                          ratio_wall=figures["wall_ms"] / base["wall_ms"],
                          ratio_cpu=figures["cpu_ms"] / base["cpu_ms"])
    # The target is render's reflection; the torch ops path row is for reference.
    judged = [n for n in rows if n != "plain colour" and "torch ops" not in n
              and "filtered" not in n]
    worst = max(max(rows[n]["ratio_wall"], rows[n]["ratio_cpu"]) for n in judged)
    return {"benchmark": "seed_table", "quick": quick, "machine": C.machine_info(),
            "threads": 1, "view": [VIEW, VIEW], "texels": [TEXELS, TEXELS], "cube_face": FACE,
            "textures_per_frame": len(textures), "seed_fps": SEED, "frames": rows,
            "stages_ms": parts, "target_ratio": TARGET_RATIO,
            "target_met": {name: rows[name]["ratio_wall"] < TARGET_RATIO
                           and rows[name]["ratio_cpu"] < TARGET_RATIO for name in judged},
            "worst_ratio": worst, "seconds": time.perf_counter() - started}


def report(result: dict) -> str:
    rows = []
    for name, r in result["frames"].items():
        seed_key = "plain colour" if name == "plain colour" else "reflection mapping"
        seed = result["seed_fps"][seed_key]
        rows.append([name, r["fps"], r["fps_cpu"], r["wall_ms"], r["ratio_wall"], r["ratio_cpu"],
                     seed["software"], seed["seed hardware"]])
    lines = ["## the seed's table: two 256x256 relief textures per frame, 1 thread", "",
             C.table(rows, ["mode", "fps (wall)", "fps (cpu)", "ms / frame", "x plain (wall)",
                            "x plain (cpu)", "seed software fps", "seed hardware fps"]), "",
             f"target: reflection < {result['target_ratio']}x plain colour -> "
             + ", ".join(f"{k}: {'met' if v else 'NOT met'}"
                         for k, v in result["target_met"].items()), "",
             "### stages (one texture, one 256x256 view, ms)", "",
             C.table([[k, v["wall_ms"], v["cpu_ms"]] for k, v in result["stages_ms"].items()],
                     ["stage", "wall ms", "cpu ms"]), "", C.machine_line(result["machine"])]
    return "\n".join(lines)


def main(argv=None) -> int:
    return C.script_main("seed_table", __doc__, run, report, "fewer rounds (~15 s)", argv)


if __name__ == "__main__":
    raise SystemExit(main())
