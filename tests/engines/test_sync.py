"""The compiled teams of one split view (``engines._sync`` and ``_threads.run_team``): every
item of every phase runs exactly once, no item starts before the phase before it has
ended, an error raised inside a participant's compiled call is re-raised without a hang
once nothing runs any more, a pool thread that cannot start (or starts after the call)
changes nothing, and the pool threads standing by (``wake``) hand over and give back
their slots whatever the timing."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reliefops.engines import _sync, _threads
from reliefops.engines._numba import AVAILABLE

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")

if AVAILABLE:
    import numba

    @numba.njit(nogil=True)
    def _logging_participant(state, bases, slots, spins, me, last, items, order, who,
                             clock, fail_phase, fail_item, work):
        """Phases of ``items[p]`` items; item ``(p, k)`` takes the next tick of ``clock``
        as it starts (``order[p, k, 0]``) and as it ends (``order[p, k, 1]``), counts its
        runs in ``who[p, k, me]``, spins ``work[k]`` pauses, and raises where it is
        ``(fail_phase, fail_item)``."""
        _sync.team_begin(state, slots, me)
        phases = items.shape[0]
        first = -1
        for phase in range(phases):
            prefer = me % max(items[phase], 1) if first < 0 else first % max(items[phase], 1)
            while True:
                k = _sync.claim(state, bases, me, phase, items[phase], prefer)
                if k < 0:
                    break
                order[phase, k, 0] = _sync.atomic_add(clock, 0, 1)
                who[phase, k, me] += 1
                for _ in range(work[k % work.shape[0]]):
                    _sync.pause()
                if phase == fail_phase and k == fail_item:
                    raise ValueError("item failed")
                order[phase, k, 1] = _sync.atomic_add(clock, 0, 1)
                _sync.item_done(state, bases, me, phase)
                if first < 0:
                    first = k
            if not _sync.wait_done(state, bases, phase, items[phase]):
                return _sync.team_end(state, bases, slots, me, last, 0, 0, spins)
        return _sync.team_end(state, bases, slots, me, last, phases, items[phases - 1],
                              spins)


def _run(items, parts, fail=(-1, -1), work=(0,)):
    items = np.asarray(items, dtype=np.int64)
    width = max(int(items.max()), 1)
    order = np.full((len(items), width, 2), -1, dtype=np.int64)
    who = np.zeros((len(items), width, _sync.MAX_TEAM), dtype=np.int64)
    clock = np.zeros(1, dtype=np.int64)
    args = (items, order, who, clock, fail[0], fail[1], np.asarray(work, dtype=np.int64))
    _threads.run_team(_logging_participant, args, parts, tuple(int(n) for n in items))
    return order, who


def _check_every_item_once_in_phase_order(items, order, who):
    for phase, count in enumerate(items):
        runs = who[phase, :count].sum(axis=1)
        assert (runs == 1).all(), (phase, runs)
        if phase:
            previous = order[phase - 1, :items[phase - 1], 1]
            if len(previous) and count:
                assert order[phase, :count, 0].min() > previous.max()


@pytest.mark.parametrize("parts", [1, 2, 3, 5])
@pytest.mark.parametrize("wake", [False, True])
def test_every_item_runs_once_phase_after_phase(parts, wake):
    items = (7, 4, 0, 1, 3)
    for _ in range(20):
        if wake:
            _threads.wake(parts)
        order, who = _run(items, parts, work=(0, 3000, 100, 20000))
        _check_every_item_once_in_phase_order(items, order, who)
    _threads.stand_down()


@settings(max_examples=40, deadline=None)
@given(items=st.lists(st.integers(0, 9), min_size=1, max_size=5), parts=st.integers(1, 4),
       wake=st.booleans(), spins=st.sampled_from([1, 50, 5000]))
def test_random_teams_and_standby_timings(items, parts, wake, spins):
    """Standing by for 1, 50 or 5000 spins puts the hand-over before, around and after
    the ring: the items run once each, in phase order, whichever thread takes them."""
    saved = _threads._standby_spins()
    _threads._SPINS[:] = [spins]
    try:
        if wake:
            _threads.wake(parts)
        order, who = _run(items, parts, work=(0, 2000))
        _check_every_item_once_in_phase_order(items, order, who)
    finally:
        _threads._SPINS[:] = [saved]
        _threads.stand_down()


@pytest.mark.parametrize("parts", [2, 3])
@pytest.mark.parametrize("fail", [(0, 0), (0, 5), (1, 2)])
def test_an_error_inside_a_participant_is_raised_without_a_hang(parts, fail):
    start = time.perf_counter()
    with pytest.raises(ValueError, match="item failed"):
        _run((6, 3, 2), parts, fail=fail, work=(20000,))
    assert time.perf_counter() - start < 10.0
    # the pool still works, and its threads stand by again
    _threads.wake(parts)
    order, who = _run((6, 3, 2), parts)
    _check_every_item_once_in_phase_order((6, 3, 2), order, who)
    _threads.stand_down()


def test_a_pool_that_is_busy_leaves_every_item_to_the_caller():
    """Every pool thread held by another call: the calling thread runs every item itself
    and returns; the queued participant, run after the call, claims and writes nothing."""
    _run((1,), 2)  # the pool exists
    _threads.stand_down()
    release = threading.Event()
    holders = [_threads._pool(1).submit(release.wait, 10) for _ in range(_threads._POOL_SIZE)]
    try:
        start = time.perf_counter()
        order, who = _run((5, 2), 2)
        assert time.perf_counter() - start < 5.0
        assert who[:, :, 0].sum() == 7 and who[:, :, 1:].sum() == 0
        snapshot = (order.copy(), who.copy())
    finally:
        release.set()
        for holder in holders:
            holder.result()
    time.sleep(0.05)  # the late participant has run by now
    assert np.array_equal(order, snapshot[0]) and np.array_equal(who, snapshot[1])


def test_standing_by_hands_the_task_to_a_spinning_thread_and_gives_the_slot_back():
    _threads.wake(2)
    assert (_threads._SLOTS == _sync.STANDING).sum() == 1
    # a task handed over from Python runs on that thread
    ran = []
    _threads.run_tasks(lambda k: ran.append((k, threading.current_thread().name)), 2)
    assert sorted(k for k, _ in ran) == [0, 1]
    assert any(name.startswith("reliefops-kernel") for _, name in ran)
    deadline = time.perf_counter() + 5.0
    while (_threads._SLOTS != _sync.FREE).any() and time.perf_counter() < deadline:
        time.sleep(0.001)
    assert (_threads._SLOTS == _sync.FREE).all()  # its time ran out: the slot is free again
    _threads.wake(3)
    assert (_threads._SLOTS == _sync.STANDING).sum() == 2
    _threads.stand_down()
    assert (_threads._SLOTS == _sync.FREE).all()


def test_team_state_layout():
    state, bases = _sync.team_state((3, 0, 2))
    assert state.dtype == np.int64 and bases.tolist() == [
        _sync.LINGER + _sync.MAX_TEAM, _sync.LINGER + _sync.MAX_TEAM + 4,
        _sync.LINGER + _sync.MAX_TEAM + 5]
    assert len(state) == bases[-1] + 3
    assert (state[_sync.LINGER:_sync.LINGER + _sync.MAX_TEAM] == -1).all()
    assert not state[:_sync.LINGER].any() and not state[bases[0]:].any()


def test_queued_tasks_do_not_wait_for_threads_standing_by():
    """A pool thread kept standing by by one caller's stream of tasks never takes the
    queue's: a task another caller queues meanwhile gets a thread of its own."""
    stop = threading.Event()

    def keep_handing():
        while not stop.is_set():
            _threads.wake(2)
            _threads.run_tasks(lambda k: time.sleep(0.0002), 2)

    streams = [threading.Thread(target=keep_handing) for _ in range(2)]
    for stream in streams:
        stream.start()
    try:
        time.sleep(0.05)
        for _ in range(20):
            start = time.perf_counter()
            ran = []
            _threads.run_tasks(ran.append, 3)
            assert sorted(ran) == [0, 1, 2]
            assert time.perf_counter() - start < 1.0
    finally:
        stop.set()
        for stream in streams:
            stream.join()
        _threads.stand_down()
