"""The thread pool the compiled CPU kernels split their work on.

The kernels release the GIL (numba ``nogil``), so plain Python threads run them in
parallel.  A pool made per call would start and join its threads every call: on a 256x256
view that is a noticeable share of a ~1 ms kernel, so the pool is made once and kept.  Its
tasks never wait on a task that is still queued (only on work another thread is running,
:func:`run_phases`, :func:`run_team`), so calls from several user threads at once share it
without a deadlock.

A batch of views is split by views; one view is split by the kernel that draws it (the mesh
kernel by rows of cells, :func:`reliefops.engines.mesh_cpu.render_mesh`; the ray-march by
rays), each bit-identically.  The mesh kernel's and the ray-march's splits of a view run
as *teams* (:func:`run_team`): one compiled call per thread that claims, draws and waits
without coming back to Python (:mod:`reliefops.engines._sync`).

Between calls the pool's threads sleep, except around a render on several threads: the
render wakes them as it starts (:func:`wake`, from :func:`kernels_keep_threads`), and they
spin, for up to :data:`STANDBY_S`, until its kernels hand them their work; a team's pool
thread spins the same way after its part, for the next call's.  On the 2-core development
machine a sleeping thread took 80-200 us to wake and then waited for the GIL, against a
1-3 ms render; in consecutive renders, standing by took one view on 2 threads to 0.92x,
0.94x, 0.99x, 0.97x and 1.03x its time in five paired runs (a few percent at best).  The
spinning thread holds its core meanwhile (a ``pause`` between reads): on this machine,
whose two cores share a physical core, a thread spinning beside a one-thread render slowed
it by 7-32 %, so a render on one thread never wakes them and first sends any standing by
back to sleep (:func:`stand_down`).
"""

from __future__ import annotations

import contextlib
import contextvars
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import torch

from reliefops.engines import _sync
from reliefops.engines._numba import AVAILABLE

__all__ = ["SPLIT_MIN_PIXELS", "STANDBY_S", "kernel_threads", "kernels_keep_threads",
           "one_torch_thread", "run_phases", "run_tasks", "run_team", "stand_down", "wake"]

# Views with fewer pixels are not split between threads (one view per thread as for
# batches): below it the wake-ups between threads (about 80 us each on the 2-core
# development machine; the mesh kernel's split waits for one between drawing and
# finishing) are a large share of the render.  Read at call time, so that tests can split
# small views.
SPLIT_MIN_PIXELS = 65_536

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_LOCK = threading.Lock()


def _pool(workers: int) -> ThreadPoolExecutor:
    """The shared pool, grown to at least ``workers`` threads (it is never shrunk: idle
    threads cost nothing but their stacks)."""
    with _LOCK:
        return _pool_locked(workers)


def _pool_locked(workers: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_SIZE
    if _POOL is None or _POOL_SIZE < workers:
        old = _POOL
        _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="reliefops-kernel")
        _POOL_SIZE = workers
        if old is not None:
            old.shutdown(wait=False)
    return _POOL


# How long a pool thread woken ahead of a call (:func:`wake`), or done with its part of a
# split view, spins for its next task: longer than a render's Python set-up (0.1-0.7 ms
# on the development machine, the longer when the last render has just left its code out
# of the caches) and its Python after the kernels.
STANDBY_S = 0.002

# The slots of the pool threads standing by (_sync's FREE, STANDING, HANDED, RUNG,
# BUSY_SLOT), and the task handed to each.
_SLOTS = np.zeros(_sync.MAX_TEAM, dtype=np.int64)
_HANDED: list[Callable[[], int | None] | None] = [None] * _sync.MAX_TEAM
_SPINS: list[int] = []  # the spin count of STANDBY_S, timed once


def _standby_spins() -> int:
    if not _SPINS:
        _sync.pause_loop(10)  # compiled (or loaded) first
        start = time.perf_counter()
        _sync.pause_loop(20_000)
        per_spin = max((time.perf_counter() - start) / 20_000, 1e-9)
        _SPINS.append(max(int(STANDBY_S / per_spin), 1))
    return _SPINS[0]


def _stand_by(slot: int) -> None:
    """A pool task: spin on ``slot`` until a task is handed to it (or the time is up),
    run the task, and again while tasks come.  A split view's participant stands by again
    inside its compiled call (:func:`reliefops.engines._sync.team_end`) and returns 1
    where a next task was handed to it meanwhile, 0 where none was (the slot is free);
    after any other task the thread stands by here."""
    handed = _sync.stand_by(_SLOTS, slot, _standby_spins())
    while handed:
        with _LOCK:
            task, _HANDED[slot] = _HANDED[slot], None
        _SLOTS[slot] = _sync.BUSY_SLOT
        outcome = task()
        if outcome == 0:
            return
        if outcome != 1:
            _SLOTS[slot] = _sync.STANDING
            handed = _sync.stand_by(_SLOTS, slot, _standby_spins())


def wake(threads: int) -> None:
    """Have ``threads - 1`` pool threads spin, for up to :data:`STANDBY_S`, for the work of
    a call about to come (a render's kernels on ``threads`` threads, after its Python
    set-up): handed to a spinning thread, a task starts at once, where a sleeping thread
    takes 80-200 us to wake on the development machine (a virtual machine whose idle core
    is halted), and then has to wait for the GIL.  The spinning stops as soon as the work
    comes; it costs the core nothing the render would not use.  A no-op without numba or
    with one thread."""
    wanted = int(threads) - 1
    if wanted < 1 or not AVAILABLE:
        return
    _standby_spins()
    with _LOCK:
        # threads standing by, or running a task after which they will
        ready = int(np.count_nonzero(_SLOTS != _sync.FREE))
        pool = _pool_locked(max(wanted, ready) + 1)
        for slot in range(_sync.MAX_TEAM):
            if ready >= wanted:
                break
            if _SLOTS[slot] == _sync.FREE:
                _SLOTS[slot] = _sync.STANDING
                pool.submit(_stand_by, slot)
                ready += 1


def stand_down() -> None:
    """Send the pool threads standing by with no task handed back to sleep (a render on
    one thread calls it: a spinning thread beside it would slow it)."""
    if not _SLOTS.any():
        return
    with _LOCK:
        for slot in np.flatnonzero(_SLOTS == _sync.STANDING):
            _sync.compare_exchange(_SLOTS, int(slot), _sync.STANDING, _sync.FREE)


def _hand(task: Callable[[], int | None]) -> int:
    """Hand ``task`` to a pool thread standing by, if one is (its slot then ``HANDED``, to
    be rung); returns the slot, or -1."""
    if not _SLOTS.any():
        return -1
    with _LOCK:
        for slot in np.flatnonzero(_SLOTS == _sync.STANDING).tolist():
            if _HANDED[slot] is not None:
                continue
            _HANDED[slot] = task
            if _sync.compare_exchange(_SLOTS, slot, _sync.STANDING,
                                      _sync.HANDED) == _sync.STANDING:
                return slot
            _HANDED[slot] = None  # its time ran out just now
    return -1


def _dispatch(task: Callable[[], None], workers: int) -> None:
    """Run ``task`` on a pool thread: one standing by (:func:`wake`) if any, rung at once,
    else the pool's queue (the pool grown to ``workers`` threads, the tasks of the call)."""
    slot = _hand(task)
    if slot >= 0:
        _sync.compare_exchange(_SLOTS, slot, _sync.HANDED, _sync.RUNG)
        return
    _queue(task, workers)


def _queue(task: Callable[[], object], workers: int) -> None:
    """Submit ``task`` to the pool's queue, the pool grown to ``workers`` threads besides
    those that stand by (a thread standing by takes the tasks handed to it, one after
    another, and never the queue's: without threads of their own, queued tasks could wait
    for as long as another caller keeps rendering)."""
    _pool(workers + int(np.count_nonzero(_SLOTS != _sync.FREE))).submit(task)


def run_team(participant: Callable, args: tuple, parts: int,
             items: tuple[int, ...]) -> None:
    """Run one split view's compiled ``participant`` on the calling thread and
    ``parts - 1`` pool threads (:mod:`reliefops.engines._sync`).

    ``participant(state, bases, slots, spins, me, last, *args)`` starts with
    :func:`~reliefops.engines._sync.team_begin`, claims and runs the items of its phases
    (``items[p]`` in phase ``p``), waits at the end of each phase, and ends with
    :func:`~reliefops.engines._sync.team_end` (returning what it returns), all inside one
    compiled call; ``last`` (the calling thread's) also waits for the last phase's items.
    The items of a phase must write disjoint outputs (then who runs which changes no bit).
    A pool thread that starts late finds its items taken, and one that starts after the
    call returned claims nothing and touches nothing.

    An exception raised by a participant aborts the team (the others stop claiming) and is
    re-raised once no participant is running an item any more (the items write into
    shared outputs, which must not be handed back half written).
    """
    parts = max(1, min(int(parts), _sync.MAX_TEAM))
    state, bases = _sync.team_state(items)
    spins = _standby_spins() if AVAILABLE else 0
    errors: list[BaseException] = []

    def member(me: int) -> Callable[[], int]:
        def run() -> int:
            try:
                return int(participant(state, bases, _SLOTS, spins, me, me == 0, *args))
            except BaseException as exc:  # noqa: BLE001 - re-raised by the caller
                errors.append(exc)
                state[_sync.ABORT] = 1
                state[_sync.BUSY + me] = 0
                return -1
        return run

    try:
        for me in range(1, parts):
            task = member(me)
            slot = _hand(task)
            if slot >= 0:
                # rung by the first participant from inside its compiled call
                state[_sync.LINGER + me] = slot
                state[_sync.RING + state[_sync.RINGS]] = slot
                state[_sync.RINGS] += 1
            else:
                _queue(task, parts - 1)
        member(0)()
    except BaseException:
        state[_sync.ABORT] = 1  # a task not yet started then claims nothing
        raise
    finally:
        # (rung, if the first participant never ran)
        for k in range(int(state[_sync.RINGS])):
            _sync.compare_exchange(_SLOTS, int(state[_sync.RING + k]), _sync.HANDED,
                                   _sync.RUNG)
        if state[_sync.ABORT]:
            # whatever raised, nothing is handed back while a participant still writes
            while state[_sync.BUSY:_sync.BUSY + parts].any():
                time.sleep(1e-4)
    if state[_sync.ABORT]:
        raise errors[0]


def _into(future: Future, task: Callable[[int], None], k: int) -> Callable[[], None]:
    """``task(k)`` with its outcome set on ``future``."""
    def run() -> None:
        try:
            task(k)
        except BaseException as exc:  # noqa: BLE001 - handed to the future
            future.set_exception(exc)
        else:
            future.set_result(None)
    return run


def run_tasks(task: Callable[[int], None], count: int) -> None:
    """Run ``task(k)`` for ``k`` in ``range(count)`` concurrently: ``count - 1`` of them on
    the shared pool and the last on the calling thread (which would otherwise only wait).
    Re-raises the first task's exception, after every task has finished (the tasks write
    into shared outputs, which must not be handed back half written)."""
    if count <= 1:
        if count == 1:
            task(0)
        return
    futures = []
    for k in range(count - 1):
        future: Future = Future()
        futures.append(future)
        _dispatch(_into(future, task, k), count - 1)
    error = None
    try:
        task(count - 1)
    except BaseException as exc:  # noqa: BLE001 - re-raised below, after the others finish
        error = exc
    for future in futures:
        try:
            future.result()
        except BaseException as exc:  # noqa: BLE001
            error = error if error is not None else exc
    if error is not None:
        raise error


def run_phases(phases: Sequence[tuple[Callable[[int], None], int]], count: int) -> None:
    """Run the items of each phase, ``fn(k)`` for ``k`` in ``range(items)``, phase after
    phase, on the calling thread and ``count - 1`` tasks of the shared pool: every
    participant claims the next unclaimed item of the current phase until none is left,
    then waits until the phase's items are done (by whoever claimed them) before the next.

    The items of a phase must write disjoint outputs (then who runs which changes no bit).
    Claiming, rather than one fixed share per thread, keeps a thread that is late off the
    critical path: where a pool thread starts late (on a loaded machine, or a virtual one
    whose second core is away), the calling thread takes its items too, and it never waits
    for a pool task that has claimed nothing (it returns while such a task may still be
    queued: that task then finds nothing left and returns).  A participant waits only on
    items another participant is running, never on a queued task, so calls from several
    threads at once share the pool without a deadlock.

    The first exception raised by an item is re-raised once no item is running any more
    (the items write into shared outputs, which must not be handed back half written);
    after it no participant claims another item.
    """
    if count <= 1:
        for fn, items in phases:
            for k in range(items):
                fn(k)
        return
    cond = threading.Condition()
    claimed = [0] * len(phases)
    done = [0] * len(phases)
    state: dict = {"error": None, "running": 0, "closed": False}

    def participant() -> None:
        for phase, (fn, items) in enumerate(phases):
            while True:
                with cond:
                    if state["error"] is not None or state["closed"]:
                        return
                    if claimed[phase] >= items:
                        break
                    k = claimed[phase]
                    claimed[phase] += 1
                    state["running"] += 1
                try:
                    fn(k)
                except BaseException as exc:  # noqa: BLE001 - re-raised by the caller
                    with cond:
                        state["running"] -= 1
                        if state["error"] is None:
                            state["error"] = exc
                        cond.notify_all()
                    return
                with cond:
                    state["running"] -= 1
                    done[phase] += 1
                    cond.notify_all()
            with cond:
                while done[phase] < items and state["error"] is None:
                    cond.wait()

    for _ in range(count - 1):
        _dispatch(participant, count - 1)
    participant()
    with cond:
        while state["running"]:
            cond.wait()
        state["closed"] = True
        error = state["error"]
    if error is not None:
        raise error


@contextlib.contextmanager
def one_torch_thread(device) -> Iterator[None]:
    """torch's CPU ops of the block on the calling thread alone (a no-op off the CPU).

    For a chain of hundreds of small ops (~10^5 elements, just above torch's grain size):
    each op forks a team of OpenMP threads, which wait for each other at its end by
    spinning.  On a machine with more runnable threads than cores a team member is often
    descheduled for a time slice while the other spins, so every op costs milliseconds: the
    two-pass warp took 3,480 ms on 2 threads against 140 ms on 1 (a plain 128k-element add,
    100 us -> 1 ms).  On an idle machine the second thread saved under a third.  One thread
    also gives the one-thread result whatever the thread count.  With torch's OpenMP
    backend the count is the calling thread's (another thread's calls are unaffected); it
    is restored on exit.
    """
    if getattr(device, "type", device) != "cpu":
        yield
        return
    before = torch.get_num_threads()
    if before == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# The thread count the compiled kernels split their work over, where a caller runs torch's
# own ops on one thread (kernels_keep_threads); None: torch's count.
_KERNEL_THREADS: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "reliefops_kernel_threads", default=None)


def kernel_threads() -> int:
    """The threads a compiled kernel may use now: ``torch.get_num_threads()``, or the count
    :func:`kernels_keep_threads` saved."""
    saved = _KERNEL_THREADS.get()
    return torch.get_num_threads() if saved is None else saved


@contextlib.contextmanager
def kernels_keep_threads(device, pixels: int = 0) -> Iterator[None]:
    """torch's CPU ops of the block on one thread (:func:`one_torch_thread`) while the
    compiled kernels keep the caller's thread count (:func:`kernel_threads`).  From
    :data:`SPLIT_MIN_PIXELS` ``pixels`` on (the call's, all its views'), the pool's
    threads are woken first (:func:`wake`): the kernels will split the work between them.

    Around a compiled render: its torch ops (the fetch, the masks) are a few
    milliseconds, and on two threads each leaves torch's OpenMP worker spinning after it,
    on the core the kernel's second thread needs: one view on 2 threads measured 1.44x its
    1-thread time (mesh, idle machine) and the ray-march's split gained nothing.  On one
    torch thread the kernels' threads have the cores to themselves.
    """
    if getattr(device, "type", device) != "cpu":
        yield
        return
    token = _KERNEL_THREADS.set(kernel_threads())
    if pixels >= SPLIT_MIN_PIXELS:
        wake(kernel_threads())
    try:
        with one_torch_thread(device):
            yield
    finally:
        _KERNEL_THREADS.reset(token)
