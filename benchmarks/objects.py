"""Relief objects: speed of ``render_object`` beside a single relief texture, and fidelity.

Speed (single-threaded, see ``benchmarks/README.md``): one object with six 128x128 faces (a
superellipsoid built by ``object_from_sdf``) rendered into a 256x256 view with
``render_object`` (the faces the camera needs drawn in one compiled kernel call, then the
sampling-aware z-composite), beside ``render`` of a single relief texture with the same
total texels (6 x 128 x 128 = 98304 = 384 x 256) into the same 256x256 view, the object with
the plain z-min (``face_select="nearest"``) and by the per-group path it replaced (one
``render`` per group of faces, the torch composite).  These four are timed paired in one
process (``time_paired``): the column is the median over rounds of object / texture within
a round, with its quartiles.  Also: ``object_from_sdf`` build time, and 16 views of the
object in one call against 16 single calls (unpaired).

Fidelity (``--quick`` skips the 128-texel rows): sphere, rotated superellipsoid and two
overlapping spheres against an analytic ray trace (``tests/analytic.py``) from 16 views all
around: silhouette IoU (min over views), fraction of pixels both cover whose camera depth is
within 0.5 % of the truth (all of them, and away from silhouettes/occlusion boundaries), and
colour PSNR (median / min over views).

``python benchmarks/objects.py [--quick] [--gallery]``: prints the tables and writes
``benchmarks/results/objects.json``; ``--gallery`` also writes the pictures of
``docs/objects.md`` (``docs/img/objects_turntable.png``, ``docs/img/objects_composite.png``).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import (  # noqa: E402
    machine_info,
    machine_line,
    table,
    threads,
    time_call,
    time_paired,
    write_json,
)
from reliefops.objects import (  # noqa: E402
    object_from_sdf,
    render_object,
    rendering,  # noqa: E402
)
from reliefops.ops.depth import composite  # noqa: E402
from reliefops.render import render  # noqa: E402
from reliefops.types import Camera, ReliefFrame, ReliefTexture  # noqa: E402
from tests import analytic as A  # noqa: E402

SUPER_R = A.rotation_matrix([1.0, 2.0, 0.5], 0.6)
FACE_NOTE = "48-texel faces, ten 64-px views"


def color_fn(points: torch.Tensor) -> torch.Tensor:
    p = points.double()
    return 0.5 + 0.4 * torch.stack([torch.sin(3 * p[:, 0] + 0.5), torch.cos(2.5 * p[:, 1]),
                                    torch.sin(2 * p[:, 2] + 1)], dim=-1)


def shapes():
    two_c, two_r = [[-0.35, 0.0, 0.0], [0.35, 0.1, 0.0]], [0.55, 0.5]
    return {
        "sphere": (A.sphere_sdf([0.1, 0, 0], 0.8),
                   dict(center=[0.1, 0, 0], half_extents=[0.85] * 3),
                   lambda c: A.trace_spheres(c, [[0.1, 0, 0]], [0.8]), [0.1, 0, 0]),
        "superellipsoid": (A.superellipsoid_fn([0, 0, 0], [0.9, 0.6, 0.5], 4, SUPER_R),
                           dict(center=[0, 0, 0], half_extents=[0.92, 0.62, 0.52],
                                rotation=SUPER_R),
                           lambda c: A.trace_superellipsoid(c, [0, 0, 0], [0.9, 0.6, 0.5], 4,
                                                            SUPER_R), [0, 0, 0]),
        "two_spheres": (A.spheres_sdf(two_c, two_r),
                        dict(center=[0, 0.05, 0], half_extents=[0.92, 0.62, 0.57]),
                        lambda c: A.trace_spheres(c, two_c, two_r), [0, 0.05, 0]),
    }


def truth_color(hit) -> torch.Tensor:
    b, _, h, w = hit.points.shape
    c = color_fn(torch.nan_to_num(hit.points).permute(0, 2, 3, 1).reshape(-1, 3))
    c = c.reshape(b, h, w, 3).permute(0, 3, 1, 2)
    return torch.where(hit.mask, c, torch.zeros_like(c))


def view_camera(batch_eyes, size=256, focal=None, target=(0.0, 0.0, 0.0)) -> Camera:
    focal = focal or 0.95 * size
    K = torch.tensor([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1.0]])
    eyes = torch.tensor(batch_eyes, dtype=torch.float32).reshape(-1, 3)
    tgt = torch.tensor(target, dtype=torch.float32).expand(len(eyes), 3)
    return Camera.look_at(eyes, tgt, torch.tensor([0.2, 1.0, 0.1]).expand(len(eyes), 3), K,
                          (size, size))


@contextlib.contextmanager
def per_group_path():
    """``render_object`` by the per-group path inside the block: one ``render`` call per
    group of faces and the torch z-composite, what it ran before the fused path (and still
    runs for lit shadings, gradients, other backends and margins)."""
    real = rendering._fused_applies
    rendering._fused_applies = lambda *args, **kwargs: False
    try:
        yield
    finally:
        rendering._fused_applies = real


def speed(quick: bool) -> tuple[list, dict]:
    sdf, box, _, _ = shapes()["superellipsoid"]
    with threads(1):
        build = time_call(lambda: object_from_sdf(sdf, resolution=128, color_fn=color_fn, **box),
                          repeats=1 if quick else 3, warmup=0)
        obj = object_from_sdf(sdf, resolution=128, color_fn=color_fn, **box)
        cam = view_camera([[2.2, 1.4, 2.6]])
        # One relief texture with the same number of texels, seen obliquely, same view size.
        v, u = torch.meshgrid(torch.linspace(0, 1, 256), torch.linspace(0, 1, 384),
                              indexing="ij")
        disp = (0.5 + 0.5 * torch.sin(9 * u) * torch.cos(7 * v))[None, None] * 0.8
        tex = ReliefTexture(torch.rand(1, 3, 256, 384), disp)
        frame = ReliefFrame.from_quad([0.0, 0.0, 0.0], (1.5, 1.0), height_scale=0.2)
        cam_tex = Camera.look_at([[0.6, -0.5, -1.9]], [[0.0, 0.0, 0.0]], [[0.0, -1.0, 0.0]],
                                 cam.K, (256, 256))

        def object_per_group():
            with per_group_path():
                render_object(obj, cam)

        # Paired in one process (benchmarks/_common.py: time_paired): every ratio compares
        # the object with the texture within one round, the same moment of a shared machine.
        paired = time_paired({
            "texture": lambda: render(tex, frame, cam_tex),
            "object": lambda: render_object(obj, cam),
            "object_nearest": lambda: render_object(obj, cam, face_select="nearest"),
            "object_per_group": object_per_group,
        }, "texture", rounds=8 if quick else 40, block=5, budget_s=10.0 if quick else 120.0)
        ring = A.ring_cameras([0, 0, 0], 3.6, (256, 256), 0.95 * 256,
                              elevations=(-50.0, -10.0, 30.0, 70.0), azimuths=4)
        t_16 = time_call(lambda: render_object(obj, ring), repeats=2 if quick else 5, warmup=1)
        singles = [Camera(ring.expand(16).K[i:i + 1], ring.R[i:i + 1], ring.t[i:i + 1],
                          ring.size) for i in range(16)]
        t_16s = time_call(lambda: [render_object(obj, c) for c in singles],
                          repeats=2 if quick else 5, warmup=1)
    faces_seen = int(render_object(obj, cam).face.unique().ge(0).sum())
    texture_ms = paired["texture"]["median_ms"]

    def ratio(name):
        r = paired[name]
        return f"{r['ratio_median']:.2f} [{r['ratio_q1']:.2f}, {r['ratio_q3']:.2f}]"

    rows = [
        ["object_from_sdf (6 x 128^2 faces)", build["median_ms"], "-"],
        [f"render_object, 1 view ({faces_seen} faces drawn)", paired["object"]["median_ms"],
         ratio("object")],
        ["render_object face_select=nearest", paired["object_nearest"]["median_ms"],
         ratio("object_nearest")],
        ["render_object, per-group path (before)", paired["object_per_group"]["median_ms"],
         ratio("object_per_group")],
        ["render, one 384x256 texture (same texels)", texture_ms, "1.00"],
        ["render_object, 16 views in one call", t_16["median_ms"],
         f"{t_16['median_ms'] / texture_ms:.2f} (unpaired)"],
        ["render_object, 16 single calls", t_16s["median_ms"],
         f"{t_16s['median_ms'] / texture_ms:.2f} (unpaired)"],
    ]
    payload = {"build_ms": build, "object_ms": paired["object"],
               "object_nearest_ms": paired["object_nearest"],
               "object_per_group_ms": paired["object_per_group"],
               "texture_ms": paired["texture"], "object_16_views_ms": t_16,
               "object_16_single_ms": t_16s, "faces_drawn": faces_seen,
               "ratio_note": "ratio_* keys: object / texture per paired round "
                             "(median, quartiles; benchmarks/_common.py time_paired)"}
    return rows, payload


def fidelity(quick: bool) -> tuple[list, dict]:
    rows, payload = [], {}
    configs = [(48, 80), (64, 96)] + ([] if quick else [(128, 256)])
    for name, (sdf, box, trace, target) in shapes().items():
        for res, view in configs:
            obj = object_from_sdf(sdf, resolution=res, color_fn=color_fn, **box)
            cam = A.ring_cameras(target, 3.5, (view, view), float(view))
            truth = trace(cam)
            m = A.compare(render_object(obj, cam), truth, truth_color(truth))
            row = [name, res, view, float(m["iou"].min()), float(m["depth_within"].min()),
                   float(m["depth_within_interior"].min()), float(m["depth_median"].max()),
                   float(m["psnr"].median()), float(m["psnr"].min())]
            rows.append(row[:3] + [f"{x:.4f}" for x in row[3:6]] + [f"{row[6]:.2e}"]
                        + [f"{x:.1f}" for x in row[7:]])
            payload[f"{name}_{res}_{view}"] = dict(zip(
                ["shape", "face", "view", "iou_min", "depth_within_min",
                 "depth_within_interior_min", "depth_median_rel_max", "psnr_median",
                 "psnr_min"], row, strict=True))
    return rows, payload


def nonconvex(res: int = 48, view: int = 64) -> tuple[list, dict]:
    """Non-convex shapes (``tests.analytic.nonconvex_shapes``) judged on the held surface
    (``held_by_faces``/``held_metrics``), ten views as ``tests/test_objects_nonconvex.py``."""
    from tests.test_objects_nonconvex import views

    rows, payload = [], {}
    for name, shape in A.nonconvex_shapes().items():
        obj = object_from_sdf(shape["sdf"], resolution=res, color_fn=color_fn, **shape["box"])
        cam = views(shape["target"])
        truth = A.trace_rays(cam, shape["rays"])
        held = A.held_by_faces(truth, shape["rays"], **shape["box"])
        # Pixels within half a projected texel of the held silhouette (rim quantisation).
        band = A.rim_band(cam, shape["rays"], texel=2 * max(shape["box"]["half_extents"]) / res,
                          **shape["box"])
        for method in ("mesh", "splat"):
            out = render_object(obj, cam, method=method)
            m = A.held_metrics(out, truth, held, truth_color(truth))
            mb = A.held_metrics(out, truth, held, truth_color(truth), exclude=band)
            row = [name, method, float(m["iou"].min()), float(mb["iou"].min()),
                   float(m["psnr"].min()), float(m["psnr"].median())]
            rows.append(row[:2] + [f"{row[2]:.4f}", f"{row[3]:.4f}", f"{row[4]:.1f}",
                                   f"{row[5]:.1f}"])
            payload[f"{name}_{method}"] = dict(zip(["shape", "method", "iou_min",
                                                    "iou_min_outside_rim_band", "psnr_min",
                                                    "psnr_median"], row, strict=True))
    return rows, payload


def to_png(path: Path, image: torch.Tensor) -> None:
    from reliefops.io import write_image

    array = image.detach().clamp(0, 1).permute(1, 2, 0).cpu().numpy().astype(np.float32)
    write_image(path, array, bits=8)


def gallery(out_dir: Path) -> list[Path]:
    """A turning object (strip of 8 views, lit) and a composite with a polygon scene."""
    from reliefops.types import DirectionalLight

    out_dir.mkdir(parents=True, exist_ok=True)
    two_c, two_r = [[-0.35, 0.0, 0.0], [0.35, 0.1, 0.0]], [0.55, 0.5]
    obj = object_from_sdf(A.spheres_sdf(two_c, two_r), [0, 0.05, 0], [0.92, 0.62, 0.57],
                          SUPER_R.float(), resolution=96, color_fn=color_fn, normals=True)
    angles = torch.arange(8) * (2 * np.pi / 8)
    eyes = torch.stack([3.2 * torch.cos(angles), 0.9 * torch.ones(8), 3.2 * torch.sin(angles)],
                       -1)
    cam = view_camera(eyes.tolist(), size=160, focal=150.0, target=(0.0, 0.05, 0.0))
    sun = DirectionalLight(torch.tensor([0.4, 0.8, 0.45]), torch.ones(3))
    turn = render_object(obj, cam, shading="lambert", lights=sun, ambient=0.25)
    background = torch.tensor([0.12, 0.12, 0.15])[:, None, None]
    frames = torch.where(turn.mask, turn.color, background)
    strip = torch.cat(list(frames), dim=-1)
    paths = [out_dir / "objects_turntable.png"]
    to_png(paths[0], strip)

    # Polygon scene: a checkered floor and a tilted wall that cuts through the object,
    # "rasterised" per pixel as ray-plane intersections (colour + camera z, like any
    # rasteriser's colour and depth buffers).
    cam1 = view_camera([[2.4, 1.5, 2.9]], size=256, focal=240.0, target=(0.0, 0.0, 0.0))
    relief = render_object(obj, cam1, shading="lambert", lights=sun, ambient=0.25)
    floor = A.trace_plane(cam1, [0.0, -0.45, 0.0], [0.0, 1.0, 0.0])
    wall = A.trace_plane(cam1, [0.05, 0.0, 0.0], [1.0, 0.05, 0.25])
    fp = torch.nan_to_num(floor.points[0])
    checker = ((torch.floor(fp[0] * 2.5) + torch.floor(fp[2] * 2.5)) % 2)[None]
    floor_col = (0.35 + 0.4 * checker).expand(3, -1, -1)
    wall_col = torch.tensor([0.55, 0.65, 0.85])[:, None, None].expand(3, 256, 256)
    wall_front = wall.depth[0] < floor.depth[0]
    scene_z = torch.minimum(wall.depth[0], floor.depth[0])[None].float()
    scene_c = torch.where(wall_front, wall_col, floor_col)[None].float()
    scene_c = torch.where(torch.isfinite(scene_z), scene_c, background[None])
    comp = composite(relief, scene_c, scene_z)
    paths.append(out_dir / "objects_composite.png")
    to_png(paths[1], torch.where(comp.mask, comp.color, background)[0])
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, no 128px rows")
    parser.add_argument("--gallery", action="store_true", help="write docs/img pictures")
    args = parser.parse_args(argv)
    info = machine_info()
    print(machine_line(info))
    rows, speed_payload = speed(args.quick)
    print("\nSpeed, single-threaded (one 256x256 view):")
    print(table(rows, ["work", "median ms", "x single texture, paired median [q1, q3]"]))
    frows, fid_payload = fidelity(args.quick)
    print("\nFidelity against the analytic ray trace (16 views all around):")
    print(table(frows, ["shape", "face px", "view px", "IoU min", "depth<=0.5% min",
                        "interior min", "median rel err max", "PSNR median", "PSNR min"]))
    nrows, nc_payload = nonconvex()
    print(f"\nNon-convex shapes on the held surface ({FACE_NOTE}):")
    print(table(nrows, ["shape", "method", "IoU min", "IoU min outside rim band", "PSNR min",
                        "PSNR median"]))
    path = write_json("objects", {"machine": info, "speed": speed_payload,
                                  "fidelity": fid_payload, "nonconvex": nc_payload})
    print(f"\nwrote {path}")
    if args.gallery:
        for p in gallery(Path(__file__).resolve().parent.parent / "docs" / "img"):
            print(f"wrote {p} ({p.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
