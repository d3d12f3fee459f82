"""RGB-D frame warping: ``ro.warp_frame`` against ``cv2.warpFrame`` and kornia, on their job.

The scene: the benchmark relief (``_common.bench_texture``) ray-traced
(``tests/groundtruth.py``) from the head-on reference camera (``_common.head_on_camera``)
into a source RGB-D frame (camera-z depth, 0 where empty; colour as float and as uint8 for
warpFrame) and from the typical oblique camera (``_common.bench_camera``, 40 degrees from the
normal) into the target's truth.  Each peer warps the source frame into the target:

* ``reliefops warp_frame``: the frame as a torn, rasterised pixel grid (defaults);
* ``cv2.warpFrame``: forward splat of each pixel to its nearest target pixel with a z-test;
* ``kornia warp_frame_depth``: backward warp, *given the target's true depth* (which a user
  of an RGB-D frame does not have: the peer is handed the hardest part for free).

Judged on the target pixels whose surface point the source sees (``visible``: the truth's
point, projected into the source, lies within 0.5 % of the source truth's depth at one of the
four source pixels around it):

* PSNR (dB) over the pixels a peer draws that are visible;
* IoU of the peer's mask with ``visible``;
* stretched: the share of the pixels a peer draws whose truth is a surface the source does
  not see (drawn across a tear), in % of the pixels it draws.

Speed: each peer against ``cv2.warpFrame`` paired in one process (``_common.time_paired``),
single-threaded, at 256x256 (the scene above) and 640x480 (the same relief rendered into a
640x480 source by ``ro.render``, warped to a 640x480 oblique view).  Targets (issue 17):
PSNR >= 35 dB, IoU >= 0.98, stretched <= 0.1 %, time <= 3x warpFrame at 256x256.

Run: ``python benchmarks/rgbd.py [--quick] [--out PATH]``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402

import reliefops as ro  # noqa: E402

TARGETS = {"psnr_db": 35.0, "iou": 0.98, "stretched_pct": 0.1, "ratio_256": 3.0}
VISIBLE_TOLERANCE = 0.005


# -- the scene ---------------------------------------------------------------------------------

def pose(cam) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cam.R[0].double().numpy()
    T[:3, 3] = cam.t[0].double().numpy()
    return T


def source_frame(truth) -> dict:
    """The RGB-D frame of a ray-traced (or rendered) source view."""
    mask = truth.mask[0, 0].numpy()
    depth = torch.where(truth.mask, truth.depth, torch.zeros_like(truth.depth))
    color = (truth.color * truth.mask).to(torch.float32)
    color_u8 = np.clip(np.rint(color[0].permute(1, 2, 0).numpy() * 255.0), 0, 255)
    return {"depth": depth.to(torch.float32), "color": color,
            "depth_np": np.ascontiguousarray(depth[0, 0].numpy().astype(np.float32)),
            "color_u8": np.ascontiguousarray(color_u8.astype(np.uint8)),
            "mask_u8": mask.astype(np.uint8) * 255}


def on_source_surface(depth_dst, dst_cam, truth_src, src_cam, four: bool = False
                      ) -> torch.Tensor:
    """Target pixels whose point (the pixel's ray at ``depth_dst``, camera z) lies on the
    surface the source sees: projected into the source, within ``VISIBLE_TOLERANCE`` of the
    source truth's depth at the source pixel whose footprint holds it (the nearest pixel
    centre), or, with ``four``, at one of the four source pixels around it (lenient: a
    point up to a pixel beyond the outermost sample counts)."""
    h_dst, w_dst = depth_dst.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(h_dst, dtype=torch.float64),
                            torch.arange(w_dst, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)
    d = depth_dst[0, 0].double().reshape(1, -1)
    finite = torch.isfinite(d) & (d > 0)
    x_dst = torch.linalg.solve(dst_cam.K[0].double(), pix) * torch.where(finite, d, 0 * d)
    X = dst_cam.R[0].double().T @ (x_dst - dst_cam.t[0].double()[:, None])  # world
    xc = src_cam.R[0].double() @ X + src_cam.t[0].double()[:, None]
    proj = src_cam.K[0].double() @ xc
    z = xc[2]
    x, y = proj[0] / z, proj[1] / z
    h, w = truth_src.depth.shape[-2:]
    src_depth = truth_src.depth[0, 0].double()
    ok = torch.zeros_like(z, dtype=torch.bool)
    if four:  # the four source pixels around the projection
        centres = [(torch.floor(x) + dx, torch.floor(y) + dy) for dx in (0, 1) for dy in (0, 1)]
    else:  # the pixel whose footprint holds it
        centres = [(torch.floor(x + 0.5), torch.floor(y + 0.5))]
    for cx, cy in centres:
        inside = (cx >= 0) & (cx <= w - 1) & (cy >= 0) & (cy <= h - 1) & (z > 0)
        ci = torch.where(inside, cx, torch.zeros_like(cx)).long()
        ri = torch.where(inside, cy, torch.zeros_like(cy)).long()
        ok |= inside & ((src_depth[ri, ci] - z).abs() <= VISIBLE_TOLERANCE * z)
    return (ok & finite[0]).reshape(1, 1, h_dst, w_dst)


def judge(color, mask, depth, truth, visible, dst_cam, truth_src, src_cam,
          visible_four=None) -> dict:
    """PSNR and IoU against the visible truth; the shares of the drawn pixels that are
    stretched (their point is on no surface the source sees: drawn across a tear) and
    occluded (their point is on the source's surface, but in the target a surface the source
    does not hold is in front of it)."""
    drawn = int(mask.sum())
    on_surface = on_source_surface(depth, dst_cam, truth_src, src_cam)
    stretched = int((mask & ~on_surface).sum())
    occluded = int((mask & on_surface & truth.mask & ~visible).sum())
    return {"psnr_db": C.psnr(color, truth.color.to(color.dtype), mask & visible),
            "iou": C.iou(mask, visible),
            "iou_four": C.iou(mask, visible_four) if visible_four is not None else math.nan,
            "stretched_pct": 100.0 * stretched / max(drawn, 1),
            "occluded_pct": 100.0 * occluded / max(drawn, 1), "drawn": drawn}


# -- the peers ---------------------------------------------------------------------------------

def ours_call(src, K, T, size, **options):
    return lambda: ro.warp_frame(src["color"], src["depth"], K, T, size=size, **options)


def warpframe_call(src, Rt, K):
    return lambda: cv2.warpFrame(src["depth_np"], src["color_u8"], src["mask_u8"], Rt, K)


def warpframe_result(src, Rt, K):
    depth, color, mask = cv2.warpFrame(src["depth_np"], src["color_u8"], src["mask_u8"], Rt, K)
    color_t = torch.from_numpy(color.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    valid = (mask > 0) & np.isfinite(depth) & (depth > 0)
    return color_t, torch.from_numpy(valid)[None, None], torch.from_numpy(depth)[None, None]


def kornia_call(src, Rt, K, truth):
    from kornia.geometry.depth import warp_frame_depth

    depth = torch.where(truth.mask, truth.depth, torch.ones_like(truth.depth)).to(torch.float32)
    rgba = torch.cat([src["color"], (src["depth"] > 0).to(torch.float32)], dim=1)
    src_trans_dst = torch.from_numpy(np.linalg.inv(Rt)).to(torch.float32)[None]
    K_t = torch.from_numpy(K).to(torch.float32)[None]
    return lambda: warp_frame_depth(rgba, depth, src_trans_dst, K_t)


def kornia_result(call, truth):
    warped = call()
    alpha = warped[:, 3:4]
    return warped[:, :3] / alpha.clamp_min(1e-6), truth.mask & (alpha > 0.5), truth.depth


# -- run ---------------------------------------------------------------------------------------

def scene_256():
    tex, frame = C.bench_texture(256), C.bench_frame()
    return tex, frame, C.head_on_camera(256), C.bench_camera(256)


def scene_640():
    """The relief in a 640x480 source and a 640x480 oblique target (rendered by ro.render:
    used for speed only)."""
    tex, frame = C.bench_texture((480, 640)), C.bench_frame()
    focal = 0.75 * 640 * 1.6
    K = torch.tensor([[focal, 0, 319.5], [0, focal, 239.5], [0, 0, 1]])
    up = torch.tensor([0.0, -1.0, 0.0])
    src = ro.Camera.look_at([0.0, 0.0, -1.6 * 0.75 / 0.98], [0.0, 0, 0], up, K, (480, 640))
    dst = ro.Camera.look_at(C.orbit_eye(35.0, 40.0), [0.0, 0, 0], up, K, (480, 640))
    return tex, frame, src, dst


def run(quick: bool = False) -> dict:
    start = time.perf_counter()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    gt = C.import_groundtruth()
    tex, frame, src_cam, dst_cam = scene_256()
    truth_src = C.cached_truth(tex, frame, src_cam, gt)
    truth_dst = C.cached_truth(tex, frame, dst_cam, gt)
    src = source_frame(truth_src)
    visible = on_source_surface(truth_dst.depth, dst_cam, truth_src, src_cam) & truth_dst.mask
    visible_four = (on_source_surface(truth_dst.depth, dst_cam, truth_src, src_cam, four=True)
                    & truth_dst.mask)
    Rt = pose(dst_cam) @ np.linalg.inv(pose(src_cam))
    K_np = src_cam.K[0].double().numpy()
    K_t = src_cam.K[:1].to(torch.float32)
    T_t = torch.from_numpy(Rt).to(torch.float32)[None]
    size = tuple(dst_cam.size)

    rows = []

    def judged(color, mask, depth):
        return judge(color, mask, depth, truth_dst, visible, dst_cam, truth_src, src_cam,
                     visible_four)

    ours = ours_call(src, K_t, T_t, size)()
    rows.append({"name": "reliefops warp_frame", "variant": "mesh, torn (defaults)",
                 **judged(ours.color, ours.mask, ours.depth)})
    no_tear = ours_call(src, K_t, T_t, size, max_depth_ratio=None, min_angle_deg=None)()
    rows.append({"name": "reliefops warp_frame", "variant": "mesh, no tears",
                 **judged(no_tear.color, no_tear.mask, no_tear.depth)})
    filled = ours_call(src, K_t, T_t, size, fill="far_side")()
    rows.append({"name": "reliefops warp_frame", "variant": 'fill="far_side" (mask or filled)',
                 **judged(filled.color, filled.mask | filled.filled, filled.depth)})
    color, mask, depth = warpframe_result(src, Rt, K_np)
    rows.append({"name": "cv2.warpFrame", "variant": "u8, nearest splat",
                 **judged(color, mask, depth)})
    kcall = kornia_call(src, Rt, K_np, truth_dst)
    color, mask, depth = kornia_result(kcall, truth_dst)
    rows.append({"name": "kornia warp_frame_depth", "variant": "given the true target depth",
                 **judged(color, mask, depth)})

    # the tear rule's settings, measured (the defaults are chosen from this sweep)
    sweep = []
    for ratio in (0.005, 0.01, 0.015, 0.02, 0.04, None):
        for angle in (None, 6.0, 12.0, 18.0):
            out = ours_call(src, K_t, T_t, size, max_depth_ratio=ratio, min_angle_deg=angle)()
            sweep.append({"max_depth_ratio": ratio, "min_angle_deg": angle,
                          **judged(out.color, out.mask, out.depth)})

    rounds = 5 if quick else 30
    speed = []
    calls = {"warpFrame": warpframe_call(src, Rt, K_np), "warp_frame": ours_call(src, K_t, T_t,
                                                                                  size),
             "kornia": kcall}
    timing = C.time_paired(calls, "warpFrame", rounds=rounds, warmup=3)
    for name, t in timing.items():
        speed.append({"size": "256x256", "name": name, "median_ms": t["median_ms"],
                      "ratio_to_warpFrame": t["ratio_median"],
                      "ratio_q1": t["ratio_q1"], "ratio_q3": t["ratio_q3"]})
    tex6, frame6, src6, dst6 = scene_640()
    r6 = ro.render(tex6, frame6, src6)
    src_640 = source_frame(r6)
    Rt6 = pose(dst6) @ np.linalg.inv(pose(src6))
    calls = {"warpFrame": warpframe_call(src_640, Rt6, src6.K[0].double().numpy()),
             "warp_frame": ours_call(src_640, src6.K[:1], torch.from_numpy(Rt6).float()[None],
                                     tuple(dst6.size))}
    timing = C.time_paired(calls, "warpFrame", rounds=max(3, rounds // 2), warmup=2)
    for name, t in timing.items():
        speed.append({"size": "640x480", "name": name, "median_ms": t["median_ms"],
                      "ratio_to_warpFrame": t["ratio_median"],
                      "ratio_q1": t["ratio_q1"], "ratio_q3": t["ratio_q3"]})

    figure(src, truth_dst, visible, ours, warpframe_result(src, Rt, K_np),
           kornia_result(kcall, truth_dst))

    ratio_256 = next(s["ratio_to_warpFrame"] for s in speed
                     if s["size"] == "256x256" and s["name"] == "warp_frame")
    best = rows[0]
    met = {"psnr_db": best["psnr_db"] >= TARGETS["psnr_db"],
           "iou": best["iou"] >= TARGETS["iou"],
           "stretched_pct": best["stretched_pct"] <= TARGETS["stretched_pct"],
           "ratio_256": ratio_256 <= TARGETS["ratio_256"]}
    return {"benchmark": "rgbd", "quick": quick, "machine": C.machine_info(),
            "setup": {"source": "ray-traced head-on 256x256 (the quad spans 98 %)",
                      "target": "ray-traced oblique 256x256, 40 degrees from the normal",
                      "visible_tolerance": VISIBLE_TOLERANCE,
                      "visible_pixels": int(visible.sum()),
                      "truth_pixels": int(truth_dst.mask.sum())},
            "rows": rows, "tear_sweep": sweep, "speed": speed, "targets": TARGETS,
            "targets_met": met, "seconds": time.perf_counter() - start}


FIGURE = Path(__file__).resolve().parent.parent / "docs" / "img" / "rgbd.png"


def figure(src, truth, visible, ours, warpframe, kornia, path=FIGURE) -> Path:
    """``docs/img/rgbd.png``: source, cv2.warpFrame, kornia (given the true target depth),
    ours, the ray-traced truth; below each warp, its errors (red: drawn across a tear,
    i.e. not the surface the source sees; green: visible in the source but not drawn)."""
    def rgb(color, mask):
        img = (color[0] * mask[0]).clamp(0, 1).permute(1, 2, 0).double().numpy()
        return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)

    def errors(mask):
        img = np.full((*mask.shape[-2:], 3), 24, np.uint8)
        m, v = mask[0, 0].numpy(), visible[0, 0].numpy()
        img[m & v] = (110, 110, 110)
        img[m & ~v] = (230, 40, 40)
        img[~m & v] = (40, 200, 40)
        return img

    src_mask = src["depth"] > 0
    panels = [("source RGB-D", rgb(src["color"], src_mask), None),
              ("cv2.warpFrame", rgb(warpframe[0], warpframe[1]), errors(warpframe[1])),
              ("kornia (true depth)", rgb(kornia[0], kornia[1]), errors(kornia[1])),
              ("ro.warp_frame", rgb(ours.color, ours.mask), errors(ours.mask)),
              ("truth (ray-traced)", rgb(truth.color, truth.mask), errors(visible))]
    h, w = panels[0][1].shape[:2]
    pad, label = 6, 22
    canvas = np.full((label + 2 * h + pad, len(panels) * (w + pad) - pad, 3), 255, np.uint8)
    for k, (name, top, bottom) in enumerate(panels):
        x0 = k * (w + pad)
        canvas[label:label + h, x0:x0 + w] = top
        if bottom is not None:
            canvas[label + h + pad:label + 2 * h + pad, x0:x0 + w] = bottom
        cv2.putText(canvas, name, (x0 + 4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    return path


def report(result: dict) -> str:
    rows = [[r["name"], r["variant"], r["psnr_db"], f"{r['iou']:.4f}",
             f"{r['iou_four']:.4f}", r["stretched_pct"], r["occluded_pct"]]
            for r in result["rows"]]
    lines = ["### fidelity (256x256, pixels visible in the source)", "",
             C.table(rows, ["peer", "variant", "PSNR dB", "IoU", "IoU (lenient)",
                            "stretched %", "occluded %"]), ""]
    sweep = [[str(s["max_depth_ratio"]), str(s["min_angle_deg"]), s["psnr_db"],
              f"{s['iou']:.4f}",
              s["stretched_pct"], s["occluded_pct"]] for s in result["tear_sweep"]]
    lines += ["### the tear rule", "",
              C.table(sweep, ["max_depth_ratio", "min_angle_deg", "PSNR dB", "IoU",
                              "stretched %", "occluded %"]), ""]
    speed = [[s["size"], s["name"], s["median_ms"], s["ratio_to_warpFrame"],
              f"{s['ratio_q1']:.2f}-{s['ratio_q3']:.2f}"] for s in result["speed"]]
    lines += ["### speed (1 thread, paired with cv2.warpFrame)", "",
              C.table(speed, ["size", "call", "median ms", "x warpFrame", "quartiles"]), "",
              "targets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}"
                                      for k, v in result["targets_met"].items()),
              C.machine_line(result["machine"])]
    return "\n".join(lines)


def main(argv=None) -> int:
    return C.script_main("rgbd", __doc__, run, report, "fewer timing rounds", argv)


if __name__ == "__main__":
    sys.exit(main())
