"""The benchmark's own building blocks: the per-texel software baseline (Oliveira's serial
two-pass pre-warp) against the analytic pre-warp, and the timing/metric helpers.

No timings are asserted here (speed lives in benchmarks/speed.py); these check that the
peer the benchmark compares against computes the right thing.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import _common as C  # noqa: E402
import _oliveira_loop as L  # noqa: E402


def _ramp(rows, cols):
    """Colour linear in (u, v): linear interpolation reproduces it exactly."""
    v, u = np.meshgrid(np.arange(rows) + 0.5, np.arange(cols) + 0.5, indexing="ij")
    return np.stack([0.01 * u, 0.02 * v, 0.3 + 0.005 * (u + v)], axis=-1).astype(np.float32)


def test_flat_relief_prewarps_to_itself():
    color = _ramp(12, 16)
    out, filled = L.prewarp_two_pass(color, np.zeros((12, 16), np.float32), (5.0, 7.0, 3.0))
    assert filled.all()
    np.testing.assert_allclose(out, color, atol=1e-6)


@pytest.mark.parametrize("eye", [(4.3, 9.6, 2.5), (30.0, -8.0, 4.0)])  # epipole inside, outside
def test_constant_displacement_is_a_radial_scaling(eye):
    """d constant: u_i - u_e = (u_s - u_e) h / (h - d), so the pre-warped image at cell centre
    p is the source colour at u_s = u_e + (p - u_e) (h - d) / h (exact for a linear ramp)."""
    rows, cols, d = 14, 18, 0.5
    color = _ramp(rows, cols)
    out, filled = L.prewarp_two_pass(color, np.full((rows, cols), d, np.float32), eye)
    u_e, v_e, h = eye
    shrink = (h - d) / h
    v, u = np.meshgrid(np.arange(rows) + 0.5, np.arange(cols) + 0.5, indexing="ij")
    us, vs = u_e + (u - u_e) * shrink, v_e + (v - v_e) * shrink
    inside = (us >= 0.5) & (us <= cols - 0.5) & (vs >= 0.5) & (vs <= rows - 0.5)
    # The ramp evaluated at the source position (the colour is linear in u, v).
    expected = np.stack([0.01 * us, 0.02 * vs, 0.3 + 0.005 * (us + vs)], axis=-1)
    assert filled[inside].all()
    assert not filled[~inside].any()
    np.testing.assert_allclose(out[inside], expected[inside], atol=1e-5)


def test_software_render_of_a_flat_quad_matches_the_ray_tracer():
    """Flat relief: the software pipeline is plain perspective texture mapping."""
    groundtruth = C.import_groundtruth()
    tex = C.bench_texture(32)
    tex = type(tex)(tex.color, torch.zeros_like(tex.displacement))
    frame = C.bench_frame()
    cam = C.bench_camera(48, 20.0, 25.0)
    truth = groundtruth.raymarch(tex, frame, cam)
    rgb, mask = L.render_software(tex.color[0].permute(1, 2, 0).numpy(),
                                  tex.displacement[0, 0].numpy(), frame.origin, frame.u_axis,
                                  frame.v_axis, frame.height, cam.K[0], cam.R[0], cam.t[0],
                                  cam.size)
    mask_t = torch.from_numpy(mask)[None, None]
    color = torch.from_numpy(rgb).permute(2, 0, 1)[None]
    assert C.iou(mask_t, truth.mask) > 0.95
    # Inside the quad (away from its anti-aliased rim) it is the same bilinear texture.
    interior = mask_t & truth.mask
    assert C.psnr(color, truth.color, interior) > 35.0


def test_time_call_reports_median_of_the_timed_runs():
    calls = []
    timing = C.time_call(lambda: calls.append(1), repeats=5, warmup=2)
    assert len(calls) == 7 and timing["runs"] == 5
    assert timing["min_ms"] <= timing["median_ms"] <= timing["max_ms"]


def test_threads_context_restores_settings():
    before = torch.get_num_threads()
    with C.threads(1) as count:
        assert count == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_metrics():
    a = torch.rand(1, 3, 4, 4)
    mask = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    assert C.psnr(a, a, mask) == math.inf
    assert C.psnr(a + 0.1, a, mask) == pytest.approx(20.0, abs=1e-4)
    assert math.isnan(C.psnr(a, a, torch.zeros_like(mask)))
    half = mask.clone()
    half[..., :2] = False
    assert C.iou(half, mask) == 0.5


def test_table_and_json(tmp_path):
    text = C.table([["mesh", 1.234, None, float("nan")]], ["m", "ms", "x", "y"])
    assert "1.23" in text and text.count("n/a") == 2
    path = C.write_json("x", {"a": float("inf"), "b": float("nan")}, tmp_path / "x.json")
    assert path.read_text().split() == ["{", '"a":', '"inf",', '"b":', "null", "}"]


def test_paired_ratios_are_per_round():
    """Each round's ratio, then their median and quartiles: a drift that slows both calls of
    a round alike leaves the ratio alone."""
    reference = [1.0, 2.0, 1.0, 4.0, 1.0]
    times = [3.0, 6.0, 3.0, 12.0, 2.0]  # ratio 3 in four rounds, 2 in one
    out = C.paired_ratios(times, reference)
    assert out == {"ratio_median": 3.0, "ratio_q1": 3.0, "ratio_q3": 3.0}
    out = C.paired_ratios([1.0, 2.0, 3.0, 4.0, 5.0], [1.0] * 5)
    assert (out["ratio_q1"], out["ratio_median"], out["ratio_q3"]) == (2.0, 3.0, 4.0)
    assert C.paired_ratios([2.0], [4.0])["ratio_median"] == 0.5


def test_paired_ratios_reject_unpaired_samples():
    with pytest.raises(ValueError, match=r"paired_ratios: expected two equally long.*but got 2 "
                                         r"and 3"):
        C.paired_ratios([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="but got 0 and 0"):
        C.paired_ratios([], [])


def test_time_paired_runs_every_call_in_alternating_blocks():
    order = []
    calls = {"peer": lambda: order.append("peer"), "op": lambda: order.append("op")}
    out = C.time_paired(calls, "peer", rounds=3, warmup=1, block=2)
    # one warm-up round, then per round each call: one untimed + a block of 2
    assert order == ["peer", "op"] + (["peer"] * 3 + ["op"] * 3) * 3
    assert out["peer"]["runs"] == 6 and out["peer"]["rounds"] == 3
    assert out["peer"]["ratio_median"] == 1.0
    assert set(out["op"]) == {"median_ms", "min_ms", "runs", "rounds", "ratio_median",
                              "ratio_q1", "ratio_q3", "ratio_of_minima"}


def test_time_paired_needs_its_reference():
    with pytest.raises(ValueError, match=r"time_paired: reference 'warpFrame' is not one of "
                                         r"the calls \['op'\]"):
        C.time_paired({"op": lambda: None}, "warpFrame")


def test_gpu_check_builds_every_call_and_claims_nothing_without_cuda():
    """benchmarks/gpu.py's calls run (here on the CPU, tiny) and agree with themselves; with
    no CUDA device it measures nothing and says so."""
    import gpu  # noqa: PLC0415  (benchmarks/ is on the path above)
    calls = gpu._calls(24, 2, "cpu")
    assert set(calls) == {*(f"render {m}" for m in gpu.METHODS), "render mesh reflect",
                          "warp_frame"}
    for call in calls.values():
        result = call()
        assert result.color.shape[0] == 2
        figures = gpu._agreement(result, result)
        assert figures["iou"] == 1.0 and figures["depth_max_relative"] == 0.0
    if not torch.cuda.is_available():
        result = gpu.run(quick=True)
        assert result["cuda"] is False and result["rows"] == []
        assert "no CUDA device on this machine, nothing measured" in gpu.report(result)


@pytest.mark.parametrize("mirrored", [False, True])
@pytest.mark.parametrize("masked", [False, True])
def test_relief_mesh_reproduces_the_mesh_method(mirrored, masked):
    """benchmarks/_relief_mesh.py's triangles, cast by brute force (every ray against every
    triangle, no peer), give ``render(method="mesh")``'s coverage, depth, texel coordinates
    and colour: the exact peers of benchmarks/peers.py intersect these same triangles, so
    their agreement columns measure the peers, not a different surface.  ``mirrored``: the
    frame of the other handedness (v_axis reversed), whose front normals flip; ``masked``:
    triangles touching an empty texel are left out."""
    import _relief_mesh as M  # noqa: PLC0415

    import reliefops as ro  # noqa: PLC0415

    dtype = torch.float64
    tex = C.bench_texture(12, dtype=dtype)
    if masked:
        v, u = torch.meshgrid(torch.arange(12.0), torch.arange(12.0), indexing="ij")
        tex = ro.ReliefTexture(tex.color, tex.displacement,
                               mask=((u - 6) ** 2 + (v - 5) ** 2 < 30)[None, None])
    frame = C.bench_frame(dtype=dtype)
    if mirrored:
        frame = ro.ReliefFrame(frame.origin + frame.v_axis, frame.u_axis, -frame.v_axis,
                               frame.height)
    cam = C.bench_camera(24, azimuth_deg=[35.0, 200.0], dtype=dtype)
    mesh = M.relief_mesh(tex, frame)
    origins, directions = M.pixel_rays(cam)
    hits = M.brute_force_cast(mesh, origins.numpy(), directions.numpy(), 24, 24)
    ours = M.HitFinisher(mesh, dtype)(hits, directions, tex.color)
    surface = ro.visible_surface(tex, frame, cam, method="mesh")
    rendered = ro.render(tex, frame, cam, method="mesh")
    assert bool(surface["mask"].any())
    assert torch.equal(ours["mask"], surface["mask"])
    both = surface["mask"]
    torch.testing.assert_close(ours["depth"][both], surface["depth"][both], rtol=1e-12, atol=0)
    torch.testing.assert_close(ours["coords"][both.expand(-1, 2, -1, -1)],
                               surface["coords"][both.expand(-1, 2, -1, -1)],
                               rtol=0, atol=1e-10)
    torch.testing.assert_close(ours["color"], rendered.color, rtol=0, atol=1e-10)


@pytest.mark.parametrize("peer_name", ["MitsubaPeer", "Open3DPeer", "WarpPeer"])
def test_exact_peers_cast_the_relief_mesh_like_the_brute_force(peer_name):
    """Where a peer of benchmarks/peers.py is installed (the optional ``bench`` extra, not in
    CI), its cast on a tiny scene gives the brute force's coverage and depth and, through
    its barycentric convention, the same colour (Warp's weigh other vertices than Embree's)."""
    import _relief_mesh as M  # noqa: PLC0415
    import peers  # noqa: PLC0415

    tex = C.bench_texture(12)
    frame = C.bench_frame()
    cam = C.bench_camera(24, azimuth_deg=[35.0, 200.0])
    mesh = M.relief_mesh(tex, frame)
    try:
        peer = getattr(peers, peer_name)(mesh)
    except peers.PeerUnavailable as reason:
        pytest.skip(str(reason))
    origins, directions = M.pixel_rays(cam)
    finisher = M.HitFinisher(mesh)
    ours = peers.pipeline(peer, finisher, tex, cam)()
    hits = M.brute_force_cast(mesh, origins.numpy(), directions.numpy(), 24, 24)
    brute = finisher(hits, directions, tex.color)
    assert torch.equal(ours["mask"], brute["mask"])
    both = brute["mask"]
    torch.testing.assert_close(ours["depth"][both], brute["depth"][both].float(), rtol=1e-5,
                               atol=0)
    torch.testing.assert_close(ours["color"], brute["color"].float(), rtol=0, atol=1e-4)


def test_a_missing_peer_is_a_reason_not_an_error(monkeypatch):
    """benchmarks/peers.py without a peer: the peer raises PeerUnavailable naming why, which
    its row of the table shows."""
    import _relief_mesh as M  # noqa: PLC0415
    import peers  # noqa: PLC0415

    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d now raises
    mesh = M.relief_mesh(C.bench_texture(4), C.bench_frame())
    with pytest.raises(peers.PeerUnavailable, match="open3d not importable"):
        peers.Open3DPeer(mesh)
    row = peers._unavailable_row("Open3D", "yes", "open3d not importable (ImportError)")
    assert "skipped: open3d not importable" in row["note"]
