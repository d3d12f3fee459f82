"""The command line's output checks, in one place: the output folder, the names that become
parts of file names, and the confinement of every written path to the output folder.

Everything here only looks (nothing is created), so a command can check all of its outputs
before it writes its first file.  Errors are :class:`~reliefops.app.errors.SceneError`
(a ``ValueError``: the CLI prints it as one line and exits with status 2) and start with
``where``: the file and key, or the flag (``--out``), the value came from.
"""

from __future__ import annotations

import os
from pathlib import Path

from reliefops.app.errors import SceneError

__all__ = ["check_output_folder", "check_name_part", "confined", "make_output_folder",
           "bad_name_reason"]


def _fail(message: str):
    raise SceneError(message)


def _control_characters(text: str) -> bool:
    return any(ord(c) < 32 or ord(c) == 127 for c in text)


def bad_name_reason(value: str) -> str | None:
    """Why ``value`` cannot be part of a file name inside the output folder, or None."""
    if not value:
        return "is empty"
    if "\0" in value:
        return "holds a NUL character"
    if _control_characters(value):
        return "holds a control character"
    if "/" in value or "\\" in value or (os.sep in value) or (os.altsep and os.altsep in value):
        return "holds a path separator"
    if ".." in value:
        return "holds '..'"
    if value.startswith("."):
        return "starts with '.' (a hidden file)"
    return None


def check_name_part(value: str, where: str) -> str:
    """``value`` as a plain file-name part (no separators, ``..``, NUL or control
    characters, no leading dot).

    Raises:
        SceneError: naming ``where`` and the problem.
    """
    reason = bad_name_reason(value)
    if reason is not None:
        _fail(f"{where}: must be a plain file name without separators, '..', NUL, "
              f"control characters or a leading dot (it names files inside the output "
              f"folder); it {reason}, but got {value!r}")
    return value


def check_output_folder(path: str | os.PathLike, where: str) -> Path:
    """The resolved output folder ``path``: an existing folder, or a new one whose parent
    folder exists; writable.  Nothing is created.

    Raises:
        SceneError: a NUL or control character, a file in the way, a missing parent folder,
            or a folder that cannot be written; naming ``where``.
    """
    text = os.fspath(path)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if not text or "\0" in text or _control_characters(text):
        _fail(f"{where}: must be a folder path without NUL or control characters, "
                         f"but got {text!r}")
    folder = Path(text).expanduser().resolve()
    if folder.exists() and not folder.is_dir():
        _fail(f"{where}: {str(folder)!r} is a file, not a folder (name a folder, "
                         f"new or existing), but got {text!r}")
    probe = folder if folder.is_dir() else folder.parent
    if not probe.exists():
        _fail(f"{where}: the parent folder {str(probe)!r} does not exist (create "
                         f"it first; only the last folder is created), but got {text!r}")
    if not probe.is_dir():
        _fail(f"{where}: {str(probe)!r} is a file, not a folder, but got {text!r}")
    if not os.access(probe, os.W_OK | os.X_OK):
        _fail(f"{where}: {str(probe)!r} is not writable, but got {text!r}")
    return folder


def make_output_folder(folder: Path, where: str) -> Path:
    """Create the (checked) output folder; an OS failure becomes a :class:`SceneError`."""
    try:
        folder.mkdir(exist_ok=True)
    except OSError as err:
        _fail(f"{where}: cannot create the folder {str(folder)!r} "
                         f"({err.strerror or err})")
    return folder


def confined(folder: Path, name: str, where: str) -> Path:
    """``folder / name``, checked to stay inside ``folder`` once resolved.

    Raises:
        SceneError: the path leaves ``folder`` (a name with ``..`` or a separator slipped
            through, or a symbolic link inside the folder points out of it).
    """
    path = folder / name
    resolved = path.resolve()
    if resolved.parent != folder.resolve():
        _fail(f"{where}: the file {name!r} would be written outside the output "
                         f"folder {str(folder)!r}, but got {str(resolved)!r}")
    return path
