"""Temporary-file hygiene of the atomic writers (issue 14): temporary names carry the
writer's pid; a writer killed by SIGKILL or SIGTERM leaves its temporary, and the next write
into that folder sweeps it; a live writer's temporary is never touched."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from reliefops.app.dataset import _write_text
from reliefops.io import read_image
from reliefops.io._core import (
    STALE_AFTER_S,
    TEMP_NAME,
    atomic_path,
    sweep_stale_temporaries,
    write_npz,
    write_pixels,
)

ROOT = Path(__file__).resolve().parents[2]

# A writer that never stops: one large EXR after another into the folder it is given.
WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from reliefops.io._core import write_pixels
    pixels = np.random.default_rng(0).random((1500, 1500, 4), dtype=np.float32)
    while True:
        write_pixels(sys.argv[1] + "/big.exr", pixels, compression="zip")
""")


def _temporaries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if TEMP_NAME.match(p.name))


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    return env


def _kill_mid_write(folder: Path, signum: int) -> list[Path]:
    """Start the writer, wait until its temporary exists, kill it; the temporaries left."""
    for _ in range(5):  # a kill may land just between two writes: then try again
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(folder)], env=_env())
        try:
            deadline = time.monotonic() + 60
            while not _temporaries(folder) and time.monotonic() < deadline:
                time.sleep(0.002)
            proc.send_signal(signum)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        left = _temporaries(folder)
        if left:
            return left
    pytest.fail("the writer was never caught mid-write")


def test_temporary_names_carry_the_pid(tmp_path):
    tmp = atomic_path(tmp_path / "view.exr")
    match = TEMP_NAME.match(tmp.name)
    assert match and int(match.group("pid")) == os.getpid() and tmp.suffix == ".exr"


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_writers_temporary_is_swept_by_the_next_write(tmp_path, signum):
    left = _kill_mid_write(tmp_path, signum)
    assert all(int(TEMP_NAME.match(p.name).group("pid")) > 0 for p in left)
    write_pixels(tmp_path / "next.png", np.zeros((4, 4, 3), np.uint8))
    assert _temporaries(tmp_path) == []
    assert read_image(tmp_path / "next.png").shape == (4, 4, 3)


def test_write_npz_sweeps_too(tmp_path):
    left = _kill_mid_write(tmp_path, signal.SIGKILL)
    assert left
    write_npz(tmp_path / "arrays.npz", {"a": np.arange(3)})
    assert _temporaries(tmp_path) == []


def test_a_live_writers_temporary_is_kept_until_it_is_gone_or_a_day_old(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f".view.{sleeper.pid}-0123abcd.tmp.exr"
        mine = atomic_path(tmp_path / "mine.png")
        live.write_bytes(b"being written")
        mine.write_bytes(b"being written by this process")
        assert sweep_stale_temporaries(tmp_path, force=True) == []
        assert live.exists() and mine.exists()
        old = time.time() - STALE_AFTER_S - 60  # a day old: its pid may have been reused
        os.utime(mine, (old, old))
        assert sweep_stale_temporaries(tmp_path, force=True) == [mine]
    finally:
        sleeper.kill()
        sleeper.wait()
    assert sweep_stale_temporaries(tmp_path, force=True) == [live]
    # other hidden files are not temporaries of ours
    (tmp_path / ".keep").write_text("x")
    (tmp_path / ".x.notapid-0123abcd.tmp").write_text("x")
    assert sweep_stale_temporaries(tmp_path, force=True) == []


def test_the_dataset_text_writer_uses_pid_named_temporaries(tmp_path):
    sleeper_free_pid = _dead_pid()
    stale = tmp_path / f".manifest.jsonl.{sleeper_free_pid}-0123abcd.tmp"
    stale.write_text("torn")
    _write_text(tmp_path / "manifest.jsonl", "{}\n")
    assert (tmp_path / "manifest.jsonl").read_text() == "{}\n"
    assert sweep_stale_temporaries(tmp_path, force=True) == [stale]
    assert _temporaries(tmp_path) == []


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_cli_turns_sigterm_into_a_clean_exit(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "reliefops", "demo", "--size", "512",
                             "--views", "4", "--quiet", "--out", str(out)], env=_env(),
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    deadline = time.monotonic() + 120
    while not (out.is_dir() and any(out.iterdir())) and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "reliefops: terminated" in err and "Traceback" not in err
    assert _temporaries(out) == []


def test_io_threads_are_shared_between_the_dataset_workers():
    """Each of N writing processes takes cores // N of OpenImageIO's threads (EXR
    compression), at least one; 0 restores OpenImageIO's default."""
    import os

    import OpenImageIO as oiio

    from reliefops.app import dataset
    from reliefops.io._core import set_io_threads
    try:
        dataset._share_the_cores(2)
        expected = max(1, (os.cpu_count() or 1) // 2)
        assert oiio.get_int_attribute("threads") == expected
        assert oiio.get_int_attribute("exr_threads") == expected
        dataset._share_the_cores(10 ** 6)
        assert oiio.get_int_attribute("threads") == 1
    finally:
        set_io_threads(0)
    assert oiio.get_int_attribute("exr_threads") == 0
