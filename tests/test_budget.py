"""The memory budget (issue 14): requests are estimated from their sizes and refused past
the budget before anything is allocated, cheaply; a batch that fits only in parts is
rendered in chunks with the same result; the knobs (argument, environment, default)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops import budget
from reliefops.app.demo import demo_frame, demo_texture, orbit_cameras
from reliefops.io._core import write_pixels

REFUSED = r"the request needs about .* more than the memory budget of .*; make it smaller"


@pytest.fixture(scope="module")
def relief():
    return demo_texture(32), demo_frame()


@pytest.mark.parametrize("text,expected", [
    ("4GiB", ("bytes", 4 * 2**30)), ("500MB", ("bytes", 500e6)), ("1e9", ("bytes", 1e9)),
    ("50%", ("fraction", 0.5)), ("off", ("off", math.inf)), (2048, ("bytes", 2048.0)),
    (" 1.5 kib ", ("bytes", 1536.0)),
])
def test_budget_values_parse(text, expected):
    assert budget.parse_bytes(text) == expected


@pytest.mark.parametrize("bad", ["lots", "-1GB", "0", "150%", "0%", "", True, float("nan"),
                                 float("inf"), -5])
def test_bad_budget_values_are_refused(bad):
    with pytest.raises(ro.ReliefValueError, match="memory budget: must be"):
        budget.parse_bytes(bad)


def test_default_budget_is_a_fraction_of_the_available_memory(monkeypatch):
    monkeypatch.delenv(budget.ENV_VAR, raising=False)
    available = budget.available_memory()
    assert available > 0
    assert budget.current_budget() == pytest.approx(budget.DEFAULT_FRACTION * available,
                                                    rel=0.05)


def test_available_memory_is_read_at_most_every_quarter_second(monkeypatch):
    """Every render asks for the available memory; /proc/meminfo is read again only once
    the last reading is 0.25 s old."""
    readings = iter([1000, 2000, 3000])
    clock = [100.0]
    monkeypatch.setattr(budget, "_read_available_memory", lambda: next(readings))
    monkeypatch.setattr(budget.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(budget, "_last_available", None)
    assert budget.available_memory() == 1000
    clock[0] += 0.2
    assert budget.available_memory() == 1000
    clock[0] += 0.1
    assert budget.available_memory() == 2000


def test_huge_render_is_refused_fast_naming_estimate_budget_and_knob(relief):
    tex, frame = relief
    cam = orbit_cameras(1, 2.2, 35.0, (100000, 100000))
    start = time.perf_counter()
    with pytest.raises(ro.ReliefValueError, match="render: " + REFUSED) as info:
        ro.render(tex, frame, cam)
    assert time.perf_counter() - start < 1.0  # milliseconds in benchmarks/budget.py
    message = str(info.value)
    assert "TiB" in message and "RELIEFOPS_MEMORY_BUDGET" in message
    assert "--memory-budget" in message and "reliefops.memory_budget" in message


def test_two_pass_margin_of_a_million_is_refused(relief):
    tex, frame = relief
    cam = orbit_cameras(1, 2.2, 35.0, (16, 16))
    with pytest.raises(ro.ReliefValueError,
                       match=r"render: .*a pre-warp domain of 4000128001024 texels"):
        ro.render(tex, frame, cam, method="two_pass", margin=10**6)


def test_non_finite_and_fractional_sizes_are_value_errors():
    K = torch.tensor([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    for size in [(math.inf, 10), (10, math.nan), (2.5, 10), (True, 10), ("10", 10), (10,)]:
        with pytest.raises(ro.ReliefValueError,
                           match=r"Camera: `size` must be a \(height, width\) pair of positive "
                                 r"integers, but got"):
            ro.Camera(K, torch.eye(3), torch.zeros(3), size)


def test_environment_variable_and_context_manager_set_the_budget(relief, monkeypatch):
    tex, frame = relief
    cam = orbit_cameras(1, 2.2, 35.0, (64, 64))
    monkeypatch.setenv(budget.ENV_VAR, "100KiB")
    with pytest.raises(ro.ReliefValueError, match=r"budget of 100 KiB \(from "
                                                  r"\$RELIEFOPS_MEMORY_BUDGET=100KiB\)"):
        ro.render(tex, frame, cam)
    with ro.memory_budget("off"):  # the argument wins over the environment
        assert ro.render(tex, frame, cam).color.shape == (1, 3, 64, 64)
    monkeypatch.setenv(budget.ENV_VAR, "many")
    with pytest.raises(ro.ReliefValueError, match=r"\$RELIEFOPS_MEMORY_BUDGET: must be"):
        ro.render(tex, frame, cam)


def test_set_memory_budget_is_process_wide(relief, monkeypatch):
    monkeypatch.delenv(budget.ENV_VAR, raising=False)
    tex, frame = relief
    cam = orbit_cameras(1, 2.2, 35.0, (64, 64))
    ro.set_memory_budget("10KiB")
    try:
        with pytest.raises(ro.ReliefValueError, match=r"set by reliefops.set_memory_budget"):
            ro.render(tex, frame, cam)
    finally:
        ro.set_memory_budget(None)
    assert ro.render(tex, frame, cam).mask.any()


@pytest.mark.parametrize("options", [dict(), dict(method="two_pass", margin=4),
                                     dict(samples=4)])
def test_a_batch_past_the_budget_is_rendered_in_chunks_with_the_same_result(relief, options):
    tex, frame = relief
    cam = orbit_cameras(6, 2.2, 35.0, (48, 48))
    whole = ro.render(tex, frame, cam, **options)
    samples = options.get("samples", 1)
    texels = (32 + 2 * options.get("margin", 0)) ** 2 * samples
    outputs, working = budget.render_estimate(6, (48 * samples, 48), 3, 4, False, texels)
    # the outputs and two views' work fit, the whole batch's work does not
    limit = outputs + 2.5 * working / 6
    assert budget.chunk_for_budget("render", 6, (48 * samples, 48), 3, 4, False,
                                   texels) == 6
    with ro.memory_budget(limit):
        assert budget.chunk_for_budget("render", 6, (48 * samples, 48), 3, 4, False,
                                       texels) == 2
        parts = ro.render(tex, frame, cam, **options)
    for name in ("color", "depth", "mask", "coords", "coverage"):
        a, b = getattr(whole, name), getattr(parts, name)
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a.nan_to_num(), b.nan_to_num()), name


def test_one_view_past_the_budget_is_refused_not_chunked(relief):
    tex, frame = relief
    cam = orbit_cameras(4, 2.2, 35.0, (64, 64))
    outputs, working = budget.render_estimate(4, (64, 64), 3, 4, False, 32 * 32)
    with ro.memory_budget(outputs + 0.5 * working / 4), \
            pytest.raises(ro.ReliefValueError, match="render: " + REFUSED):
        ro.render(tex, frame, cam)


def test_batched_lights_and_env_are_chunked_per_view(relief):
    tex, frame = relief
    cam = orbit_cameras(4, 2.2, 35.0, (32, 32))
    lights = ro.DirectionalLight(torch.randn(4, 3), torch.rand(4, 3))
    whole = ro.render(tex, frame, cam, shading="lambert", lights=lights)
    outputs, working = budget.render_estimate(4, (32, 32), 3, 4, True, 32 * 32)
    with ro.memory_budget(outputs + 1.5 * working / 4):
        parts = ro.render(tex, frame, cam, shading="lambert", lights=lights)
    assert torch.equal(whole.color, parts.color)


def test_warp_frame_object_builder_and_writer_check_the_budget():
    color, depth = torch.rand(1, 3, 8, 8), torch.full((1, 1, 8, 8), 2.0)
    K = torch.tensor([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]])
    with pytest.raises(ro.ReliefValueError, match="warp_frame: " + REFUSED):
        ro.warp_frame(color, depth, K, torch.eye(4), size=(100000, 100000))
    with pytest.raises(ro.ReliefValueError, match="object_from_sdf: " + REFUSED):
        ro.object_from_sdf(lambda p: p.norm(dim=1) - 0.5, torch.zeros(3), torch.ones(3),
                           resolution=100000)
    with ro.memory_budget("1KiB"), pytest.raises(ro.ReliefValueError,
                                                 match="write_pixels: " + REFUSED):
        write_pixels("/tmp/never_written.png", np.zeros((64, 64, 3), np.uint8))


def test_todays_legal_work_fits_an_8_gib_budget():
    """The suite's and the benchmarks' requests are not refused (nor chunked) by a modest
    machine's budget: 1024^2 lit renders, batches of 64, a 2000-view dataset's batches."""
    with ro.memory_budget("8GiB"):
        for views, size, lit in [(1, (1024, 1024), True), (8, (1024, 1024), True),
                                 (64, (256, 256), True), (8, (64, 64), False)]:
            assert budget.chunk_for_budget("render", views, size, 3, 4, lit,
                                           256 * 256) == views
        assert budget.chunk_for_budget("render", 4, (512, 512), 3, 8, True, 128**2) == 4
