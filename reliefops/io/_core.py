"""Low-level OpenImageIO reading and atomic writing; every file access of reliefops goes here.

Reading returns NumPy ``H x W x C`` arrays in the file's native pixel type (or float32) plus
the file's :class:`OpenImageIO.ImageSpec`; every failure becomes a :class:`ReliefIOError`
naming the path.  Writing goes to a temporary file in the destination's folder and is moved
over the final name with :func:`os.replace` only once it is complete, so an interrupted or
failed write never leaves a half-written file under the final name.

Temporary names carry the writer's pid (``.<stem>.<pid>-<id>.tmp<ext>``).  A writer killed
by SIGKILL (or SIGTERM outside the CLI, which turns SIGTERM into a clean exit) cannot delete
its temporary, so every writer sweeps the stale temporaries of its target folder, once per
folder and process every few minutes, before it writes: those whose pid no longer runs and
those older than a day (a pid the system has since reused).  A live writer's temporary,
this process's or another's, is never touched.
"""

from __future__ import annotations

import contextlib
import os
import re
import threading
import time
import uuid
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from reliefops import budget as _budget
from reliefops.io._native import native_stderr
from reliefops.io.errors import ReliefIOError

__all__ = ["open_spec", "read_pixels", "write_pixels", "write_npz", "atomic_path",
           "check_readable", "sweep_stale_temporaries", "TEMP_NAME", "text_attribute",
           "set_io_threads"]

# The temporary names of atomic_path (and of every other atomic writer of reliefops).
TEMP_NAME = re.compile(r"^\.(?P<stem>.*)\.(?P<pid>[0-9]+)-(?P<token>[0-9a-f]{8})"
                       r"\.tmp(?P<suffix>\.[A-Za-z0-9]+)?$")
# A temporary this old is stale whatever its pid says: the pid may have been reused.
STALE_AFTER_S = 24 * 3600
# A folder is swept at most this often per process (a dataset writes thousands of files
# into one folder: listing it before every write would cost more than the writes).
SWEEP_EVERY_S = 600.0
_swept: dict[str, float] = {}
_swept_lock = threading.Lock()

_NP_TO_OIIO = {
    np.dtype(np.uint8): oiio.UINT8,
    np.dtype(np.uint16): oiio.UINT16,
    np.dtype(np.float16): oiio.HALF,
    np.dtype(np.float32): oiio.FLOAT,
}


def _geterror(source) -> str:
    """``source.geterror()``; a message that is not UTF-8 (a corrupted file's bytes echoed
    in it) makes the binding raise UnicodeDecodeError, and is replaced by a note."""
    try:
        return source.geterror()
    except UnicodeDecodeError:
        return "OpenImageIO's message holds bytes that are not UTF-8 (from a corrupted header)"


def _oiio_error(obj=None) -> str:
    message = _geterror(obj) if obj is not None else ""
    message = message or _geterror(oiio)
    message = " ".join(message.split())  # libraries report multi-line errors: keep one line
    return message or "unknown OpenImageIO error"


def text_attribute(spec: oiio.ImageSpec, name: str) -> str | None:
    """The string header attribute ``name``, or None when it is missing or holds another
    type (a corrupted or foreign file: an array where a string belongs must not reach a
    comparison)."""
    try:
        value = spec.getattribute(name)
    except UnicodeDecodeError:  # bytes that are not UTF-8
        return None
    return value if isinstance(value, str) else None


def check_readable(path: str | os.PathLike) -> Path:
    """``path`` as a :class:`Path`; a missing file or a folder raises :class:`ReliefIOError`."""
    path = Path(path)
    if not path.exists():
        raise ReliefIOError(path, "no such file")
    if path.is_dir():
        raise ReliefIOError(path, "is a folder, not an image file")
    return path


def check_writable(path: Path) -> None:
    """``path`` can be written: its folder exists and it is not itself a folder (checked
    before any temporary file exists, so the error names the target, not the temporary).

    Raises:
        ReliefIOError: naming ``path``.
    """
    if not path.parent.exists():
        raise ReliefIOError(path, f"folder {str(path.parent)!r} does not exist",
                            "create it first, e.g. with --out pointing at an existing folder")
    if path.is_dir():
        raise ReliefIOError(path, "is a folder, so no file can be written under that name",
                            "pass a file name inside it, e.g. " + repr(str(path / "out.exr")))


@contextlib.contextmanager
def quiet_native(path: str | os.PathLike) -> Iterator[None]:
    """Run OpenImageIO calls with the native libraries' stderr lines captured
    (:func:`reliefops.io._native.native_stderr`); a :class:`ReliefIOError` raised inside
    gains those of the lines its message does not already hold, on its one line."""
    failure = None
    with native_stderr() as native:
        try:
            yield
        except ReliefIOError as err:
            failure = err
    if failure is None:
        return
    # a library line usually repeats OpenImageIO's message after its own prefix
    extra = [line for line in native.lines
             if line.split(": ", 1)[-1].strip() not in failure.problem]
    if extra:
        raise ReliefIOError(failure.path, f"{failure.problem} [{'; '.join(extra)}]") from None
    raise failure


@contextlib.contextmanager
def _open(path: str | os.PathLike) -> Iterator[oiio.ImageInput]:
    path = check_readable(path)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ReliefIOError(path, f"not a readable image ({_oiio_error()})")
    try:
        yield inp
    finally:
        inp.close()


def open_spec(path: str | os.PathLike) -> oiio.ImageSpec:
    """The header (:class:`OpenImageIO.ImageSpec`) of ``path``'s first subimage, no pixels."""
    with quiet_native(path), _open(path) as inp:
        return inp.spec()


def read_pixels(path: str | os.PathLike, native: bool = False,
                ) -> tuple[np.ndarray, oiio.ImageSpec]:
    """All pixels of ``path`` as an ``H x W x C`` array and its spec.

    Args:
        path: an image file any OpenImageIO plugin reads (EXR, PNG, TIFF, JPEG, HDR, ...).
        native: keep the file's pixel type (uint8, uint16, half, float32); otherwise float32,
            with integer types scaled to ``[0, 1]`` by OpenImageIO (``v / 255``, ``v / 65535``).

    Raises:
        ReliefIOError: missing, unreadable, truncated or corrupted files.
    """
    with quiet_native(path), _open(path) as inp:
        spec = inp.spec()
        if spec.deep:
            raise ReliefIOError(path, "is a deep image; reliefops reads flat images only")
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "unknown" if native else "float")
        if pixels is None:
            raise ReliefIOError(path, f"truncated or corrupted pixel data ({_oiio_error(inp)})")
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:  # single-channel images come back as H x W in some builds
        pixels = pixels[..., None]
    if pixels.dtype == np.float64:
        with np.errstate(invalid="ignore", over="ignore"):  # signalling NaN, huge values
            pixels = pixels.astype(np.float32)
    return pixels, spec


def atomic_path(path: str | os.PathLike) -> Path:
    """A fresh temporary name beside ``path`` that keeps its extension (OpenImageIO picks
    the file format from the extension) and carries this process's pid."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")


def _pid_running(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True  # it exists (another user's), or we cannot tell: keep the file
    # A killed writer is a zombie until its parent (or init) reaps it: it writes no more.
    with contextlib.suppress(OSError, IndexError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat[stat.rindex(")") + 2:].startswith(("Z", "X")):
            return False
    return True


def sweep_stale_temporaries(folder: str | os.PathLike, force: bool = False) -> list[Path]:
    """Delete the stale temporaries (see the module docstring) in ``folder``; returns them.

    Args:
        folder: the folder to sweep (not its subfolders).
        force: sweep even if this process swept the folder a moment ago.
    """
    folder = Path(folder)
    key = os.path.abspath(folder)
    now = time.time()
    with _swept_lock:
        if not force and now - _swept.get(key, -SWEEP_EVERY_S) < SWEEP_EVERY_S:
            return []
        _swept[key] = now
    removed = []
    with contextlib.suppress(OSError):
        with os.scandir(folder) as entries:
            for entry in entries:
                match = TEMP_NAME.match(entry.name)
                if match is None or not entry.is_file(follow_symlinks=False):
                    continue
                with contextlib.suppress(OSError):
                    age = now - entry.stat(follow_symlinks=False).st_mtime
                    pid = int(match.group("pid"))
                    live = pid == os.getpid() or _pid_running(pid)
                    if age > STALE_AFTER_S or not live:
                        os.unlink(entry.path)
                        removed.append(Path(entry.path))
    return removed


def _set_attribute(spec: oiio.ImageSpec, name: str, value) -> None:
    if isinstance(value, bool):
        spec.attribute(name, int(value))
    elif isinstance(value, (int, float, str)):
        spec.attribute(name, value)
    elif isinstance(value, (tuple, list)) and len(value) == 3:
        spec.attribute(name, oiio.TypeDesc("vector"), tuple(float(v) for v in value))
    elif isinstance(value, (tuple, list)) and len(value) == 9:  # a 3x3 matrix, row-major
        spec.attribute(name, oiio.TypeDesc("matrix33"), tuple(float(v) for v in value))
    else:  # pragma: no cover - internal misuse
        raise TypeError(f"unsupported attribute {name}={value!r}")


def write_pixels(path: str | os.PathLike, pixels: np.ndarray,
                 channel_names: Sequence[str] | None = None,
                 attributes: Mapping[str, object] | None = None,
                 compression: str | None = None) -> Path:
    """Write an ``H x W x C`` array (uint8, uint16, float16 or float32) atomically.

    The pixel type of the file is the array's dtype where the format supports it.  The file
    appears under ``path`` only when it is complete (temporary file + :func:`os.replace`).

    Raises:
        ReliefIOError: unknown format, missing folder, or any write failure.
    """
    path = Path(path)
    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.dtype not in _NP_TO_OIIO:  # pragma: no cover - callers convert first
        raise TypeError(f"write_pixels: unsupported dtype {pixels.dtype}")
    check_writable(path)
    height, width, channels = pixels.shape
    _budget.check_memory("write_pixels", float(pixels.nbytes) * _budget.WRITER_COPIES,
                         f"{path.name}: {width}x{height}, {channels} channel(s) of "
                         f"{pixels.dtype}")
    sweep_stale_temporaries(path.parent)
    tmp = atomic_path(path)
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        oiio.geterror()  # clear OpenImageIO's pending message: ours replaces it
        raise ReliefIOError(path, f"no image writer for the extension {path.suffix!r}",
                            "use .exr, .png, .tif, .jpg or .hdr")
    spec = oiio.ImageSpec(width, height, channels, _NP_TO_OIIO[pixels.dtype])
    if channel_names is not None:
        spec.channelnames = tuple(channel_names)
        if "A" in channel_names:
            spec.alpha_channel = list(channel_names).index("A")
        if "Z" in channel_names:
            spec.z_channel = list(channel_names).index("Z")
    if compression is not None:
        spec.attribute("compression", compression)
    for name, value in (attributes or {}).items():
        _set_attribute(spec, name, value)
    with replace_when_done(path, tmp, out):
        if not out.open(str(tmp), spec):
            raise ReliefIOError(path, f"cannot open for writing ({_oiio_error(out)})")
        ok = out.write_image(pixels)
        closed = out.close()
        if not ok or not closed:
            raise ReliefIOError(path, f"write failed ({_oiio_error(out)})")
    return path


@contextlib.contextmanager
def replace_when_done(path: Path, tmp: Path, out):
    """Move the temporary ``tmp`` onto ``path`` when the block completes; on anything that
    interrupts it (an error, KeyboardInterrupt) close ``out`` and delete ``tmp``, so no
    half-written file is ever left under either name."""
    try:
        yield
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            out.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# A fixed member timestamp: numpy.savez stamps each member with the wall clock, so two runs
# would write different bytes; 1980-01-01 is the earliest time a zip entry can hold.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write ``arrays`` as an uncompressed ``.npz`` (what :func:`numpy.load` reads) atomically
    and reproducibly: the same arrays give the same bytes (fixed member timestamps).

    Raises:
        ReliefIOError: missing folder or a failed write.
    """
    path = Path(path)
    if not path.parent.exists():
        raise ReliefIOError(path, f"folder {str(path.parent)!r} does not exist",
                            "create it first")
    arrays = {name: np.asanyarray(array) for name, array in arrays.items()}
    _budget.check_memory("write_npz", float(sum(a.nbytes for a in arrays.values())),
                         f"{path.name}: {len(arrays)} array(s)")
    sweep_stale_temporaries(path.parent)
    tmp = atomic_path(path)
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
            for name, array in arrays.items():
                with archive.open(zipfile.ZipInfo(f"{name}.npy", _ZIP_EPOCH), "w",
                                  force_zip64=True) as member:
                    np.lib.format.write_array(member, array,
                                              allow_pickle=False)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise ReliefIOError(path, f"write failed ({err})") from None
        raise
    return path


def set_io_threads(count: int) -> None:
    """How many threads OpenImageIO may use inside one file's read or write (its ``threads``
    and ``exr_threads`` attributes; OpenEXR compresses a file's blocks on them).  By default
    it uses every core, which is right for one process; N processes writing at once (the
    dataset command's workers) oversubscribe the cores with it, so each takes
    ``cores // N``.  Process-wide; 0 restores OpenImageIO's default (all cores)."""
    count = int(count)
    oiio.attribute("threads", count)
    oiio.attribute("exr_threads", count)  # 0: follow "threads"
