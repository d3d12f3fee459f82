"""The command line: demo output (PNG + EXR with Z, checked against the scene's geometry),
info, render, --help, and one-line errors with a non-zero exit (never a traceback)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import reliefops
from reliefops.app.cli import main
from reliefops.io import load_render, read_image, save_depth_png, save_relief

ROOT = Path(__file__).resolve().parents[1]


def test_demo_writes_png_and_exr_with_z(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--views", "2", "--size", "49", "--quiet",
               "--threads", "2"])
    assert rc == 0
    printed = [Path(line) for line in capsys.readouterr().out.split()]
    assert all(p.is_file() for p in printed) and len(printed) >= 10
    names = {p.name for p in printed}
    assert {"demo_relief_000.png", "demo_relief_000.exr", "demo_object_001.exr",
            "demo_relief_strip.png", "demo_relief_texture.exr"} <= names
    spec = oiio.ImageInput.open(str(out / "demo_relief_000.exr")).spec()
    assert {"R", "G", "B", "A", "Z"} <= set(spec.channelnames)
    relief = load_render(out / "demo_relief_000.exr")
    # The camera sits 2.2 from the quad's centre and looks at it; the relief is flat (d = 0)
    # there, so the centre pixel's camera depth is exactly 2.2.
    assert bool(relief.mask[0, 0, 24, 24])
    assert float(relief.depth[0, 0, 24, 24]) == pytest.approx(2.2, abs=1e-4)
    assert np.isinf(relief.depth[~relief.mask].numpy()).all()
    obj = load_render(out / "demo_object_000.exr")
    # Turntable at radius 3.3 around a blob of radius ~0.6: the centre pixel sees its surface.
    assert 2.55 < float(obj.depth[0, 0, 24, 24]) < 2.8
    assert 0.05 < float(obj.mask.float().mean()) < 0.6
    png = read_image(out / "demo_relief_000.png")
    assert png.shape == (49, 49, 3) and png.std() > 0.05


def test_info_and_render_commands(tmp_path, capsys):
    import torch

    import reliefops as ro

    tex = ro.ReliefTexture(torch.rand(1, 3, 16, 16), torch.rand(1, 1, 16, 16))
    save_relief(tmp_path / "r.exr", tex, ro.ReliefFrame.from_quad([0.0, 0, 0], (1, 1), 0.1))
    assert main(["info", str(tmp_path / "r.exr")]) == 0
    text = capsys.readouterr().out
    assert "relief texture" in text and "frame.u_axis:" in text
    scene = tmp_path / "s.toml"
    scene.write_text('[[relief]]\nfile = "r.exr"\n[[camera]]\nsize = [16, 16]\nfov_deg = 50\n'
                     'orbit = {radius = 2, views = 2}\n[output]\nformats = ["exr"]\n')
    assert main(["render", str(scene), "--check"]) == 0
    assert "ok (1 relief(s), 0 object(s), 2 view(s))" in capsys.readouterr().out
    assert main(["render", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    written = capsys.readouterr().out.split()
    assert [Path(p).name for p in written] == ["view_camera1_000.exr", "view_camera1_001.exr"]


@pytest.mark.parametrize("argv,pattern", [
    (["render", "MISSING.toml"], r"reliefops: error: MISSING\.toml: scene file does not exist"),
    (["info", "nothere.exr"], r"reliefops: error: nothere\.exr: no such file"),
    (["demo", "--threads", "0"], r"--threads must be a positive integer, but got 0"),
    (["demo", "--device", "tpu9"], r"--device must be a torch device such as cpu or cuda"),
    (["demo", "--views", "0"], r"--views must be >= 1"),
])
def test_user_errors_are_one_line_with_status_2(argv, pattern, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert __import__("re").search(pattern, err)


def test_bad_scene_key_is_one_line(tmp_path, capsys):
    scene = tmp_path / "bad.toml"
    scene.write_text('[[relief]]\nfile = "nope.exr"\n[[camera]]\nsize = [4, 4]\nfov_deg = 40\n'
                     'eye = [0, 0, -1]\n')
    assert main(["render", str(scene)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "bad.toml: [[relief]] #1: key 'file': file 'nope.exr' does not exist" in err


def test_module_entry_point_and_help():
    """``python -m reliefops`` is the same program; --help works on every command."""
    for argv in ([], ["demo"], ["render"], ["info"]):
        proc = subprocess.run([sys.executable, "-m", "reliefops", *argv, "--help"], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert "--device" in proc.stdout and "--threads" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "reliefops", "info", "missing.png"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.startswith("reliefops: error: missing.png")
    assert "Traceback" not in proc.stderr


def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"reliefops {reliefops.__version__}"


def test_info_shows_a_depth_png_in_scene_units(tmp_path, capsys):
    path = save_depth_png(tmp_path / "z.png", torch.full((1, 1, 30, 40), 2.0), scale=1000)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "depth image" in out and "[2, 2] scene units" in out and "cube map" not in out
