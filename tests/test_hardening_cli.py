"""The command line under hostile input (issue 14): every user error is one line on stderr
with exit status 2 naming the file and key, nothing is written before everything is
checked, no path leaves the output folder, and an internal error is one line with exit
status 1 and a hint to rerun with --debug (which prints the traceback)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import reliefops as ro
from reliefops.app.cli import main
from reliefops.io import save_relief

ROOT = Path(__file__).resolve().parents[1]

CAMERA = '[[camera]]\nsize = [16, 16]\nfov_deg = 50\neye = [0, 0, -2]\n'


@pytest.fixture
def relief_file(tmp_path) -> Path:
    tex = ro.ReliefTexture(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8) * 0.5)
    return save_relief(tmp_path / "r.exr", tex,
                       ro.ReliefFrame.from_quad([0.0, 0, 0], (1, 1), 0.1))


def _scene(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(body, encoding="utf-8")
    return path


def _one_line_error(capsys, pattern: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("reliefops: error: ")
    assert re.search(pattern, err), err
    return err


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


# -- the output folder ---------------------------------------------------------------------------

def test_output_dir_naming_an_existing_file_is_one_line(tmp_path, relief_file, capsys):
    (tmp_path / "taken").write_text("a file")
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}[output]\ndir = "taken"\n')
    assert main(["render", str(scene), "--quiet"]) == 2
    _one_line_error(capsys, r"s\.toml: \[output\]: key 'dir': .*taken' is a file, not a folder")


@pytest.mark.parametrize("command", ["demo", "render", "dataset"])
def test_out_naming_a_file_is_one_line(tmp_path, relief_file, capsys, command):
    target = Path("/etc/hostname") if Path("/etc/hostname").is_file() else relief_file
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}')
    spec = _scene(tmp_path, '[dataset]\ntextures = { procedural = { count = 1, size = 8 } }\n'
                  '[[dataset.views]]\ncount = 1\nsize = [8, 8]\n', "spec.toml")
    argv = {"demo": ["demo"], "render": ["render", str(scene)],
            "dataset": ["dataset", str(spec)]}[command]
    assert main([*argv, "--out", str(target), "--quiet"]) == 2
    _one_line_error(capsys, r"--out: .* is a file, not a folder")


def test_output_dir_under_a_missing_folder_is_one_line(tmp_path, relief_file, capsys):
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}[output]\n'
                   'dir = "missing/deeper/out"\n')
    assert main(["render", str(scene), "--quiet"]) == 2
    _one_line_error(capsys, r"key 'dir': the parent folder .*missing/deeper' does not exist")
    assert not (tmp_path / "missing").exists()
    assert main(["demo", "--out", str(tmp_path / "nope" / "demo"), "--quiet"]) == 2
    _one_line_error(capsys, r"--out: the parent folder .*nope' does not exist")


# -- sizes past the memory budget --------------------------------------------------------------

@pytest.mark.parametrize("body,pattern", [
    (f'[[relief]]\nfile = "r.exr"\n{CAMERA.replace("[16, 16]", "[100000, 100000]")}',
     r"\[\[camera\]\] #1: key 'size': is too large: render: the request needs about"),
    ('[[object]]\nbuiltin = "demo"\nresolution = 100000\n' + CAMERA,
     r"\[\[object\]\] #1: key 'resolution': is too large: object_from_sdf"),
    (f'[[relief]]\nfile = "r.exr"\n{CAMERA}[render]\nmethod = "two_pass"\nmargin = 1000000\n',
     r"\[render\]: key 'margin': is too large: render: the request needs about"),
])
def test_oversized_scene_values_are_one_line(tmp_path, relief_file, capsys, body, pattern):
    scene = _scene(tmp_path, body)
    assert main(["render", str(scene), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = _one_line_error(capsys, pattern)
    assert "memory budget" in err and "--memory-budget" in err
    assert not (tmp_path / "out").exists()


def test_oversized_demo_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--size", "100000", "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"demo: the request needs about .* memory budget")
    assert not out.exists()


def test_memory_budget_flag_refuses_and_its_bad_value_is_one_line(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--size", "64", "--views", "1", "--memory-budget", "1MiB",
                 "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"demo: .* memory budget of 1 MiB \(set by "
                            r"reliefops.memory_budget / --memory-budget\)")
    assert main(["demo", "--memory-budget", "lots", "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"--memory-budget: must be bytes .* but got 'lots'")
    assert not out.exists()


def test_dataset_view_size_past_the_budget_is_reported(tmp_path, capsys):
    spec = _scene(tmp_path, '[dataset]\ntextures = { procedural = { count = 1, size = 8 } }\n'
                  '[[dataset.views]]\ncount = 1\nsize = [100000, 100000]\n', "spec.toml")
    assert main(["dataset", str(spec), "--out", str(tmp_path / "ds"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "[[dataset.views]] #1: key 'size': is too large" in err and "Traceback" not in err
    assert not (tmp_path / "ds").exists()


# -- nothing is written before everything is checked -------------------------------------------

def test_depth_scale_too_large_fails_on_the_key_before_any_file(tmp_path, relief_file, capsys):
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}[output]\n'
                   'formats = ["png", "exr", "depth_png"]\ndepth_scale = 1e9\n')
    out = tmp_path / "out"
    assert main(["render", str(scene), "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"s\.toml: \[output\]: key 'depth_scale': must be at most "
                            r"[0-9.e-]+ .* but got 1000000000\.0")
    assert not out.exists() or _files(out) == []


def test_a_second_camera_past_the_budget_fails_before_the_first_is_written(
        tmp_path, relief_file, capsys):
    big = CAMERA.replace("[16, 16]", "[4000, 4000]")
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}{big}')
    out = tmp_path / "out"
    assert main(["render", str(scene), "--out", str(out), "--quiet", "--memory-budget",
                 "100MiB"]) == 2
    _one_line_error(capsys, r"\[\[camera\]\] #2: key 'size': is too large")
    assert not out.exists()


# -- names and path confinement ------------------------------------------------------------------

@pytest.mark.parametrize("name,reason", [
    ("a/../../x", "holds a path separator"),
    ("..", "holds '..'"),
    ("a\\\\b", "holds a path separator"),
    ("a\\u0000b", "holds a NUL character"),
    ("bell\\u0007", "holds a control character"),
    (".hidden", "starts with '.'"),
])
def test_camera_names_are_checked_and_nothing_escapes(tmp_path, relief_file, capsys, name,
                                                      reason):
    camera = CAMERA + f'name = "{name}"\n'
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{camera}')
    out = tmp_path / "deep" / "out"
    out.parent.mkdir()
    before = _files(tmp_path)
    assert main(["render", str(scene), "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"\[\[camera\]\] #1: key 'name': must be a plain file name .*"
                            + re.escape(reason))
    assert _files(tmp_path) == before  # nothing written anywhere, in or out of the folder


@pytest.mark.parametrize("name,reason", [
    ("a\\u0000", "holds a NUL character"),
    ("x/y", "holds a path separator"),
    ("tab\\there", "holds a control character"),
])
def test_output_name_is_checked_without_stray_files(tmp_path, relief_file, capsys, name,
                                                    reason):
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}[output]\n'
                   f'name = "{name}"\n')
    out = tmp_path / "out"
    assert main(["render", str(scene), "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"\[output\]: key 'name': must be a plain file name .*"
                            + re.escape(reason))
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.exr", "s.toml"]


def test_a_symlink_out_of_the_folder_is_not_followed(tmp_path, relief_file, capsys):
    out = tmp_path / "out"
    out.mkdir()
    outside = tmp_path / "outside.exr"
    (out / "view_camera1_000.exr").symlink_to(outside)
    scene = _scene(tmp_path, f'[[relief]]\nfile = "r.exr"\n{CAMERA}[output]\n'
                   'formats = ["exr"]\n')
    assert main(["render", str(scene), "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, r"would be written outside the output folder")
    assert not outside.exists()


@pytest.mark.parametrize("target,kind", [("/tmp", "a folder"),
                                         ("/dev/zero", "not a regular file")])
def test_a_scene_file_key_naming_a_folder_or_device_says_so(tmp_path, capsys, target, kind):
    scene = _scene(tmp_path, f'[[relief]]\nfile = "{target}"\n{CAMERA}')
    assert main(["render", str(scene), "--check"]) == 2
    _one_line_error(capsys, rf"\[\[relief\]\] #1: key 'file': file '{target}' exists but is "
                            rf"{kind}")


# -- internal errors and --debug -----------------------------------------------------------------

def _run(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "reliefops", *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_internal_error_is_one_line_with_status_1_and_debug_shows_the_traceback(tmp_path):
    # Rendering on torch's meta device (shapes without data) fails inside torch: not an
    # error the CLI knows as the user's, so it stands for any internal failure here.
    argv = ("demo", "--device", "meta", "--views", "1", "--size", "16", "--quiet",
            "--no-object", "--out", str(tmp_path / "m"))
    proc = _run(*argv, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("reliefops: internal error: ")
    assert "(rerun with --debug for the traceback)" in proc.stderr
    debug = _run(*argv, "--debug", cwd=tmp_path)
    assert debug.returncode == 1
    assert "Traceback (most recent call last)" in debug.stderr
    assert "rerun with --debug" not in debug.stderr


