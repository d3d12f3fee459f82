"""The thread pool the compiled CPU kernels split their work on.

The kernels release the GIL (numba ``nogil``), so plain Python threads run them in
parallel.  A pool made per call would start and join its threads every call: on a 256x256
view that is a noticeable share of a ~1 ms kernel, so the pool is made once and kept (its
threads sleep between calls).  Its tasks never wait on a task that is still queued (only on
work another thread is running, :func:`run_phases`), so calls from several user threads at
once share it without a deadlock.

A batch of views is split by views; one view is split by the kernel that draws it (the mesh
kernel by rows of cells, :func:`reliefops.engines.mesh_cpu.render_mesh`; the ray-march by
rays), each bit-identically.
"""

from __future__ import annotations

import contextlib
import contextvars
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor

import torch

__all__ = ["SPLIT_MIN_PIXELS", "kernel_threads", "kernels_keep_threads", "one_torch_thread",
           "run_phases", "run_tasks"]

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
    global _POOL, _POOL_SIZE
    with _LOCK:
        if _POOL is None or _POOL_SIZE < workers:
            old = _POOL
            _POOL = ThreadPoolExecutor(max_workers=workers,
                                       thread_name_prefix="reliefops-kernel")
            _POOL_SIZE = workers
            if old is not None:
                old.shutdown(wait=False)
        return _POOL


def run_tasks(task: Callable[[int], None], count: int) -> None:
    """Run ``task(k)`` for ``k`` in ``range(count)`` concurrently: ``count - 1`` of them on
    the shared pool and the last on the calling thread (which would otherwise only wait).
    Re-raises the first task's exception, after every task has finished (the tasks write
    into shared outputs, which must not be handed back half written)."""
    if count <= 1:
        if count == 1:
            task(0)
        return
    futures = [_pool(count - 1).submit(task, k) for k in range(count - 1)]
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

    pool = _pool(count - 1)
    for _ in range(count - 1):
        pool.submit(participant)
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
def kernels_keep_threads(device) -> Iterator[None]:
    """torch's CPU ops of the block on one thread (:func:`one_torch_thread`) while the
    compiled kernels keep the caller's thread count (:func:`kernel_threads`).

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
    try:
        with one_torch_thread(device):
            yield
    finally:
        _KERNEL_THREADS.reset(token)
