"""The memory budget: every render and writer estimates its peak memory from the sizes of
its request, before it allocates anything, and refuses a request past the budget.

The budget, in the order it is looked up:

1. :func:`memory_budget` as a context manager (``with ro.memory_budget("2GiB"): ...``) or
   :func:`set_memory_budget` (process-wide);
2. the environment variable ``RELIEFOPS_MEMORY_BUDGET`` (``"4GiB"``, ``"500MB"``,
   ``"1e9"`` bytes, ``"50%"`` of the available memory, or ``"off"``);
3. the default: :data:`DEFAULT_FRACTION` (75 %) of the memory available when the check runs
   (``MemAvailable`` of ``/proc/meminfo``, else psutil, else the physical memory from
   ``os.sysconf``, else :data:`FALLBACK_AVAILABLE` = 8 GiB; read at most every 0.25 s).

The CLI's ``--memory-budget`` sets (1) for the command.  A request past the budget raises
:class:`~reliefops.ReliefValueError` naming the op, the estimate, the budget and the knobs;
a refusal costs arithmetic only (no allocation).  Where the work splits cleanly (the views
of a batch), :func:`reliefops.render` renders it in chunks that fit instead of refusing;
only the outputs themselves, or one view, must fit.

The estimates are deliberately simple upper bounds per pixel and per texel (see the
``*_BYTES`` constants, calibrated on the CPU engines with some headroom); they are meant to
catch requests that cannot possibly fit (a 100000 x 100000 render, a margin of 10**6), not
to predict the allocator to the megabyte.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import os
import re
import time
from collections.abc import Iterator

from reliefops._validation import ReliefValueError

__all__ = ["DEFAULT_FRACTION", "ENV_VAR", "FALLBACK_AVAILABLE", "memory_budget",
           "set_memory_budget", "current_budget", "available_memory", "parse_bytes",
           "check_memory", "format_bytes", "render_estimate", "chunk_for_budget"]

ENV_VAR = "RELIEFOPS_MEMORY_BUDGET"
DEFAULT_FRACTION = 0.75
FALLBACK_AVAILABLE = 8 * 2**30

# Working memory per output pixel and view, in scalars of the render's dtype: rays,
# base-plane points, depth keys, the fetch grid and the engines' scratch (the mesh engine's
# z-buffer and barycentrics, the ray marcher's samples).  Measured: 20-50 scalars per pixel
# at 512^2-1024^2 on the CPU engines; 48 leaves headroom.
RENDER_WORK_SCALARS = 48
# Lit shadings add normals, positions, light and view vectors per pixel.
SHADING_WORK_SCALARS = 16
# The pre-warp's working arrays per texel of its domain and view (warped positions, offset
# map, masks, the two-pass keys); the domain is the texture grown by the margin.
PREWARP_WORK_SCALARS = 16

# warp_frame, in float64 scalars: per source pixel (vertex grid, two triangles, tears) and
# per target pixel (z-buffer, barycentrics, coords, depth; plus the colour channels).
WARP_SOURCE_SCALARS = 48
WARP_TARGET_SCALARS = 24
# The object builders per face texel: float64 rays, the SDF's samples, colour and normals.
OBJECT_TEXEL_BYTES = 512
# A writer's peak beside its input array: the contiguous converted copy and the library's
# buffer, in multiples of the converted pixel array.
WRITER_COPIES = 3

_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9,
          "gb": 10**9, "t": 10**12, "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30,
          "tib": 2**40}
_OFF = ("off", "none", "unlimited", "inf")
_BYTES = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*([a-z%]*)\s*$", re.IGNORECASE)

# The budget set by memory_budget / set_memory_budget: bytes, a fraction of the available
# memory (a float in (0, 1]) for "50%", or math.inf for "off"; None: not set here.
_OVERRIDE: contextvars.ContextVar[tuple[str, float] | None] = contextvars.ContextVar(
    "reliefops_memory_budget", default=None)
_PROCESS_OVERRIDE: tuple[str, float] | None = None


def parse_bytes(value: object, what: str = "memory budget") -> tuple[str, float]:
    """Parse a budget: an int/float of bytes, ``"4GiB"``, ``"500MB"``, ``"1e9"``, ``"50%"``
    or ``"off"``.

    Returns:
        ``("bytes", n)``, ``("fraction", f)`` or ``("off", inf)``.

    Raises:
        ReliefValueError: anything else, or a budget that is not positive.
    """
    if isinstance(value, bool):
        raise ReliefValueError(f"{what}: must be bytes (e.g. 4GiB, 500MB, 1e9), a percentage "
                               f"of the available memory (50%) or off, but got {value!r}")
    if isinstance(value, (int, float)):
        if not math.isfinite(value) or value <= 0:
            raise ReliefValueError(f"{what}: must be a positive finite number of bytes, "
                                   f"but got {value!r}")
        return "bytes", float(value)
    if isinstance(value, str):
        text = value.strip().lower()
        if text in _OFF:
            return "off", math.inf
        match = _BYTES.match(text)
        if match and match.group(2) == "%":
            percent = float(match.group(1))
            if 0 < percent <= 100:
                return "fraction", percent / 100
        elif match and match.group(2) in _UNITS:
            amount = float(match.group(1)) * _UNITS[match.group(2)]
            if amount > 0 and math.isfinite(amount):
                return "bytes", amount
    raise ReliefValueError(f"{what}: must be bytes (e.g. 4GiB, 500MB, 1e9), a percentage of "
                           f"the available memory in (0, 100] (50%) or off, but got "
                           f"{value!r}")


# The last reading of the available memory and when it was taken: every render asks, and
# reading /proc/meminfo costs 0.1-0.7 ms, a sixth of a small render; memory that can change
# the verdict on a request does not come and go within a fraction of a second.
_AVAILABLE_MAX_AGE_S = 0.25
_last_available: tuple[float, int] | None = None


def available_memory() -> int:
    """Bytes of memory available to a new allocation now (see the module docstring), read
    at most every quarter of a second."""
    global _last_available
    now = time.monotonic()
    if _last_available is not None and now - _last_available[0] < _AVAILABLE_MAX_AGE_S:
        return _last_available[1]
    available = _read_available_memory()
    _last_available = (now, available)
    return available


def _read_available_memory() -> int:
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    try:
        import psutil  # optional: not a dependency
    except ImportError:
        pass
    else:
        return int(psutil.virtual_memory().available)
    with contextlib.suppress(ValueError, OSError, AttributeError):
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    return FALLBACK_AVAILABLE


def _setting() -> tuple[tuple[str, float], str]:
    """The budget in force and where it comes from (for the message)."""
    override = _OVERRIDE.get()
    if override is not None:
        return override, "set by reliefops.memory_budget / --memory-budget"
    if _PROCESS_OVERRIDE is not None:
        return _PROCESS_OVERRIDE, "set by reliefops.set_memory_budget"
    text = os.environ.get(ENV_VAR)
    if text:
        return parse_bytes(text, f"${ENV_VAR}"), f"from ${ENV_VAR}={text}"
    return ("fraction", DEFAULT_FRACTION), (f"the default, {DEFAULT_FRACTION:.0%} of the "
                                            "available memory")


def current_budget() -> float:
    """The budget in bytes in force now (``math.inf`` when off)."""
    (kind, amount), _ = _setting()
    if kind == "fraction":
        return amount * available_memory()
    return amount


@contextlib.contextmanager
def memory_budget(limit: int | float | str | None) -> Iterator[None]:
    """Within the block, requests are checked against ``limit`` (bytes, ``"4GiB"``,
    ``"50%"``, ``"off"``; None: the environment variable or the default).

    Example:
        >>> import reliefops as ro
        >>> with ro.memory_budget("64MiB"):
        ...     ro.budget.current_budget() == 64 * 2**20
        True
    """
    token = _OVERRIDE.set(None if limit is None else parse_bytes(limit))
    try:
        yield
    finally:
        _OVERRIDE.reset(token)


def set_memory_budget(limit: int | float | str | None) -> None:
    """Set the budget for the whole process (None: back to the environment / default)."""
    global _PROCESS_OVERRIDE
    _PROCESS_OVERRIDE = None if limit is None else parse_bytes(limit)


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units: ``"1.5 GiB"``."""
    if math.isinf(n):
        return "unlimited"
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


def check_memory(op: str, estimate: float, what: str) -> None:
    """Raise :class:`ReliefValueError` when ``estimate`` bytes exceed the budget.

    Args:
        op: the op asking (named first in the message).
        estimate: its estimated peak, in bytes.
        what: the sizes behind the estimate, e.g. ``"8 views of 1024x1024"``.
    """
    (kind, amount), source = _setting()
    if kind == "off":
        return
    budget = amount * available_memory() if kind == "fraction" else amount
    if estimate > budget:
        raise ReliefValueError(
            f"{op}: the request needs about {format_bytes(estimate)} ({what}), more than the "
            f"memory budget of {format_bytes(budget)} ({source}); make it smaller, or raise "
            f"the budget with reliefops.memory_budget(...), ${ENV_VAR} (e.g. 16GiB) or the "
            f"CLI's --memory-budget, but got an estimate of {int(estimate)} bytes")


def over_budget(estimate: float) -> bool:
    """Whether ``estimate`` bytes exceed the budget (no error)."""
    return estimate > current_budget()


def render_estimate(views: int, size: tuple[int, int], channels: int, itemsize: int,
                    lit: bool = False, prewarp_texels: int = 0) -> tuple[float, float]:
    """``(outputs, working)`` bytes of a render of ``views`` views of ``size``.

    Outputs (kept): colour, depth, coords, normal, mask.  Working (freed when the call
    returns): see the ``*_SCALARS`` constants.
    """
    pixels = float(views) * size[0] * size[1]
    outputs = pixels * ((channels + 1 + 2 + 3) * itemsize + 1)
    working = pixels * (RENDER_WORK_SCALARS + (SHADING_WORK_SCALARS if lit else 0)) * itemsize
    working += float(views) * prewarp_texels * PREWARP_WORK_SCALARS * itemsize
    return outputs, working


def chunk_for_budget(op: str, views: int, size: tuple[int, int], channels: int,
                     itemsize: int, lit: bool = False, prewarp_texels: int = 0) -> int:
    """How many of ``views`` views to render per call so the request fits the budget:
    ``views`` when it all fits, fewer when it fits in chunks.

    Raises:
        ReliefValueError: not even the outputs plus one view fit.
    """
    outputs, working = render_estimate(views, size, channels, itemsize, lit, prewarp_texels)
    budget = current_budget()
    if outputs + working <= budget:
        return views
    per_view = working / max(views, 1)
    fits = int((budget - outputs) // per_view) if per_view > 0 else views
    if fits >= 1:
        return min(fits, views)
    detail = f"{views} view(s) of {size[0]}x{size[1]}, {channels} channel(s)"
    if prewarp_texels:
        detail += f", a pre-warp domain of {prewarp_texels} texels per view"
    check_memory(op, outputs + per_view, detail)
    return 1  # pragma: no cover - check_memory raised
