"""Fuzz: every loader (``load_relief``, ``load_image``, ``load_cubemap``, ``load_object``,
``describe``, ``load_render``, ``load_depth_png``) on truncations, bit flips and header edits
of valid EXR, PNG and TIFF files reliefops wrote.  Each load runs in a worker process, so a
native crash or hang is a failed case, not a dead test run.  Invariant: success or a
one-line ``ReliefIOError`` naming the file, and nothing printed to stderr."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import cases


@pytest.fixture(scope="module")
def worker():
    loader_worker = cases.LoaderWorker()
    yield loader_worker
    loader_worker.close()


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz_files")
    return folder, cases.write_seed_files(folder)


def test_every_seed_file_loads_with_its_own_loader(seeds, worker):
    folder, files = seeds
    own = {"relief.exr": "load_relief", "object.exr": "load_object",
           "render.exr": "load_render", "depth.png": "load_depth_png",
           "cross.png": "load_cubemap", "latlong.exr": "load_cubemap"}
    for path in files:
        for loader in ("load_image", "describe", own.get(path.name, "load_image")):
            outcome = worker.load(loader, path)
            assert outcome.clean and outcome.detail == "ok", (path.name, loader, outcome)


def test_the_worker_counts_a_crash_as_bad(seeds, worker):
    """A segfault in native code must be a bad case, not the end of the test run."""
    outcome = worker.load("__segfault__", seeds[0])
    assert not outcome.clean and "crash" in outcome.detail
    assert worker.load("load_image", seeds[1][3]).clean  # restarted


@cases.fuzz_settings(scale=1.0)
@given(rng=st.randoms(use_true_random=False))
def test_loaders_on_mutated_files(rng, seeds, worker):
    folder, files = seeds
    for loader, outcome in cases.file_case(rng, files, folder, worker):
        assert outcome.clean, (loader, outcome.detail)
