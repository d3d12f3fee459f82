"""reliefops ``mesh`` against the exact peers, on the same work.

The benchmark scene (``_common.bench_texture(256)`` / ``bench_frame`` / ``bench_camera(256)``:
a 256x256 height field into a 256x256 view), and for every contender the same surface: the
two-triangles-per-cell mesh that ``render(method="mesh")`` rasterises
(``benchmarks/_relief_mesh.py``: texel-centre vertices plus the border ring, reliefops'
diagonals, in world coordinates), one ray per pixel centre (OpenCV pinhole: centres at
integers, direction ``R^T K^-1 (x, y, 1)`` from the camera centre), the colour fetched
bilinearly at the hit's texel coordinates (the barycentric interpolation of the triangle's
vertex ``(u, v)``, then reliefops' ``grid_sample`` fetch).  Back-facing hits are empty, as
``mesh`` culls back faces.

Contenders, each timed single-threaded (``torch.set_num_threads(1)``,
``cv2.setNumThreads(1)`` and the peer's own thread setting at 1) and paired with
``ro.render(tex, frame, cam, method="mesh")`` in one process (``_common.time_paired``: one
series per contender, alternating blocks, the median and quartiles of the rounds' ratios):

- **Mitsuba 3** (``llvm_ad_rgb``; ``scalar_rgb`` only when the LLVM backend is missing): the
  mesh built once (set-up, reported apart), ``scene.ray_intersect_preliminary`` on the pixel
  rays; *cast* = the intersection alone on rays already in Mitsuba's arrays, *pipeline* =
  ray generation + intersection + interpolation + fetch;
- **Open3D** ``o3d.t.geometry.RaycastingScene``: likewise (``cast_rays(nthreads=1)``; its BVH
  is built on the first query, which the set-up includes);
- **NVIDIA Warp** ``wp.mesh_query_ray`` in a CPU kernel (serial): likewise;
- **cv2.warpFrame** and **kornia** ``warp_frame_depth``: ``benchmarks/speed.py``'s RGB-D
  peers (its functions), inexact: they warp a ray-traced RGB-D frame, they do not intersect
  the relief.

Agreement with ``mesh`` (each contender's own output on the view): PSNR of the colour over the
pixels both cover, IoU of the coverage, max and median relative depth error.  An exact peer
intersecting the same triangles agrees to about 120 dB (float32 rounding).

The batch comparison: 64 views (azimuths 0, 5.625, ..., 354.375 degrees) in one ``render``
call against each exact peer's one cast of all 64 x 65536 rays, ms per view.

The peers are the optional extra ``reliefops[bench]`` (``pip install -e ".[bench]"``); without
one, its rows say why and the rest still run.

Run: ``python benchmarks/peers.py [--quick] [--out PATH]``; writes
``benchmarks/results/peers.json``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common as C  # noqa: E402
import _relief_mesh as M  # noqa: E402
import speed  # noqa: E402

import reliefops as ro  # noqa: E402

VIEW = 256
BATCH_VIEWS = 64
REFERENCE = "reliefops mesh"
# A relative depth difference above this is another surface seen, not float32 rounding.
DEPTH_DIFFERS = 1e-4


class PeerUnavailable(Exception):
    """A peer that cannot run here; the message is the reason the table shows."""


# -- the exact peers -------------------------------------------------------------------------

class MitsubaPeer:
    """Mitsuba 3's ray intersection over the relief mesh (built once, in ``__init__``)."""

    name = "Mitsuba 3"

    def __init__(self, mesh: M.ReliefMesh):
        try:
            import drjit as dr
            import mitsuba as mi
        except Exception as error:  # not installed, or its native libraries do not load
            raise PeerUnavailable(f"mitsuba not importable ({type(error).__name__}: "
                                  f"{error})"[:160]) from error
        self.note = ""
        try:
            mi.set_variant("llvm_ad_rgb")
            # A first kernel: the variant is accepted even where libLLVM is missing.
            dr.eval(dr.arange(mi.Float, 4))
        except Exception as error:
            mi.set_variant("scalar_rgb")
            self.note = (f"scalar_rgb: llvm_ad_rgb unavailable ({type(error).__name__}); "
                         "one Python call per ray")
        self.mi, self.dr = mi, dr
        self.variant = mi.variant()
        self.scalar = self.variant.startswith("scalar")
        if not self.scalar:
            dr.set_thread_count(1)  # drjit's pool runs the intersection kernels
        self.version = mi.__version__
        started = time.perf_counter()  # the set-up: the imports and the variant are not in it
        shape = mi.Mesh("relief", mesh.vertices.shape[0], mesh.triangles.shape[0],
                        has_vertex_normals=False, has_vertex_texcoords=False)
        params = mi.traverse(shape)
        # The parameters' own array types: mi.Float in the vectorised variants, a dynamic
        # array in the scalar ones (where mi.Float is one number).
        params["vertex_positions"] = type(params["vertex_positions"])(
            mesh.vertices.astype(np.float32).ravel())
        params["faces"] = type(params["faces"])(mesh.triangles.astype(np.uint32).ravel())
        params.update()
        self.scene = mi.load_dict({"type": "scene", "relief": shape})
        # The first query (the intersection kernel traced and compiled) belongs to set-up.
        self.cast(self.rays(torch.zeros(1, 1, 3), torch.tensor([[[0.0, 0.0, 1.0]]])))
        self.setup_ms = (time.perf_counter() - started) * 1e3

    def rays(self, origins: torch.Tensor, directions: torch.Tensor):
        """``(B, R, 3)`` torch rays as Mitsuba's (evaluated arrays, or a list when scalar)."""
        mi = self.mi
        o = origins.reshape(-1, 3).numpy()
        d = directions.reshape(-1, 3).numpy()
        if self.scalar:
            return [mi.Ray3f(mi.Point3f(*map(float, a)), mi.Vector3f(*map(float, b)))
                    for a, b in zip(o, d, strict=True)]
        ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]),
                       mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
        self.dr.eval(ray)
        return ray

    def cast(self, rays):
        """The nearest hits, evaluated (the kernel has run when this returns)."""
        if self.scalar:
            return [self.scene.ray_intersect_preliminary(ray) for ray in rays]
        hit = self.scene.ray_intersect_preliminary(rays)
        self.dr.eval(hit.t, hit.prim_index, hit.prim_uv)
        self.dr.sync_thread()
        return hit

    def hits(self, found, batch: int, rows: int, cols: int) -> M.Hits:
        shape = (batch, rows, cols)
        if self.scalar:
            t = torch.tensor([float(h.t) for h in found])
            prim = torch.tensor([int(h.prim_index) for h in found])
            uv = torch.tensor([[float(h.prim_uv[0]), float(h.prim_uv[1])] for h in found])
        else:
            t = found.t.torch()
            prim = found.prim_index.torch().to(torch.int64)
            uv = found.prim_uv.torch().T  # (2, R) -> (R, 2)
        return M.Hits(t.reshape(shape), prim.reshape(shape), uv.reshape(*shape, 2))


class Open3DPeer:
    """Open3D's ``RaycastingScene`` over the relief mesh (built in ``__init__``)."""

    name = "Open3D"

    def __init__(self, mesh: M.ReliefMesh):
        try:
            import open3d as o3d
        except Exception as error:  # e.g. OSError/ImportError: libusb-1.0.so.0 missing
            raise PeerUnavailable(f"open3d not importable ({type(error).__name__}: "
                                  f"{error})"[:160]) from error
        self.o3d = o3d
        self.version = o3d.__version__
        self.note = ""
        self.variant = "RaycastingScene"
        self.scalar = False
        started = time.perf_counter()
        # One thread for the BVH build too, like the casts (the set-up is single-threaded).
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=1)
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        # Open3D builds its BVH on the first query: part of the set-up.
        self.cast(self.rays(torch.zeros(1, 1, 3), torch.tensor([[[0.0, 0.0, 1.0]]])))
        self.setup_ms = (time.perf_counter() - started) * 1e3

    def rays(self, origins: torch.Tensor, directions: torch.Tensor):
        rays = torch.cat([origins, directions], dim=-1).reshape(-1, 6).contiguous()
        return self.o3d.core.Tensor.from_numpy(rays.numpy())

    def cast(self, rays):
        return self.scene.cast_rays(rays, nthreads=1)

    def hits(self, found, batch: int, rows: int, cols: int) -> M.Hits:
        shape = (batch, rows, cols)
        t = torch.from_numpy(found["t_hit"].numpy())
        prim = torch.from_numpy(found["primitive_ids"].numpy().astype(np.int64))
        uv = torch.from_numpy(found["primitive_uvs"].numpy())
        return M.Hits(t.reshape(shape), prim.reshape(shape), uv.reshape(*shape, 2))


class WarpPeer:
    """NVIDIA Warp's ``mesh_query_ray`` on the CPU (``benchmarks/_warp_kernels.py``).

    Warp's CPU kernels run on one thread (a serial loop over the launch), so there is no
    thread setting to make.
    """

    name = "NVIDIA Warp"

    def __init__(self, mesh: M.ReliefMesh):
        try:
            import warp as wp

            # No banner, no "module loaded" lines among the tables (the CUDA-driver warning
            # on a machine without one comes before the config is read).
            wp.config.log_level = wp.LOG_WARNING
            wp.init()
            import _warp_kernels
        except Exception as error:
            raise PeerUnavailable(f"warp not importable ({type(error).__name__}: "
                                  f"{error})"[:160]) from error
        self.wp, self.kernels = wp, _warp_kernels
        self.version = wp.__version__
        self.variant = "mesh_query_ray, cpu"
        self.scalar = False
        self.note = "kernel compiled on first use (then cached on disk), in set-up"
        started = time.perf_counter()
        self.mesh = wp.Mesh(points=wp.array(mesh.vertices.astype(np.float32), dtype=wp.vec3,
                                            device="cpu"),
                            indices=wp.array(mesh.triangles.ravel(), dtype=wp.int32,
                                             device="cpu"))
        self.cast(self.rays(torch.zeros(1, 1, 3), torch.tensor([[[0.0, 0.0, 1.0]]])))
        self.setup_ms = (time.perf_counter() - started) * 1e3

    def rays(self, origins: torch.Tensor, directions: torch.Tensor):
        wp = self.wp
        # Zero-copy views of the torch tensors (kept alive with them).
        o = origins.reshape(-1, 3).contiguous()
        d = directions.reshape(-1, 3).contiguous()
        return (o, d, wp.from_torch(o, dtype=wp.vec3), wp.from_torch(d, dtype=wp.vec3))

    def cast(self, rays):
        wp = self.wp
        count = rays[0].shape[0]
        t = wp.empty(count, dtype=float, device="cpu")
        face = wp.empty(count, dtype=wp.int32, device="cpu")
        bary = wp.empty(count, dtype=wp.vec2, device="cpu")
        wp.launch(self.kernels.cast_rays, dim=count,
                  inputs=[self.mesh.id, rays[2], rays[3], t, face, bary], device="cpu")
        wp.synchronize()
        return t, face, bary

    def hits(self, found, batch: int, rows: int, cols: int) -> M.Hits:
        shape = (batch, rows, cols)
        t, face, bary = (self.wp.to_torch(x) for x in found)
        # Warp's (u, v) weigh the first and second vertex; Hits wants the second's and
        # the third's.
        b1, b2 = bary[:, 1], 1.0 - bary[:, 0] - bary[:, 1]
        return M.Hits(t.reshape(shape), face.to(torch.int64).reshape(shape),
                      torch.stack([b1, b2], dim=-1).reshape(*shape, 2))


EXACT_PEERS = (MitsubaPeer, Open3DPeer, WarpPeer)


def pipeline(peer, finisher: M.HitFinisher, tex, cam):
    """The peer's whole render: rays from the camera, the cast, the hit-to-colour tail."""
    batch = cam.batch
    rows, cols = cam.size

    def render():
        origins, directions = M.pixel_rays(cam)
        found = peer.cast(peer.rays(origins, directions))
        return finisher(peer.hits(found, batch, rows, cols), directions, tex.color)

    return render


# -- agreement ---------------------------------------------------------------------------------

def agreement(color, mask, depth, reference) -> dict[str, float]:
    """A contender's output against ``mesh``'s (``reference``: a ``RenderResult``)."""
    both = mask & reference.mask
    figures = {"psnr_db": C.psnr(color, reference.color.to(color.dtype), both),
               "iou": C.iou(mask, reference.mask),
               "coverage_differs": int((mask != reference.mask).sum()),
               "depth_rel_max": float("nan"), "depth_rel_median": float("nan"),
               "depth_differs": None}
    if depth is not None and bool(both.any()):
        rel = ((depth.double() - reference.depth.double()).abs() / reference.depth.double())
        rel = rel[both]
        # Pixels that see another surface, not float32 rounding of the same one (~1e-7).
        figures.update(depth_rel_max=float(rel.max()), depth_rel_median=float(rel.median()),
                       depth_differs=int((rel > DEPTH_DIFFERS).sum()))
    return figures


def warpframe_agreement(rgbd, Rt, K, reference) -> dict[str, float]:
    import cv2

    warped_depth, warped_color, warped_mask = cv2.warpFrame(
        rgbd["depth"], rgbd["color_u8"], rgbd["mask_u8"], Rt, K)
    color = torch.from_numpy(warped_color.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    valid = (warped_mask > 0) & np.isfinite(warped_depth) & (warped_depth > 0)
    mask = torch.from_numpy(valid)[None, None]
    depth = torch.from_numpy(warped_depth.astype(np.float64))[None, None]
    return agreement(color, mask, depth, reference)


def kornia_agreement(rgbd, depth, pose, K, view_truth, reference) -> dict[str, float]:
    from kornia.geometry.depth import warp_frame_depth

    rgba = torch.cat([rgbd["color_float"], rgbd["mask"].to(torch.float32)], dim=1)
    warped = warp_frame_depth(rgba, depth, pose, K)
    alpha = warped[:, 3:4]
    mask = view_truth.mask & (alpha > 0.5)
    color = warped[:, :3] / alpha.clamp_min(1e-6)
    # kornia is handed the target depth (the truth's): comparing it would measure the truth.
    return agreement(color, mask, None, reference)


# -- main --------------------------------------------------------------------------------------

def _unavailable_row(name, exact, reason):
    return {"contender": name, "timed": "-", "exact": exact, "median_ms": None,
            "ratio_median": None, "ratio_q1": None, "ratio_q3": None, "setup_ms": None,
            "psnr_db": None, "iou": None, "depth_rel_max": None, "depth_rel_median": None,
            "note": f"skipped: {reason}"}


def run(quick: bool = False) -> dict:
    started = time.perf_counter()
    machine = C.machine_info()
    rounds, warmup, block = (4, 1, 3) if quick else (20, 2, 10)
    batch_views, batch_rounds = (16, 1) if quick else (BATCH_VIEWS, 3)
    budget_s = 6.0 if quick else 30.0
    tex, frame, cam = C.bench_texture(VIEW), C.bench_frame(), C.bench_camera(VIEW)
    rows_px, cols_px = cam.size

    def mesh_call(camera=cam):
        return lambda: ro.render(tex, frame, camera, method="mesh")

    with C.threads(1):
        reference = mesh_call()()
        setup_started = time.perf_counter()
        mesh = M.relief_mesh(tex, frame)
        mesh_arrays_ms = (time.perf_counter() - setup_started) * 1e3
        finisher = M.HitFinisher(mesh, tex.dtype)

        rows: list[dict] = []
        # name -> (callable, runs per block), each timed against the mesh
        contenders: dict[str, tuple] = {}
        peers = []
        for peer_type in EXACT_PEERS:
            try:
                peer = peer_type(mesh)
            except PeerUnavailable as reason:
                rows.append(_unavailable_row(peer_type.name, "yes", str(reason)))
                continue
            peers.append(peer)
            origins, directions = M.pixel_rays(cam)
            rays = peer.rays(origins, directions)
            full = pipeline(peer, finisher, tex, cam)
            out = full()
            figures = agreement(out["color"], out["mask"], out["depth"], reference)
            label = f"{peer.name} {peer.version} ({peer.variant})"
            for timed, call in (("cast", lambda peer=peer, rays=rays: peer.cast(rays)),
                                ("pipeline", full)):
                name = f"{label}: {timed}"
                # A scalar variant takes about a second per view: blocks of one.
                contenders[name] = (call, 1 if peer.scalar else block)
                rows.append({"contender": name, "timed": timed, "exact": "yes",
                             "setup_ms": peer.setup_ms, **figures, "note": peer.note})

        groundtruth = C.import_groundtruth()
        if groundtruth is None:
            for name in ("cv2.warpFrame", "kornia warp_frame_depth"):
                rows.append(_unavailable_row(name, "no", "tests/groundtruth.py not found "
                                             "(the RGB-D frame is ray-traced by it)"))
        else:
            ref_cam = C.head_on_camera(VIEW)
            rgbd = speed.rgbd_frame(tex, frame, ref_cam, groundtruth)
            view_truth = C.cached_truth(tex, frame, cam, groundtruth)
            K = cam.K[0].double().numpy()
            Rt = speed.relative_pose(ref_cam, cam)
            contenders["cv2.warpFrame"] = (speed.warpframe_call(rgbd, Rt, K), block)
            rows.append({"contender": "cv2.warpFrame", "timed": "warp", "exact": "no",
                         "setup_ms": None, **warpframe_agreement(rgbd, Rt, K, reference),
                         "note": "RGB-D u8 frame, nearest splat, no hole filling"})
            depth, pose, K_t = speed.kornia_inputs(rgbd, Rt, K, view_truth.depth,
                                                   view_truth.mask)
            contenders["kornia warp_frame_depth"] = (speed.kornia_call(
                rgbd["color_float"], depth, pose, K_t), block)
            rows.append({"contender": "kornia warp_frame_depth", "timed": "warp",
                         "exact": "no", "setup_ms": None,
                         **kornia_agreement(rgbd, depth, pose, K_t, view_truth, reference),
                         "note": "given the target view's depth"})

        # One paired series per contender (the mesh and it alone): in rounds shared with
        # other heavy calls, each would also pay for the others' working sets.
        mesh_ms = []
        for name, (call, runs) in contenders.items():
            timing = C.time_paired({REFERENCE: mesh_call(), name: call}, REFERENCE, rounds,
                                   warmup, budget_s=budget_s, block=runs)
            mesh_ms.append(timing[REFERENCE]["median_ms"])
            row = next(r for r in rows if r["contender"] == name)
            row.update({key: timing[name][key] for key in
                        ("median_ms", "min_ms", "runs", "rounds", "ratio_median", "ratio_q1",
                         "ratio_q3", "ratio_of_minima")},
                       mesh_median_ms=timing[REFERENCE]["median_ms"])
        rows.insert(0, {"contender": REFERENCE, "timed": "render", "exact": "yes",
                        "median_ms": statistics.median(mesh_ms) if mesh_ms else None,
                        "ratio_median": 1.0, "ratio_q1": 1.0, "ratio_q3": 1.0,
                        "setup_ms": None, "psnr_db": float("inf"), "iou": 1.0,
                        "depth_rel_max": 0.0, "depth_rel_median": 0.0,
                        "coverage_differs": 0, "depth_differs": 0,
                        "note": "median of its paired series; builds its mesh every call"})

        batch = batch_comparison(tex, frame, peers, finisher, mesh_call, batch_views,
                                 batch_rounds, budget_s)

    return {
        "benchmark": "peers",
        "quick": quick,
        "machine": machine,
        "load_average_after": C.machine_info()["load_average"],
        "setup": {
            "texture": [VIEW, VIEW], "view": [VIEW, VIEW],
            "camera": "look-at, 40 deg from the quad normal, azimuth 35 deg, distance 1.6",
            "mesh": {"vertices": int(mesh.vertices.shape[0]),
                     "triangles": int(mesh.triangles.shape[0]),
                     "arrays_ms": mesh_arrays_ms},
            "threads": 1, "rounds": rounds, "block": block, "warmup": warmup,
            "statistic": "median of paired rounds' ratios (quartiles)",
        },
        "rows": rows,
        "batch": batch,
        "seconds": time.perf_counter() - started,
    }


def batch_comparison(tex, frame, peers, finisher, mesh_call, views, rounds, budget_s) -> dict:
    """``views`` views in one ``render`` call against each exact peer's one cast of all
    their rays (the agreement over all views at once)."""
    azimuths = [360.0 * k / views for k in range(views)]
    cams = C.bench_camera(VIEW, azimuths)
    reference = mesh_call(cams)()
    entries = []
    for peer in peers:
        name = f"{peer.name} ({peer.variant}): pipeline"
        if peer.scalar:
            entries.append({"contender": name, "note": "skipped: scalar variant (per-ray "
                            "Python calls would take minutes)"})
            continue
        full = pipeline(peer, finisher, tex, cams)
        out = full()
        timing = C.time_paired({REFERENCE: mesh_call(cams), name: full}, REFERENCE, rounds,
                               warmup=1, budget_s=budget_s, block=1)
        entries.append({"contender": name,
                        "per_view_ms": timing[name]["median_ms"] / views,
                        "mesh_per_view_ms": timing[REFERENCE]["median_ms"] / views,
                        **{key: timing[name][key] for key in
                           ("median_ms", "runs", "ratio_median", "ratio_q1", "ratio_q3")},
                        **agreement(out["color"], out["mask"], out["depth"], reference),
                        "note": f"one cast of {views} x {VIEW * VIEW} rays"})
    return {"views": views, "azimuths_deg": azimuths, "rows": entries}


def report(result: dict) -> str:
    def quartiles(r):
        return ("n/a" if r.get("ratio_q1") is None
                else f"{r['ratio_q1']:.2f}-{r['ratio_q3']:.2f}")

    def differs(r):
        if r.get("coverage_differs") is None:
            return "n/a"
        deeper = r.get("depth_differs")
        return f"{r['coverage_differs']} / {'n/a' if deeper is None else deeper}"

    def depth(r):
        if r.get("depth_rel_max") is None or r["depth_rel_max"] != r["depth_rel_max"]:
            return "n/a"
        return f"{r['depth_rel_max']:.1e} / {r['depth_rel_median']:.1e}"

    rows = [[r["contender"], r.get("median_ms"), r.get("ratio_median"), quartiles(r),
             r["exact"], r.get("setup_ms"), r.get("psnr_db"),
             None if r.get("iou") is None else f"{r['iou']:.4f}", depth(r), differs(r),
             r.get("note", "")] for r in result["rows"]]
    setup = result["setup"]
    lines = [f"## peers: reliefops mesh against the exact peers, {VIEW}x{VIEW} relief -> "
             f"{VIEW}x{VIEW} view, 1 thread ({C.machine_line(result['machine'])})", "",
             f"load average (1/5/15 min) before: {result['machine'].get('load_average')}, "
             f"after: {result.get('load_average_after')}; the mesh: "
             f"{setup['mesh']['vertices']} vertices, {setup['mesh']['triangles']} triangles "
             f"(arrays built in {setup['mesh']['arrays_ms']:.1f} ms, shared by the exact "
             f"peers, not in their set-up); paired: {setup['rounds']} rounds of "
             f"{setup['block']} runs per contender", "",
             C.table(rows, ["contender", "ms (median)", "x mesh (median)", "quartiles",
                            "exact?", "set-up ms", "PSNR dB vs mesh", "IoU vs mesh",
                            "depth rel. err max / median", "pixels off (coverage / depth)",
                            "note"]), ""]
    batch = result["batch"]
    if batch["rows"]:
        batch_rows = [[b["contender"], b.get("per_view_ms"), b.get("mesh_per_view_ms"),
                       b.get("ratio_median"), quartiles(b), b.get("psnr_db"),
                       None if b.get("iou") is None else f"{b['iou']:.4f}", depth(b),
                       differs(b), b.get("note", "")] for b in batch["rows"]]
        lines += [f"### batch: {batch['views']} views in one call (reliefops) / one cast "
                  f"(peers)", "",
                  C.table(batch_rows, ["contender", "ms per view", "mesh ms per view",
                                       "x mesh (median)", "quartiles", "PSNR dB vs mesh",
                                       "IoU vs mesh", "depth rel. err max / median",
                                       "pixels off (coverage / depth)", "note"]), ""]
    else:
        lines += ["### batch: no exact peer available", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    return C.script_main("peers", __doc__, run, report, "fewer paired rounds (4 of 3 runs), "
                         "a batch of 16 views, 1 batch round", argv)


if __name__ == "__main__":
    raise SystemExit(main())
