"""``reliefops dataset``: spec errors all at once, bit-identical files for any worker count and
across reruns, resume after a SIGKILL, manifest poses that reproject each view's depth onto
the relief, transforms.json's axis conversion, and the torch Datasets in DataLoader workers.

Tiny views (24 x 24 and 20 x 24) of two small procedural textures keep the module fast; one
reference run (module fixture) is shared by the tests that only read it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from reliefops.app.cli import main
from reliefops.app.dataset import (
    DatasetError,
    load_texture,
    parse_dataset,
    procedural_texture,
    run_dataset,
    transforms_json,
)
from reliefops.app.demo import demo_environment, demo_frame, orbit_cameras
from reliefops.data import ReliefViews, RenderedViews
from reliefops.io import _core, load_render, read_image, save_relief
from reliefops.ops.cubemap import environment_rotation
from reliefops.render import render
from reliefops.types import Camera

ROOT = Path(__file__).resolve().parents[1]

SPEC = """
[render]
shading = "lambert"

[dataset]
seed = 7
shard_size = 5
outputs = ["png", "exr", "depth_png", "npz"]
textures = { procedural = { count = 2, size = 24 } }
lights = { count = 1, elevation_deg = [40, 80] }

[[dataset.views]]
name = "rand"
count = 8
size = [24, 24]
distance = [1.8, 2.6]
elevation_deg = [35, 80]
fov_deg = [35, 50]
roll_deg = [-15, 15]
jitter = 0.05

[[dataset.views]]
name = "orbit"
kind = "orbit"
count = 3
size = [20, 24]
distance = 2.2
elevation_deg = 40
"""
TOTAL = 2 * (8 + 3)
BATCH = 2


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def spec_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "spec.toml"
    path.write_text(SPEC)
    return path


@pytest.fixture(scope="module")
def reference(spec_path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference")
    summary = run_dataset(spec_path, out, workers=1, batch=BATCH, progress=False)
    assert (summary.total, summary.rendered) == (TOTAL, TOTAL)
    return out


# -- the spec ---------------------------------------------------------------------------------

BAD = """
bogus = 1
[render]
methd = "mesh"

[[camera]]
name = "../evil"
size = [32, 32]
fov_deg = 40
eye = [0, 0, -2]

[dataset]
seed = -1
shard_sise = 3
outputs = ["png", "tiff"]
pattern = "../{view}"
textures = { files = ["missing.exr"] }

[[dataset.views]]
kind = "orbit"
distance = [1, 2]
jitter = 0.1
"""


def test_spec_errors_are_reported_all_at_once_before_rendering(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(BAD)
    with pytest.raises(DatasetError, match=r"(?s)key 'bogus': is not a known key.*"
                       r"key 'shard_sise': is not a known key.*key 'methd'") as info:
        parse_dataset(path)
    errors = info.value.errors
    expected = [r"\[dataset\]: key 'seed': must be >= 0, but got -1",
                r"key 'outputs': must list outputs among png, exr, depth_png, npz, but got "
                r"'tiff'",
                r"key 'pattern': must be a relative path inside DIR",
                r"\[\[camera\]\] #1: key 'name': must be a plain file name",
                r"key 'files': file 'missing.exr' does not exist",
                r"\[\[dataset.views\]\] #1: key 'distance': must be one number",
                r"\[\[dataset.views\]\] #1: key 'jitter': only goes with kind = \"random\""]
    for pattern in expected:
        assert any(re.search(pattern, e) for e in errors), (pattern, errors)
    assert all("\n" not in e and str(path) in e for e in errors)
    # The command line prints every one of them, one line each, and renders nothing.
    out = tmp_path / "out"
    assert main(["dataset", str(path), "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == len(errors) and all(li.startswith("reliefops: error: ") for li in lines)
    assert not out.exists()


def test_names_and_patterns_that_would_leave_the_output_folder_are_refused(tmp_path):
    for extra, match in [('pattern = "/abs/{view}"', "key 'pattern'"),
                         ('pattern = "a/{texture}"', "must contain {view}"),
                         ('pattern = "{shard}/../../{view}"', "inside DIR")]:
        path = tmp_path / "spec.toml"
        path.write_text(SPEC.replace("seed = 7", "seed = 7\n" + extra))
        with pytest.raises(DatasetError, match=match):
            parse_dataset(path)
    path.write_text(SPEC.replace('name = "rand"', 'name = "a/../../b"'))
    with pytest.raises(DatasetError, match=r"\[\[dataset.views\]\] #1: key 'name'"):
        parse_dataset(path)


# -- determinism, workers, resume -----------------------------------------------------------

def test_two_workers_and_reruns_give_bit_identical_files(reference, spec_path, tmp_path):
    out = tmp_path / "two"
    run_dataset(spec_path, out, workers=2, batch=BATCH, progress=False)
    expected = _tree(reference)
    assert _tree(out) == expected
    # A rerun skips everything and changes nothing; --overwrite renders it all again, equal.
    again = run_dataset(spec_path, out, workers=2, batch=BATCH, progress=False)
    assert (again.rendered, again.skipped) == (0, TOTAL)
    assert _tree(out) == expected
    fresh = run_dataset(spec_path, out, workers=1, batch=BATCH, overwrite=True,
                        progress=False)
    assert fresh.rendered == TOTAL and _tree(out) == expected


def test_exr_headers_carry_the_camera_and_a_fixed_date(reference):
    line = json.loads((reference / "manifest.jsonl").read_text().splitlines()[3])
    spec = oiio.ImageInput.open(str(reference / line["files"]["exr"])).spec()
    assert spec.getattribute("DateTime") == "2000:01:01 00:00:00"
    assert spec.getattribute("reliefops:view") == line["view"]
    np.testing.assert_allclose(np.reshape(spec.getattribute("reliefops:R"), (3, 3)),
                               line["R"], rtol=0, atol=1e-7)
    assert {"R", "G", "B", "A", "Z", "coords.u", "coords.v", "N.x", "N.y", "N.z"} <= set(
        spec.channelnames)


def test_resume_after_sigkill_ends_with_the_files_of_an_uninterrupted_run(
        reference, spec_path, tmp_path):
    # Killed with two workers, resumed with one: the files of the reference (one worker).
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "reliefops", "dataset", str(spec_path),
                             "--out", str(out), "--workers", "2", "--batch", str(BATCH),
                             "--quiet"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    manifest = out / "manifest.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.is_file() and manifest.read_bytes().count(b"\n") >= 3:
            break
        time.sleep(0.002)
    assert proc.poll() is None, proc.stderr.read().decode()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    # The workers die with the main process (PR_SET_PDEATHSIG); on a loaded machine that
    # can take a moment: wait until no writer of a temporary in DIR is still running.
    gone_by = time.monotonic() + 30
    while time.monotonic() < gone_by and any(
            _core._pid_running(int(m.group("pid"))) for m in (
                _core.TEMP_NAME.match(p.name) for p in out.rglob(".*.tmp*")) if m):
        time.sleep(0.05)
    done = manifest.read_bytes().count(b"\n")
    assert 3 <= done < TOTAL, "the run must be cut short for this test to mean anything"
    summary = run_dataset(spec_path, out, workers=1, batch=BATCH, progress=False)
    assert summary.skipped >= 3 and summary.rendered == TOTAL - summary.skipped
    assert _tree(out) == _tree(reference)


def test_resume_drops_a_torn_manifest_line_and_stray_temporaries(reference, spec_path,
                                                                 tmp_path):
    out = tmp_path / "torn"
    out.mkdir()
    for rel, data in _tree(reference).items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    lines = (out / "manifest.jsonl").read_text().splitlines(keepends=True)
    # A run killed while writing: the last view's line torn, a file half-written under a
    # temporary name, the final transforms not yet written.
    (out / "manifest.jsonl").write_text("".join(lines[:5]) + lines[5][:40])
    stray = out / "shard_00001" / ".x.123-abcdef12.tmp.exr"
    stray.write_bytes(b"partial")
    (out / "transforms.json").unlink()
    summary = run_dataset(spec_path, out, workers=1, batch=BATCH, progress=False)
    assert summary.skipped == 5
    assert _tree(out) == _tree(reference)


# -- the manifest and transforms.json -----------------------------------------------------------

def _bilinear(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    h, w = image.shape[-2:]
    grid = torch.stack([2 * u / w - 1, 2 * v / h - 1], -1).view(1, 1, -1, 2)
    return F.grid_sample(image.double(), grid.double(), align_corners=False,
                         padding_mode="border").view(-1)


def test_manifest_poses_reproject_depth_onto_the_relief(reference, spec_path):
    spec = parse_dataset(spec_path)
    lines = [json.loads(li) for li in (reference / "manifest.jsonl").read_text().splitlines()]
    assert [li["index"] for li in lines] == list(range(TOTAL))
    assert len({li["view"] for li in lines}) == TOTAL
    textures = {s.name: load_texture(spec, k)[0] for k, s in enumerate(spec.textures)}
    worst = 0.0
    for line in lines:
        with np.load(reference / line["files"]["npz"]) as arrays:
            depth, mask, coords = (torch.from_numpy(arrays[k]).double()
                                   for k in ("depth", "mask", "coords"))
        h, w = line["size"]
        assert depth.shape == (1, h, w)
        K, R, t = (torch.tensor(line[k], dtype=torch.float64) for k in ("K", "R", "t"))
        keep = mask[0] > 0
        assert int(keep.sum()) > 20, line["view"]
        ys, xs = torch.nonzero(keep, as_tuple=True)
        z = depth[0, ys, xs]
        pixels = torch.stack([xs.double(), ys.double(), torch.ones_like(z)])
        x_cam = torch.linalg.inv(K) @ pixels * z
        world = R.T @ (x_cam - t[:, None])                          # (3, N)
        disp = textures[line["texture"]].displacement
        tex_h, tex_w = disp.shape[-2:]
        u, v = coords[0, ys, xs], coords[1, ys, xs]
        d = _bilinear(disp, u, v)
        f = {k: torch.tensor(line["frame"][k], dtype=torch.float64)[:, None]
             for k in ("origin", "u_axis", "v_axis", "height")}
        expected = f["origin"] + u / tex_w * f["u_axis"] + v / tex_h * f["v_axis"] \
            + d * f["height"]
        error = (world - expected).norm(dim=0)
        # Within a small fraction of a texel (1/24 of the quad) on nearly all pixels; the
        # mesh draws triangles between texel centres, bilinear d differs slightly from them.
        assert float(error.median()) < 0.05 / tex_w, line["view"]
        assert float(torch.quantile(error, 0.95)) < 0.3 / tex_w, line["view"]
        worst = max(worst, float(error.median()))
    assert worst > 0  # the comparison ran on real numbers


def test_transforms_json_is_camera_to_world_with_y_and_z_flipped(reference):
    doc = json.loads((reference / "transforms.json").read_text())
    lines = [json.loads(li) for li in (reference / "manifest.jsonl").read_text().splitlines()]
    assert len(doc["frames"]) == TOTAL and doc["camera_model"] == "OPENCV"
    assert doc == json.loads(json.dumps(transforms_json(lines)))
    X = np.array([0.1, -0.2, -0.05])
    for frame, line in zip(doc["frames"], lines, strict=True):
        c2w = np.asarray(frame["transform_matrix"])
        R, t, K = (np.asarray(line[k]) for k in ("R", "t", "K"))
        # Camera centre, and the OpenGL camera's axes: x = OpenCV x, y = -y, z = -z.
        np.testing.assert_allclose(c2w[:3, 3], -R.T @ t, atol=1e-9)
        x_gl = np.linalg.inv(c2w) @ np.append(X, 1.0)
        # R is rounded to float32, so orthonormal to ~1e-7 only.
        np.testing.assert_allclose(x_gl[:3], (R @ X + t) * [1, -1, -1], atol=1e-6)
        assert frame["file_path"] == line["files"]["png"]
        assert (frame["cx"], frame["cy"]) == (K[0, 2] + 0.5, K[1, 2] + 0.5)
        assert (frame["w"], frame["h"]) == (line["size"][1], line["size"][0])


# -- the torch Datasets --------------------------------------------------------------------------

def test_rendered_views_in_a_dataloader_with_two_workers(reference):
    views = RenderedViews(reference)
    assert len(views) == TOTAL
    # Batches of views of one image size: the rand views of the first texture.
    loader = DataLoader(torch.utils.data.Subset(views, range(8)), batch_size=4,
                        num_workers=2)
    seen = []
    for batch in loader:
        assert batch["color"].shape == (4, 3, 24, 24) and batch["mask"].dtype == torch.bool
        assert batch["K"].shape == (4, 3, 3) and batch["t"].shape == (4, 3)
        seen += batch["index"].tolist()
    assert seen == list(range(8))
    # From the EXR when a dataset has no .npz: the same images.
    exr_only = RenderedViews(reference)
    for line in exr_only.records:
        del line["files"]["npz"]
    a, b = views[9], exr_only[9]
    for key in ("color", "depth", "mask", "K", "R", "t"):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(a["coords"].nan_to_num(-1), b["coords"].nan_to_num(-1))


def test_relief_views_render_on_the_fly_in_dataloader_workers():
    textures = [(procedural_texture(seed, 16, torch.float32), demo_frame()) for seed in (1, 2)]
    cams = orbit_cameras(3, 2.2, 40.0, (20, 20))
    views = ReliefViews(textures, cams)
    assert len(views) == 6 and views.pairs[4] == (1, 1)
    loader = DataLoader(views, batch_size=3, num_workers=2)
    batches = list(loader)
    assert [b["color"].shape for b in batches] == [(3, 3, 20, 20)] * 2
    direct = render(*textures[1], cams)
    assert torch.allclose(batches[1]["depth"], direct.depth)
    assert torch.equal(batches[1]["mask"], direct.mask)
    assert torch.equal(batches[0]["R"], cams.R)


def test_relief_files_globs_scene_reliefs_and_fixed_cameras(tmp_path):
    (tmp_path / "reliefs").mkdir()
    frame = demo_frame()
    for name, seed in (("a", 3), ("reliefs/b", 4), ("reliefs/c", 5)):
        save_relief(tmp_path / f"{name}.exr", procedural_texture(seed, 12, torch.float32), frame)
    (tmp_path / "spec.toml").write_text("""
[[relief]]
name = "demo"
builtin = "demo"

[[camera]]
name = "front"
size = [16, 16]
fov_deg = 40
eye = [0.2, -0.1, -2.0]

[dataset]
outputs = ["npz"]
textures = { files = ["a.exr"], glob = "reliefs/*.exr" }

[[dataset.views]]
name = "r"
count = 2
size = [16, 20]
""")
    out = tmp_path / "out"
    summary = run_dataset(tmp_path / "spec.toml", out, workers=1, batch=4, progress=False)
    lines = [json.loads(li) for li in (out / "manifest.jsonl").read_text().splitlines()]
    assert summary.total == 4 * 3 == len(lines)
    assert [li["view"] for li in lines[:3]] == ["demo_front_0000", "demo_r_0000", "demo_r_0001"]
    assert [li["texture"] for li in lines[::3]] == ["demo", "a", "b", "c"]
    assert [li["size"] for li in lines[:3]] == [[16, 16], [16, 20], [16, 20]]
    # The fixed camera is the same for every texture; the random ones differ per texture.
    assert lines[0]["R"] == lines[3]["R"] and lines[1]["R"] != lines[4]["R"]
    assert set(lines[0]["files"]) == {"npz"}


def test_ray_shards_give_the_files_of_a_local_run(reference, spec_path, tmp_path):
    """On a local Ray instance (the optional extra: CI installs it; skipped without it)."""
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    summary = run_dataset(spec_path, out, batch=BATCH, progress=False, ray_address="local")
    assert summary.rendered == TOTAL
    assert _tree(out) == _tree(reference)


def test_cli_check_validates_without_an_output_folder(spec_path, capsys):
    assert main(["dataset", str(spec_path), "--check"]) == 0
    assert "ok (2 texture(s), 2 view table(s)" in capsys.readouterr().out
    assert main(["dataset", str(spec_path)]) == 2
    assert "--out DIR is required" in capsys.readouterr().err


def test_another_specs_folder_is_refused_and_bad_options_name_the_flag(reference, tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(SPEC.replace("seed = 7", "seed = 8"))
    with pytest.raises(ValueError, match=r"reliefops dataset: `--out` must be a new folder or "
                       r"one of this spec's dataset .*--overwrite"):
        run_dataset(other, reference, workers=1, progress=False)
    with pytest.raises(ValueError, match=r"`--batch` must be a positive number.*but got 0"):
        run_dataset(other, tmp_path / "x", batch=0, progress=False)


AA_SPEC = """
[render]
shading = "reflect"

[environment]
builtin = "sky"
face_size = 16

[dataset]
seed = 3
samples = 4
outputs = ["png", "exr", "npz"]
alpha = true
textures = { procedural = { count = 1, size = 24 } }
environment = { yaw_deg = [0, 360] }

[[dataset.views]]
count = 3
size = [24, 24]
distance = 2.0
elevation_deg = [40, 70]
"""


def test_samples_and_a_turned_environment_reach_the_files_and_the_manifest(tmp_path):
    """`samples = 4` renders each view antialiased (coverage in the EXR's A, the mask in its
    own channel, an unassociated PNG alpha) exactly as render(samples=4) does, and
    `[dataset.environment]` turns the sky per view by the yaw the manifest records."""
    path = tmp_path / "aa.toml"
    path.write_text(AA_SPEC)
    out = tmp_path / "out"
    run_dataset(path, out, workers=1, batch=3, progress=False)
    lines = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    yaws = [line["environment"]["yaw_deg"] for line in lines]
    assert len(set(yaws)) == 3 and all(0 <= y < 360 for y in yaws)
    assert all(line["environment"]["up"] == [0.0, -1.0, 0.0] for line in lines)

    spec = parse_dataset(path)
    tex, frame = load_texture(spec, 0)
    env = demo_environment(16).rotated(torch.stack([
        environment_rotation([0, -1, 0], y, native_up=[0, -1, 0]) for y in yaws]).float())
    cam = Camera(torch.tensor([line["K"] for line in lines]),
                 torch.tensor([line["R"] for line in lines]),
                 torch.tensor([line["t"] for line in lines]), (24, 24))
    truth = render(tex, frame, cam, shading="reflect", env=env, samples=4)
    edge = (truth.coverage > 0) & (truth.coverage < 1)
    assert bool(edge.any())                                # the views have silhouettes
    for b, line in enumerate(lines):
        saved = load_render(out / line["files"]["exr"])
        assert torch.equal(saved.coverage, truth.coverage[b:b + 1])
        assert torch.equal(saved.mask, truth.mask[b:b + 1])
        assert torch.allclose(saved.color, truth.color[b:b + 1], atol=1e-6)
        # The PNG's bytes, as written (OpenImageIO would associate them on reading).
        stored = oiio.ImageSpec()
        stored.attribute("oiio:UnassociatedAlpha", 1)
        png_in = oiio.ImageInput.open(str(out / line["files"]["png"]), stored)
        png = torch.from_numpy(png_in.read_image("float")).permute(2, 0, 1)
        png_in.close()
        alpha = truth.coverage[b]
        assert (png[3] - alpha[0]).abs().max() <= 0.5 / 255 + 1e-6
        straight = torch.where(alpha > 0, truth.color[b] / alpha.clamp_min(1e-12), 0)
        assert (png[:3] - straight.clamp(0, 1)).abs().max() <= 0.5 / 255 + 1e-5
        # Read back associated, it is the premultiplied (clipped) render, to 8 bits.
        associated = torch.from_numpy(read_image(out / line["files"]["png"])).permute(2, 0, 1)
        assert (associated[:3] - straight.clamp(0, 1) * alpha).abs().max() <= 1.5 / 255
        arrays = np.load(out / line["files"]["npz"])
        assert np.array_equal(arrays["alpha"], truth.coverage[b].numpy())
    # The turn is real: the same views under the unturned sky differ.
    unturned = render(tex, frame, cam, shading="reflect", env=demo_environment(16),
                      samples=4)
    assert (unturned.color - truth.color).abs().max() > 0.1


def test_samples_and_environment_keys_are_checked(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(AA_SPEC.replace("samples = 4", "samples = 3").replace(
        "[environment]\nbuiltin = \"sky\"\nface_size = 16\n", "").replace(
        "shading = \"reflect\"", "shading = \"color\"").replace(
        "yaw_deg = [0, 360]", "yaw_deg = [0, 360], pitch = 1"))
    with pytest.raises(DatasetError) as info:
        parse_dataset(path)
    text = "\n".join(info.value.errors)
    assert re.search(r"\[dataset\]: key 'samples': must be one of 1, 4, 16", text), text
    assert re.search(r"\[dataset\]\.environment: key 'pitch': is not a known key", text), text
    assert re.search(r"\[dataset\]\.environment: turns the environment, but the spec has no "
                     r"\[environment\] table", text), text


@pytest.mark.parametrize("textures, pattern", [
    ('{ glob = "" }', r"key 'glob': pattern '' cannot be searched"),
    ('{ files = ["~nouser_reliefops_xyz/a.exr"] }',
     r"key 'files': file '~nouser_reliefops_xyz/a\.exr' cannot be looked up"),
    ('{ files = ["' + "x" * 300 + '.exr"] }', r"key 'files': file 'x+\.exr' cannot be looked up"),
], ids=["empty_glob", "unknown_user", "name_too_long"])
def test_texture_paths_that_cannot_be_looked_up_are_dataset_errors(tmp_path, textures, pattern):
    """Found by the fuzz suite: these raised ValueError / RuntimeError / OSError."""
    path = tmp_path / "spec.toml"
    path.write_text(SPEC.replace("textures = { procedural = { count = 2, size = 24 } }",
                                 f"textures = {textures}"))
    with pytest.raises(DatasetError) as info:
        parse_dataset(path)
    assert any(re.search(pattern, line) for line in info.value.errors), info.value.errors
