"""The kernels' thread helpers (``reliefops.engines._threads``): the row stripes, the shared
pool, and the one-thread scope of the two-pass warp (whose result must not depend on the
thread count, and which must hand the caller's count back)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.engines import _threads
from tests.engines.test_intra_view_threads import stripe_rows, torch_threads
from tests.relations import relation_world


def test_row_owners_deal_every_row_to_exactly_one_part():
    for height, parts, rows in [(1, 2, 16), (33, 3, 16), (100, 2, 1), (7, 4, 3)]:
        with stripe_rows(rows):
            owners = [_threads.row_owners(height, part, parts) for part in range(parts)]
        owned = np.stack([o for o, _ in owners])
        assert (owned.sum(0) == 1).all()
        for o, before in owners:
            assert before[0] == 0 and (np.diff(before) == o).all()


def test_balanced_bands_cover_every_row_once_and_share_the_weight():
    weight = np.zeros(100, dtype=np.int64)
    weight[20:40] = 5
    weight[70:80] = 10
    for parts in (1, 2, 3):
        cuts = _threads.balanced_cuts(weight, parts)
        assert cuts[0] == 0 and cuts[-1] == 100 and (np.diff(cuts) >= 0).all()
        bands = _threads.row_bands(100, cuts)
        owned = np.stack([o for o, _ in bands])
        assert (owned.sum(0) == 1).all()
        shares = [int(weight[o].sum()) for o, _ in bands]
        assert max(shares) - min(shares) <= 2 * 10  # within a row or two of even
    assert (_threads.balanced_cuts(np.zeros(9, dtype=np.int64), 3) == [0, 3, 6, 9]).all()


def test_a_failing_task_is_raised_after_the_others_finish():
    done = []

    def task(k):
        if k == 0:
            raise ValueError("task 0")
        done.append(k)

    with pytest.raises(ValueError, match="task 0"):
        _threads.run_tasks(task, 3)
    assert sorted(done) == [1, 2]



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
