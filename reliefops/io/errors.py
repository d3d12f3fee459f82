"""The one error type of :mod:`reliefops.io`."""

from __future__ import annotations

import os

__all__ = ["ReliefIOError", "one_line"]


def one_line(text: str) -> str:
    r"""``text`` with control characters (a newline in a corrupted channel name) and
    undecodable bytes (surrogate escapes) written as escapes: a message stays one printable
    line, whatever a file's header holds.

    Example:
        >>> print(one_line("chan\nnel"))
        chan\nnel
    """
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class ReliefIOError(OSError):
    """A file could not be read or written, or it does not hold what was asked for.

    The message always starts with the path and says what is wrong (and, where one is
    obvious, the fix): ``"/data/brick.exr: truncated or corrupted pixel data (...)"``.
    It subclasses :class:`OSError`, so ``except OSError`` catches it too.

    Attributes:
        path: the offending file, as a string.
        problem: what is wrong, without the path.

    Example:
        >>> err = ReliefIOError("/tmp/x.exr", "no such file")
        >>> str(err)
        '/tmp/x.exr: no such file'
    """

    def __init__(self, path: str | os.PathLike, problem: str, fix: str | None = None) -> None:
        self.path = one_line(os.fsdecode(os.fspath(path)))
        self.problem = one_line(problem if fix is None else f"{problem} ({fix})")
        # Deliberately not OSError's (errno, strerror, filename) form: that would print
        # "[Errno None] None: ..." instead of our message.
        super().__init__(f"{self.path}: {self.problem}")

    def __reduce__(self):
        return (type(self), (self.path, self.problem))
