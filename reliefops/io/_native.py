"""Keep the native image libraries' own stderr lines out of the user's terminal.

OpenImageIO reports its errors through ``geterror()``, which :mod:`reliefops.io._core` puts
in every :class:`~reliefops.io.errors.ReliefIOError`.  Some libraries under it also print
straight to the process's file descriptor 2 (libpng's ``libpng error: IDAT: ...`` on a
truncated PNG, OpenEXR's ``EXR Error ...`` lines), so a clean, one-line error would arrive
with raw lines around it.  Python's ``sys.stderr`` cannot catch those: they bypass it, so
:func:`native_stderr` swaps file descriptor 2 itself for the duration of a native call.

Lines that look like a library's (:data:`NATIVE_PREFIXES`) are kept on the returned
:class:`NativeOutput` for the caller's error message; anything else written to fd 2 in that
window (another thread's warning) is passed on to the real stderr unchanged.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

__all__ = ["native_stderr", "NativeOutput", "NATIVE_PREFIXES"]

# How the libraries under OpenImageIO start the lines they print themselves.
NATIVE_PREFIXES = ("libpng error", "libpng warning", "EXR Error", "EXR Warning", "TIFF",
                   "tiff", "JPEG", "libjpeg", "Corrupt JPEG", "Premature end of JPEG", "OpenEXR",
                   "OIIO", "OpenImageIO")

# fd 2 is one per process: one swap at a time, shared by nested sections of one thread.
_LOCK = threading.RLock()
_state = threading.local()


@dataclass
class NativeOutput:
    """The library lines printed during a :func:`native_stderr` section (filled on exit)."""

    lines: list[str] = field(default_factory=list)

    @property
    def text(self) -> str:
        """The lines as one line (``"; "``-joined), ``""`` when there were none."""
        return "; ".join(self.lines)


def _is_native(line: str) -> bool:
    return line.lstrip().startswith(NATIVE_PREFIXES)


@contextlib.contextmanager
def native_stderr() -> Iterator[NativeOutput]:
    """Capture what native code writes to file descriptor 2 inside the block.

    Yields:
        A :class:`NativeOutput` whose ``lines`` hold, after the block, the library lines
        written meanwhile (other text goes on to the real stderr).  Nested sections share
        the outermost one's capture (their own output stays empty).
    """
    output = NativeOutput()
    with _LOCK:
        if getattr(_state, "active", False):
            yield output
            return
        try:
            sys.stderr.flush()
        except (AttributeError, OSError, ValueError):
            pass
        try:
            saved = os.dup(2)
        except OSError:  # no fd 2 at all (a daemon): nothing to protect
            yield output
            return
        capture = tempfile.TemporaryFile()
        _state.active = True
        try:
            os.dup2(capture.fileno(), 2)
            try:
                yield output
            finally:
                os.dup2(saved, 2)
                capture.seek(0)
                text = capture.read().decode("utf-8", "replace")
                passed_on = []
                for line in text.splitlines(keepends=True):
                    if _is_native(line):
                        if line.strip() and line.strip() not in output.lines:
                            output.lines.append(line.strip())
                    else:
                        passed_on.append(line)
                if passed_on:
                    with contextlib.suppress(OSError):
                        os.write(2, "".join(passed_on).encode("utf-8", "replace"))
        finally:
            _state.active = False
            os.close(saved)
            capture.close()
