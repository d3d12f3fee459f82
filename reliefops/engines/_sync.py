"""Claims and waits between the threads of one split view, inside the compiled kernels.

A view split between threads (:func:`reliefops.engines._threads.run_team`) runs as one
compiled call per thread, a *participant*, which claims the items of each phase (a range of
rows to draw, a band to finish), runs them and waits at the end of each phase until the
phase's items are done, all without returning to Python.  Waiting in Python (a condition
variable) cost every hand-off a thread wake-up and a turn of the GIL, 80-200 us each on the
2-core development machine against phases of 0.5-1 ms; here a waiting thread spins on the
phase's counter (``pause`` between reads), then yields its core between reads
(``sched_yield``) while another thread is still running an item of the phase.

A team's state is one ``int64`` array (:func:`team_state`):

- ``state[ABORT]``: set by a participant's Python wrapper when its call raised; every
  wait then returns at once and no participant claims another item;
- ``state[RINGS]``: how many pool threads standing by were handed the team's tasks, their
  slots from ``state[RING]`` on: the first participant rings them as it starts
  (:func:`team_begin`), from inside its compiled call, so that they take the GIL while it
  holds none;
- ``state[BUSY + me]``: 1 while participant ``me`` runs an item (its wrapper clears it if
  the call raised), so the caller can wait until nobody writes the outputs any more;
- ``state[LINGER + me]``: the slot of the pool thread running participant ``me`` (-1: not
  a pool thread standing by), which after its items spins for its next task
  (:func:`team_end`) instead of going back to Python while the caller finishes in Python;
- per phase ``p``, from ``bases[p]``: the count of its items done, then one claim flag
  per item.

A pool thread standing by (:func:`reliefops.engines._threads.wake`) spins on its *slot*,
one ``int64`` of a shared array: ``FREE`` (no thread), ``STANDING`` (spinning, no task),
``HANDED`` (a task handed over, not yet rung), ``RUNG`` (go), ``BUSY_SLOT`` (running it).

Claims are atomic exchanges and counts atomic additions (LLVM ``atomicrmw``, sequentially
consistent), reads are acquire loads: an item's writes are seen by whoever sees it counted.
A participant waits only on items another participant has claimed and is running, never on
one nobody has claimed, so a thread that starts late (or never) only means the others take
its items.
"""

from __future__ import annotations

import platform
import sys

import numpy as np

from reliefops.engines._numba import AVAILABLE, njit, njit_inline

__all__ = ["ABORT", "BUSY", "BUSY_SLOT", "FREE", "HANDED", "LINGER", "MAX_TEAM", "RING",
           "RINGS", "RUNG", "SPINS_BEFORE_YIELD", "STANDING", "atomic_add",
           "atomic_compare_exchange", "atomic_exchange", "atomic_load", "claim",
           "compare_exchange", "item_done", "pause", "pause_loop", "stand_by", "team_begin",
           "team_end", "team_state", "wait_done", "yield_core"]

# The most participants a team has.
MAX_TEAM = 64
ABORT = 0
RINGS = 1
RING = 2
BUSY = RING + MAX_TEAM
LINGER = BUSY + MAX_TEAM
_PHASES = LINGER + MAX_TEAM
# Reads of a counter with a ``pause`` between them (about 30 ns each on the development
# machine: ~60 us in all) before a waiting thread starts yielding its core between reads.
SPINS_BEFORE_YIELD = 2048
# A standing-by pool thread's slot (see the module docstring).
FREE, STANDING, HANDED, RUNG, BUSY_SLOT = 0, 1, 2, 3, 4

_MACHINE = platform.machine().lower()
_X86 = _MACHINE in ("x86_64", "amd64", "i386", "i686", "x86")

if AVAILABLE:
    import numba
    from llvmlite import ir
    from numba.core import cgutils
    from numba.extending import intrinsic

    def _element(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.gep(array.data, [args[1]])

    def _int64_array(array) -> bool:
        return isinstance(array, numba.types.Array) and array.dtype == numba.types.int64

    def _read_modify_write(operation: str):
        """An intrinsic ``(array, flat_index, value) -> old`` doing LLVM's ``atomicrmw
        operation`` on the element (sequentially consistent)."""

        def typing(typingctx, array, flat_index, value):
            if not (_int64_array(array) and isinstance(flat_index, numba.types.Integer)
                    and isinstance(value, numba.types.Integer)):
                return None

            def codegen(context, builder, signature, args):
                operand = context.cast(builder, args[2], signature.args[2], numba.types.int64)
                return builder.atomic_rmw(operation, _element(context, builder, signature, args),
                                          operand, "seq_cst")

            return numba.types.int64(array, flat_index, value), codegen

        return intrinsic(typing)

    # ``array.flat[flat_index] = value`` atomically; returns the value it held.
    atomic_exchange = _read_modify_write("xchg")
    # ``array.flat[flat_index] += value`` atomically; returns the value it held.
    atomic_add = _read_modify_write("add")

    @intrinsic
    def atomic_compare_exchange(typingctx, array, flat_index, expected, value):
        """``array.flat[flat_index] = value`` if it holds ``expected``, atomically; returns
        the value it held (``expected`` where it was replaced)."""
        if not (_int64_array(array) and isinstance(flat_index, numba.types.Integer)
                and isinstance(expected, numba.types.Integer)
                and isinstance(value, numba.types.Integer)):
            return None

        def codegen(context, builder, signature, args):
            old = context.cast(builder, args[2], signature.args[2], numba.types.int64)
            new = context.cast(builder, args[3], signature.args[3], numba.types.int64)
            pair = builder.cmpxchg(_element(context, builder, signature, args), old, new,
                                   "seq_cst", "seq_cst")
            return builder.extract_value(pair, 0)

        return numba.types.int64(array, flat_index, expected, value), codegen

    @intrinsic
    def atomic_load(typingctx, array, flat_index):
        """``array.flat[flat_index]``, read anew on every call (an acquire load: the
        compiler may not keep it in a register across a loop, nor move later reads before
        it)."""
        if not (_int64_array(array) and isinstance(flat_index, numba.types.Integer)):
            return None

        def codegen(context, builder, signature, args):
            return builder.load_atomic(_element(context, builder, signature, args), "acquire",
                                       8)

        return numba.types.int64(array, flat_index), codegen

    def _hint_call(builder, name, argument_types, arguments, result=None):
        function = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(result or ir.VoidType(), argument_types), name)
        builder.call(function, arguments)

    @intrinsic
    def pause(typingctx):
        """The CPU's spin-wait hint (x86 ``pause``, ARM ``yield``; nothing elsewhere): a
        spinning thread leaves the core's resources to the other hardware thread and
        saves power."""

        def codegen(context, builder, signature, args):
            if _X86:
                _hint_call(builder, "llvm.x86.sse2.pause", [], [])
            elif _MACHINE in ("aarch64", "arm64"):
                i32 = ir.IntType(32)
                _hint_call(builder, "llvm.aarch64.hint", [i32], [ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return numba.types.void(), codegen

    @intrinsic
    def yield_core(typingctx):
        """Give the core to another runnable thread (POSIX ``sched_yield``; on Windows a
        ``pause``, its libraries' names being out of the compiler's reach)."""

        def codegen(context, builder, signature, args):
            if sys.platform != "win32":
                _hint_call(builder, "sched_yield", [], [], ir.IntType(32))
            elif _X86:
                _hint_call(builder, "llvm.x86.sse2.pause", [], [])
            return context.get_dummy_value()

        return numba.types.void(), codegen
else:  # pragma: no cover - exercised only where numba is missing (no kernel runs then)

    def atomic_exchange(array, flat_index, value):
        old = int(array.flat[flat_index])
        array.flat[flat_index] = value
        return old

    def atomic_add(array, flat_index, value):
        old = int(array.flat[flat_index])
        array.flat[flat_index] = old + value
        return old

    def atomic_compare_exchange(array, flat_index, expected, value):
        old = int(array.flat[flat_index])
        if old == expected:
            array.flat[flat_index] = value
        return old

    def atomic_load(array, flat_index):
        return int(array.flat[flat_index])

    def pause():
        """No spin-wait hint without numba."""

    yield_core = pause


@njit_inline
def claim(state, bases, me, phase, items, prefer):
    """Participant ``me`` claims an item of ``phase`` (``items`` of them): ``prefer``
    first, then the next ones cyclically.  Returns the item, ``me`` then marked busy until
    :func:`item_done`; or -1 when every item is taken or the team was aborted."""
    atomic_exchange(state, BUSY + me, 1)
    for step in range(items):
        item = (prefer + step) % items
        if atomic_load(state, ABORT) != 0:
            break
        if atomic_exchange(state, bases[phase] + 1 + item, 1) == 0:
            return item
    atomic_exchange(state, BUSY + me, 0)
    return -1


@njit_inline
def item_done(state, bases, me, phase):
    """Participant ``me`` counts an item of ``phase`` done (after its writes) and is no
    longer busy."""
    atomic_add(state, bases[phase], 1)
    atomic_exchange(state, BUSY + me, 0)


@njit_inline
def wait_done(state, bases, phase, items):
    """Wait until every item of ``phase`` is done; False if the team was aborted first."""
    spins = 0
    while atomic_load(state, bases[phase]) < items:
        if atomic_load(state, ABORT) != 0:
            return False
        if spins < SPINS_BEFORE_YIELD:
            pause()
            spins += 1
        else:
            yield_core()
    return True


@njit_inline
def _stand_by(slots, slot, spins):
    """Spin on ``slots[slot]`` (``STANDING``, it may become ``HANDED``) until it is rung, for
    at most ``spins`` reads; then leave it ``FREE`` if nothing was handed.  Returns
    whether a task was handed (rung or not: a task handed just as the time ran out is
    run all the same)."""
    for _ in range(spins):
        state = atomic_load(slots, slot)
        if state == RUNG:
            return True
        if state == FREE:  # stood down (reliefops.engines._threads.stand_down)
            return False
        pause()
    return atomic_compare_exchange(slots, slot, STANDING, FREE) != STANDING


@njit
def stand_by(slots, slot, spins):
    """A pool thread standing by on ``slot`` (:func:`reliefops.engines._threads.wake`):
    returns whether a task was handed to it (see :func:`_stand_by`)."""
    return _stand_by(slots, slot, spins)


@njit
def compare_exchange(array, index, expected, value):
    """:func:`atomic_compare_exchange` for Python callers."""
    return atomic_compare_exchange(array, index, expected, value)


@njit_inline
def team_begin(state, slots, me):
    """A participant starts: the first rings the pool threads standing by that were handed
    the team's other participants (``HANDED`` to ``RUNG``)."""
    if me == 0:
        for k in range(state[RINGS]):
            atomic_compare_exchange(slots, state[RING + k], HANDED, RUNG)


@njit_inline
def team_end(state, bases, slots, me, last, phases, items, spins):
    """A participant ends: ``last`` (the caller's) waits until the last phase's ``items``
    are done (``phases`` phases); a pool thread standing by stands by again on its slot
    (``state[LINGER + me]``) for its next task, for ``spins`` reads.  Returns 1 where a
    task was handed to it meanwhile, 0 where none was (its slot is ``FREE`` again), -1
    where it did not stand by (the caller, or not a thread standing by)."""
    if last:
        if phases > 0:  # (0: the team was aborted, nothing to wait for)
            wait_done(state, bases, phases - 1, items)
        return -1
    slot = state[LINGER + me]
    if slot < 0:
        return -1
    atomic_exchange(slots, slot, STANDING)
    return 1 if _stand_by(slots, slot, spins) else 0


@njit
def pause_loop(count):
    """``count`` spin-wait hints (to time one)."""
    for _ in range(count):
        pause()


def team_state(items: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A fresh team state for phases of ``items[p]`` items each, and the phases' bases
    (see the module docstring)."""
    bases = np.empty(len(items), dtype=np.int64)
    at = _PHASES
    for phase, count in enumerate(items):
        bases[phase] = at
        at += 1 + int(count)
    state = np.zeros(at, dtype=np.int64)
    state[LINGER:LINGER + MAX_TEAM] = -1
    return state, bases
