"""The thread pool the compiled CPU kernels split their work on, and the row bands of one
view.

The kernels release the GIL (numba ``nogil``), so plain Python threads run them in
parallel.  A pool made per call would start and join its threads every call: on a 256x256
view that is a noticeable share of a ~1 ms kernel, so the pool is made once and kept (its
threads sleep between calls).  Its tasks never wait on other tasks of the pool, so calls
from several user threads at once share it without a deadlock.

Row bands: one view is split between threads by output rows.  Every thread walks the whole
view's geometry in the single-threaded order but writes only the pixels of the rows it owns,
so each pixel meets the same fragments in the same order as on one thread and the z-test
(whose ties keep the first fragment) picks the same winner: the result is bit-identical
whatever the thread count and whichever rows each thread owns.  Each thread owns one
contiguous band (a cell on a band's edge is set up by both threads, so few edges waste
least), the bands cut where they hold equal numbers of projected vertices
(:func:`balanced_cuts`), so a view that covers only part of the image still keeps every
thread busy.  Interleaved stripes (:data:`STRIPE_ROWS`) are kept for the tests, where they
put many cells on edges between threads.
"""

from __future__ import annotations

import contextlib
import contextvars
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

__all__ = ["SPLIT_MIN_PIXELS", "STRIPE_ROWS", "balanced_cuts", "kernel_threads",
           "kernels_keep_threads", "one_torch_thread", "row_bands", "row_owners", "run_tasks"]

# None: one balanced band of output rows per thread.  A number: interleaved stripes of that
# many rows instead (tests; on the benchmark view 16-row stripes cost each thread 70 % of
# the one-thread kernel, against 50-60 % for bands, since most cells of a slanted row of
# cells then lie on stripe edges).
STRIPE_ROWS: int | None = None

# Views with fewer pixels are not split by rows (one view per thread as for batches): on
# the 2-core development machine, with torch's ops on one thread, one 256x256 view on 2
# threads took 1.12x its 1-thread time (paired median; the three hand-offs between the
# split's passes cost more than the second thread saves), one 512x512 view 0.92x.  Read at
# call time, so that tests can split small views.
SPLIT_MIN_PIXELS = 200_000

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


def balanced_cuts(row_weight: np.ndarray, parts: int) -> np.ndarray:
    """The first row of each of ``parts`` contiguous bands (and the end, ``parts + 1``
    values) that share ``row_weight`` (the projected vertices per output row) evenly; equal
    bands where there is no weight."""
    height = row_weight.shape[0]
    total = int(row_weight.sum())
    if total <= 0:
        return np.linspace(0, height, parts + 1).astype(np.int64)
    cumulative = np.cumsum(row_weight)
    cuts = np.searchsorted(cumulative, total * np.arange(1, parts) / parts, side="left") + 1
    return np.concatenate([[0], np.minimum(cuts, height), [height]]).astype(np.int64)


def row_bands(height: int, cuts: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`row_owners`' pair for each contiguous band ``cuts[k] <= row < cuts[k + 1]``."""
    bands = []
    for first, last in zip(cuts[:-1], cuts[1:], strict=True):
        owned = np.zeros(height, dtype=np.bool_)
        owned[first:last] = True
        owned_before = np.zeros(height + 1, dtype=np.int64)
        np.cumsum(owned, out=owned_before[1:])
        bands.append((owned, owned_before))
    return bands


def row_owners(height: int, part: int, parts: int) -> tuple[np.ndarray, np.ndarray]:
    """The output rows thread ``part`` of ``parts`` writes: ``owned`` ``(height,)`` bool, and
    ``owned_before`` ``(height + 1,)`` int64, the number of owned rows before each row (so
    rows ``r0..r1`` hold an owned one iff ``owned_before[r1 + 1] > owned_before[r0]``, a
    test without a loop).  Stripes of :data:`STRIPE_ROWS` rows (16 where that is None)
    dealt in turn; one part owns every row."""
    rows = np.arange(height)
    owned = (rows // (STRIPE_ROWS or 16)) % max(int(parts), 1) == part
    owned_before = np.zeros(height + 1, dtype=np.int64)
    np.cumsum(owned, out=owned_before[1:])
    return owned, owned_before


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
