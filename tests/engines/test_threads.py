"""The kernels' thread helpers (``reliefops.engines._threads``): the shared pool, the mesh
kernel's balance of one view's rows of cells between threads, and the one-thread scope of
the two-pass warp (whose result must not depend on the thread count, and which must hand
the caller's count back)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.engines import _threads, mesh_cpu
from tests.engines.test_intra_view_threads import torch_threads
from tests.relations import relation_world


def _head_on(scale, oy, depth=1.0):
    """Coefficients of a head-on view: texel (u, v) at pixel (4 + scale u, oy + scale v)."""
    return np.array([[4.0 * depth, oy * depth, depth], [scale * depth, 0, 0],
                     [0, scale * depth, 0], [0, 0, 0]])


def _strip_weights(height, width, scale, oy, ho, wo):
    """Each row of cells' cost as the balance counts it, computed here row by row: the
    image rows its strip covers times the strip's width on the image, plus one per cell."""
    edges = np.array([0.0, *(np.arange(height) + 0.5), height])
    y = np.clip(oy + scale * edges, 0, ho)
    x_span = np.clip(4 + scale * width, 0, wo) - np.clip(4, 0, wo)
    return np.diff(y) * x_span + mesh_cpu._CELL_COST * (width + 1)


@pytest.mark.parametrize("parts", [1, 2, 3, 5])
@pytest.mark.parametrize("oy", [2.0, -150.0])  # the whole quad in the image, or its top out
def test_balanced_cuts_share_the_image_area_evenly(parts, oy):
    height, width, scale, ho, wo = 100, 60, 2.0, 220, 140
    cuts = np.empty(parts + 1, dtype=np.int64)
    row_cuts = np.empty(parts + 1, dtype=np.int64)
    bottom_first = mesh_cpu._balanced_cuts(_head_on(scale, oy), height, width, ho, wo, 1e-6,
                                           cuts, row_cuts)
    assert not bottom_first  # v grows down the image
    assert cuts[0] == 0 and cuts[-1] == height + 1 and (np.diff(cuts) >= 0).all()
    weight = _strip_weights(height, width, scale, oy, ho, wo)
    shares = [weight[cuts[k]:cuts[k + 1]].sum() for k in range(parts)]
    # each share within one row's cost of an even share
    assert max(abs(share - weight.sum() / parts) for share in shares) <= weight.max() + 1e-9
    if oy < 0 and parts > 1:  # the rows above the image cost a cell each: the first
        assert cuts[1] > (height + 1) // parts  # range is longer than an even one
    # the output rows: the quad covers rows oy .. oy + 200 (clamped), columns 4 .. 124
    covered = np.clip(np.arange(ho) - oy, 0, None) <= scale * height
    covered &= np.arange(ho) >= oy
    row_weight = np.where(covered, 120 + mesh_cpu._EMPTY_PIXEL_COST * 20,
                          mesh_cpu._EMPTY_PIXEL_COST * wo)
    assert row_cuts[0] == 0 and row_cuts[-1] == ho and (np.diff(row_cuts) >= 0).all()
    row_shares = [row_weight[row_cuts[k]:row_cuts[k + 1]].sum() for k in range(parts)]
    assert max(abs(share - row_weight.sum() / parts) for share in row_shares) <= (
        row_weight.max() + 1e-9)


def test_balanced_cuts_are_even_with_a_corner_behind_the_near_plane():
    cuts, row_cuts = np.empty(4, dtype=np.int64), np.empty(4, dtype=np.int64)
    coeffs = _head_on(2.0, 2.0)
    coeffs[2, 2] = -0.02  # z = 1 - 0.02 v: behind the plane z = 0.5 past v = 25
    assert not mesh_cpu._balanced_cuts(coeffs, 100, 60, 220, 140, 0.5, cuts, row_cuts)
    assert list(cuts) == [0, 34, 68, 101]
    assert list(row_cuts) == [0, 74, 147, 220]


def test_balanced_cuts_say_when_the_first_cells_lie_at_the_bottom():
    coeffs = _head_on(2.0, 2.0)
    coeffs[0, 1], coeffs[2, 1] = 210.0, -2.0  # v grows up the image
    cuts, row_cuts = np.empty(3, dtype=np.int64), np.empty(3, dtype=np.int64)
    assert mesh_cpu._balanced_cuts(coeffs, 100, 60, 220, 140, 1e-6, cuts, row_cuts)


def test_a_failing_task_is_raised_after_the_others_finish():
    done = []

    def task(k):
        if k == 0:
            raise ValueError("task 0")
        done.append(k)

    with pytest.raises(ValueError, match="task 0"):
        _threads.run_tasks(task, 3)
    assert sorted(done) == [1, 2]



@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_run_phases_runs_every_item_once_phase_after_phase(count):
    log, lock = [], threading.Lock()

    def item(phase):
        def run(k):
            with lock:
                log.append((phase, k, "start"))
            time.sleep(0.001 * (k % 3))  # items of unequal length
            with lock:
                log.append((phase, k, "end"))
        return run

    _threads.run_phases([(item(0), 7), (item(1), 4), (item(2), 0), (item(3), 1)], count)
    starts = [(phase, k) for phase, k, what in log if what == "start"]
    assert sorted(starts) == [(0, k) for k in range(7)] + [(1, k) for k in range(4)] + [(3, 0)]
    # no item of a phase starts before every item of the phase before has ended
    for position, (phase, _, what) in enumerate(log):
        if what == "start" and phase > 0:
            earlier_ends = sum(1 for p, _, w in log[:position] if p < phase and w == "end")
            assert earlier_ends == sum(1 for p, _, w in log if p < phase and w == "end")


def test_run_phases_does_not_wait_for_a_pool_that_is_busy():
    """Every pool thread held by another call: the calling thread runs every item itself
    and returns (it never waits on a task that is still queued)."""
    _threads.run_phases([(lambda k: None, 1)], 2)  # the pool exists
    release = threading.Event()
    holders = [_threads._pool(1).submit(release.wait, 10) for _ in range(_threads._POOL_SIZE)]
    try:
        ran = []
        start = time.perf_counter()
        _threads.run_phases([(ran.append, 5), (ran.append, 2)], 2)
        assert ran == [0, 1, 2, 3, 4, 0, 1]
        assert time.perf_counter() - start < 5.0
    finally:
        release.set()
        for holder in holders:
            holder.result()


@pytest.mark.parametrize("count", [1, 2, 3])
def test_run_phases_raises_the_first_error_after_the_running_items(count):
    finished, lock = [], threading.Lock()

    def item(k):
        if k == 2:
            raise ValueError("item 2 failed")
        time.sleep(0.005)
        with lock:
            finished.append(k)

    later = []
    with pytest.raises(ValueError, match="item 2 failed"):
        _threads.run_phases([(item, 6), (later.append, 3)], count)
    assert later == []  # no phase after the error
    snapshot = list(finished)
    time.sleep(0.05)
    assert finished == snapshot  # nothing was still running when it was raised


def test_one_torch_thread_restores_the_count_and_leaves_other_threads_alone():
    seen = {}

    def other():
        seen["other"] = torch.get_num_threads()

    with torch_threads(2):
        with _threads.one_torch_thread("cpu"):
            assert torch.get_num_threads() == 1
            worker = threading.Thread(target=other)
            worker.start()
            worker.join()
        assert torch.get_num_threads() == 2
        with _threads.one_torch_thread(torch.device("meta")):  # not the CPU: untouched
            assert torch.get_num_threads() == 2
    # torch's OpenMP count is per thread: a fresh thread starts from the process default
    assert seen["other"] >= 1


@pytest.mark.parametrize("side", ["front", "back"])
def test_two_pass_on_two_threads_is_the_one_thread_result(side):
    world = relation_world(side=side, size=(14, 18))
    results = {}
    for count in (1, 2, 3):
        with torch_threads(count):
            results[count] = ro.render(world.tex, world.frame, world.cam, method="two_pass",
                                       side=side)
            assert torch.get_num_threads() == count
    assert int(results[1].mask.sum()) > 100
    for count in (2, 3):
        for name in ("color", "depth", "mask", "coords"):
            a, b = getattr(results[1], name), getattr(results[count], name)
            assert torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0)), (name, count)
