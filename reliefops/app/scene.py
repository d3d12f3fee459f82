"""Scene files for ``reliefops render``: TOML in, validated up front, rendered to files.

A scene names relief textures and/or relief objects (from files, or the built-in demo
assets), where they sit, the cameras (intrinsics plus look-at, OpenCV extrinsics, or an orbit
of N views), lights, an environment, the shading and the output formats.  The full reference
with every key is ``docs/scene-file.md``; a minimal scene::

    [[relief]]
    file = "wall.exr"                 # written by reliefops.io.save_relief (frame inside)

    [[camera]]
    size = [240, 320]                 # [height, width] in pixels
    fov_deg = 45
    orbit = { radius = 2.5, elevation_deg = 30, views = 8 }

Validation happens before anything is loaded or rendered: every error is a
:class:`SceneError` whose one-line message names the file, the key and the fix, e.g.
``scene.toml: [[relief]] #1: key 'displacement': file 'd.png' does not exist (paths are
relative to the scene file's folder /data)``.

Convention:
    Vectors are ``[x, y, z]`` lists in world units, matrices are lists of rows (``K``, ``R``
    row-major, as NumPy prints them), image sizes are ``[height, width]``.  Cameras follow
    OpenCV (``x_cam = R X + t``); ``up`` is the world direction that appears up in the image.
    Relative paths are relative to the scene file's folder.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from reliefops import budget as _budget
from reliefops._validation import ReliefTypeError, ReliefValueError
from reliefops.app import _output as output_checks
from reliefops.app.demo import (
    demo_environment,
    demo_frame,
    demo_object,
    demo_texture,
    environment_background,
    orbit_cameras,
)
from reliefops.app.errors import SceneError
from reliefops.io import (
    load_cubemap,
    load_object,
    load_relief,
    load_relief_images,
    save_depth_png,
    save_render,
)
from reliefops.objects import render_object
from reliefops.ops.cubemap import ENV_FILTERS, environment_rotation
from reliefops.ops.depth import composite_results

# The renderer's own lists of choices, so the scene file accepts exactly what render does.
from reliefops.ops.fetch import BACKENDS
from reliefops.render import EYE_MODES as EYES
from reliefops.render import RENDER_METHODS, SHADINGS, render
from reliefops.types import Camera, DirectionalLight, PointLight, ReliefFrame

# TOML: the standard library's tomllib from Python 3.11; on 3.10 its backport tomli (declared
# in pyproject.toml's dependencies for python_version < '3.11').
if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["SceneError", "SceneSpec", "parse_scene", "load_scene", "render_scene", "Scene",
           "collect_errors", "read_toml", "parse_render_table",
           "parse_environment_table"]

FORMATS = ("png", "jpg", "exr", "depth_png")
# how each format's file name ends after the view's stem (see _write_view)
_FORMAT_ENDINGS = {"png": ".png", "jpg": ".jpg", "exr": ".exr", "depth_png": "_depth.png"}
LAYOUTS = ("auto", "hcross", "vcross", "faces", "latlong")
SHADING_OPTIONS = ("reflectivity", "fresnel", "ambient", "specular", "shininess", "shadows",
                   "env_filter", "roughness")

_TOP_KEYS = {"output", "render", "relief", "object", "camera", "light", "environment"}
_OUTPUT_KEYS = {"dir", "name", "formats", "depth_scale", "background", "alpha"}
_RENDER_KEYS = {"method", "shading", "eye", "margin", "backend", "dtype", *SHADING_OPTIONS}
_RELIEF_KEYS = {"name", "file", "color", "displacement", "normal", "mask", "normal_convention",
                "invert", "normalize", "builtin", "frame", "quad"}
_FRAME_KEYS = {"origin", "u_axis", "v_axis", "height"}
_QUAD_KEYS = {"center", "size", "height_scale", "rotation"}
_OBJECT_KEYS = {"name", "file", "builtin", "resolution"}
_CAMERA_KEYS = {"name", "size", "K", "fx", "fy", "cx", "cy", "fov_deg", "eye", "target", "up",
                "R", "t", "rvec", "tvec", "orbit"}
_ORBIT_KEYS = {"target", "radius", "elevation_deg", "views", "axis", "start_deg", "sweep_deg",
               "up"}
_LIGHT_KEYS = {"type", "direction", "position", "color", "attenuation"}
_ENV_KEYS = {"file", "layout", "face_size", "builtin", "up", "yaw_deg"}


class _Errors:
    """Collects :class:`SceneError` messages so that every problem is reported at once."""

    def __init__(self, lines: list[str] | None = None) -> None:
        self.lines: list[str] = [] if lines is None else lines

    def take(self, fn: Callable[[], Any], default: Any = None) -> Any:
        """``fn()``, or ``default`` after recording the :class:`SceneError` it raised."""
        try:
            return fn()
        except SceneError as err:
            self.lines.extend(err.errors)
            return default


# While a list is set here (:func:`collect_errors`), readers report every unknown key of their
# table, and every bad value of a key that has a default, into it and read on with the
# default, instead of raising at the first: a file's errors are reported all at once, and one
# bad key must not hide the errors after it.  Errors that leave nothing sensible to read on
# with (a missing required key, an inconsistent combination) still raise; the caller collects
# them table by table.
_COLLECTED: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar(
    "reliefops_scene_errors", default=None)


# -- small validated readers -----------------------------------------------------------------

class _Reader:
    """Reads one table of the scene with messages that say where ("file: [table]: key")."""

    doc = "docs/scene-file.md"  # named in the unknown-key message

    def __init__(self, path: Path, where: str, table: dict[str, Any], allowed: set[str]):
        self.path, self.where, self.table = path, where, table
        unknown = sorted(set(table) - allowed)
        sink = _COLLECTED.get()
        for key in unknown if sink is not None else unknown[:1]:
            try:
                self.fail(key, "is not a known key", "allowed keys: "
                          + ", ".join(sorted(allowed)) + f"; see {self.doc}")
            except SceneError as err:
                if sink is None:
                    raise
                sink.append(str(err))
        if unknown:
            self.table = {k: v for k, v in table.items() if k in allowed}

    def fail(self, key: str | None, problem: str, fix: str | None = None):
        where = f"{self.path}: {self.where}" + (f": key '{key}'" if key else "")
        raise SceneError(f"{where}: {problem}" + (f" ({fix})" if fix else ""))

    def has(self, key: str) -> bool:
        return key in self.table

    def _or_default(self, default, read: Callable[[], Any]):
        """``read()``; while collecting, a bad value with a default is recorded and the
        default read on."""
        sink = _COLLECTED.get()
        if sink is None or default is None:
            return read()
        try:
            return read()
        except SceneError as err:
            sink.extend(err.errors)
            return default

    def get(self, key: str, kind, default=None, required: bool = False):
        return self._or_default(default, lambda: self._get(key, kind, default, required))

    def _get(self, key: str, kind, default=None, required: bool = False):
        if key not in self.table:
            if required:
                self.fail(key, "is missing", f"add {key} = ...")
            return default
        value = self.table[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            words = {str: "a string", float: "a number", int: "an integer",
                     bool: "true/false", list: "a list", dict: "a table"}
            names = " or ".join(words.get(k, k.__name__) for k in kinds)
            self.fail(key, f"must be {names}, but got {value!r}")
        return value

    def number(self, key: str, default=None, required=False, positive=False, minimum=None):
        return self._or_default(default, lambda: self._number(key, default, required,
                                                              positive, minimum))

    def _number(self, key: str, default, required, positive, minimum):
        value = self.get(key, float, default, required)
        if value is None:
            return None
        if not math.isfinite(value):
            self.fail(key, f"must be finite, but got {value!r}")
        if positive and value <= 0:
            self.fail(key, f"must be > 0, but got {value!r}")
        if minimum is not None and value < minimum:
            self.fail(key, f"must be >= {minimum}, but got {value!r}")
        return value

    def integer(self, key: str, default=None, required=False, minimum=None):
        def read():
            value = self.get(key, int, default, required)
            if value is not None and minimum is not None and value < minimum:
                self.fail(key, f"must be >= {minimum}, but got {value!r}")
            return value

        return self._or_default(default, read)

    def choice(self, key: str, choices, default):
        def read():
            value = self.get(key, str, default)
            if value not in choices:
                self.fail(key, f"must be one of {', '.join(repr(c) for c in choices)}, "
                          f"but got {value!r}")
            return value

        return self._or_default(default, read)

    def vector(self, key: str, length: int = 3, default=None, required=False):
        return self._or_default(default, lambda: self._vector(key, length, default,
                                                              required))

    def _vector(self, key: str, length: int, default, required):
        value = self.get(key, list, default, required)
        if value is None:
            return None
        if len(value) != length or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in value):
            self.fail(key, f"must be a list of {length} finite numbers, but got {value!r}")
        return [float(v) for v in value]

    def matrix(self, key: str, default=None):
        return self._or_default(default, lambda: self._matrix(key, default))

    def _matrix(self, key: str, default):
        value = self.get(key, list, default)
        if value is None:
            return None
        ok = len(value) == 3 and all(isinstance(r, list) and len(r) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in r) for r in value)
        if not ok:
            self.fail(key, f"must be a 3x3 matrix as a list of 3 rows of 3 numbers, "
                      f"but got {value!r}")
        return [[float(v) for v in r] for r in value]

    def file(self, key: str, required=False, pattern=False):
        value = self.get(key, str, None, required)
        if value is None:
            return None
        try:
            resolved = Path(value).expanduser()
        except RuntimeError:  # "~name/..." of a user this machine does not know
            self.fail(key, f"file {value!r} starts with '~' but names no known user's home "
                      "folder", "write the path out, or relative to the scene file")
        if not resolved.is_absolute():
            resolved = self.path.parent / resolved
        probe = [Path(str(resolved).replace("{face}", "px"))] if pattern else [resolved]
        for p in probe:
            try:
                exists, is_file = p.exists(), p.is_file()
            except OSError as err:  # a name too long, a folder that cannot be searched
                self.fail(key, f"file {value!r} cannot be looked up ({err.strerror})")
            if exists and not is_file:
                kind = "a folder" if p.is_dir() else "not a regular file (a device or a pipe)"
                self.fail(key, f"file {value!r} exists but is {kind}",
                          "name an image file")
            if not is_file:
                self.fail(key, f"file {value!r} does not exist", "paths are relative to the "
                          f"scene file's folder {self.path.parent}")
        return resolved

    def fits(self, key: str, op: str, estimate: float, what: str) -> None:
        """Fail naming ``key`` when ``estimate`` bytes exceed the memory budget."""
        try:
            _budget.check_memory(op, estimate, what)
        except ReliefValueError as err:
            self.fail(key, f"is too large: {err}")

    def name_part(self, key: str, default: str) -> str:
        """A string that becomes part of file names: no separators, '..', NUL, control
        characters or leading dot."""
        value = self.get(key, str, default)
        reason = output_checks.bad_name_reason(value)
        if reason is not None:
            self.fail(key, f"must be a plain file name without separators, '..', NUL, "
                      f"control characters or a leading dot (it names files inside the "
                      f"output folder); it {reason}, but got {value!r}")
        return value

    def table_of(self, key: str, allowed: set[str]) -> _Reader | None:
        value = self.get(key, dict)
        if value is None:
            return None
        where = f"[{key}]" if self.where == "top level" else f"{self.where}.{key}"
        return type(self)(self.path, where, value, allowed)


# -- the validated scene (plain data, nothing loaded) ------------------------------------------

@dataclass
class ReliefSpec:
    name: str
    file: Path | None = None
    color: Path | None = None
    displacement: Path | None = None
    normal: Path | None = None
    mask: Path | None = None
    normal_convention: str = "opengl"
    invert: bool = False
    normalize: bool = False
    builtin: str | None = None
    frame: dict[str, Any] | None = None
    quad: dict[str, Any] | None = None


@dataclass
class ObjectSpec:
    name: str
    file: Path | None = None
    builtin: str | None = None
    resolution: int = 48


@dataclass
class CameraSpec:
    name: str
    size: tuple[int, int]
    K: list[list[float]]
    pose: dict[str, Any]


@dataclass
class SceneSpec:
    """A validated scene file: every key checked, every file known to exist."""

    path: Path
    reliefs: list[ReliefSpec]
    objects: list[ObjectSpec]
    cameras: list[CameraSpec]
    lights: list[dict[str, Any]]
    environment: dict[str, Any] | None
    render: dict[str, Any]
    shading_options: dict[str, Any]
    output: dict[str, Any] = field(default_factory=dict)


def _intrinsics(r: _Reader, size: tuple[int, int]) -> list[list[float]]:
    h, w = size
    given = [k for k in ("K", "fov_deg", "fx") if r.has(k)]
    if len(given) != 1:
        r.fail(None, "needs exactly one of K, fov_deg or fx (+ fy, cx, cy)" if not given else
               f"gives {' and '.join(given)}; use exactly one way to set the intrinsics",
               "e.g. fov_deg = 45 (horizontal field of view)")
    if r.has("K"):
        K = r.matrix("K")
        if K[2] != [0.0, 0.0, 1.0] or K[0][0] == 0 or K[1][1] == 0:
            r.fail("K", f"must be an intrinsic matrix [[fx,0,cx],[0,fy,cy],[0,0,1]], but got {K}")
        return K
    if r.has("fov_deg"):
        fov = r.number("fov_deg")
        if not 0 < fov < 180:
            r.fail("fov_deg", f"must be in (0, 180) degrees, but got {fov}")
        f = 0.5 * w / math.tan(math.radians(fov) / 2)
        return [[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]
    fx = r.number("fx", positive=True)
    fy = r.number("fy", default=fx, positive=True)
    cx = r.number("cx", default=(w - 1) / 2)
    cy = r.number("cy", default=(h - 1) / 2)
    return [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]


def _camera(path: Path, index: int, table: dict) -> CameraSpec:
    r = _Reader(path, f"[[camera]] #{index + 1}", table, _CAMERA_KEYS)
    name = r.name_part("name", f"camera{index + 1}")
    size_list = r.get("size", list, required=True)
    if (len(size_list) != 2 or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0
                                       for s in size_list)):
        r.fail("size", f"must be [height, width] in pixels (two positive integers), "
               f"but got {size_list!r}")
    size = (int(size_list[0]), int(size_list[1]))
    # one view, lit, in float32 (the smallest a render of this size can need)
    r.fits("size", "render", sum(_budget.render_estimate(1, size, 3, 4, lit=True)),
           f"one view of {size[0]}x{size[1]}")
    K = _intrinsics(r, size)
    ways = [w for w in ("eye", "R", "rvec", "orbit") if r.has(w)]
    if len(ways) != 1:
        r.fail(None, "needs exactly one pose: eye (+ target, up), R + t, rvec + tvec, or orbit"
               if not ways else f"gives {' and '.join(ways)}; use exactly one pose",
               "e.g. eye = [0, 0, -2] and target = [0, 0, 0]")
    way = ways[0]
    if way == "eye":
        pose = {"kind": "look_at", "eye": r.vector("eye"),
                "target": r.vector("target", default=[0.0, 0.0, 0.0]),
                "up": r.vector("up", default=[0.0, -1.0, 0.0])}
        if pose["eye"] == pose["target"]:
            r.fail("target", "must differ from eye", "move the camera or the target")
    elif way == "R":
        pose = {"kind": "extrinsics", "R": r.matrix("R"), "t": r.vector("t", required=True)}
    elif way == "rvec":
        pose = {"kind": "opencv", "rvec": r.vector("rvec"), "tvec": r.vector("tvec",
                                                                            required=True)}
    else:
        o = r.table_of("orbit", _ORBIT_KEYS)
        pose = {"kind": "orbit", "target": o.vector("target", default=[0.0, 0.0, 0.0]),
                "radius": o.number("radius", required=True, positive=True),
                "elevation_deg": o.number("elevation_deg", default=30.0),
                "views": o.integer("views", default=8, minimum=1),
                "axis": o.choice("axis", ("-z", "y"), "-z"),
                "start_deg": o.number("start_deg", default=0.0),
                "sweep_deg": o.number("sweep_deg", default=360.0)}
    for key in ("target", "up"):
        if way != "eye" and r.has(key):
            r.fail(key, f"only goes with eye (a look-at camera), not with {way}",
                   "for an orbit put target inside the orbit table")
    if way != "R" and r.has("t"):
        r.fail("t", "only goes with R")
    if way != "rvec" and r.has("tvec"):
        r.fail("tvec", "only goes with rvec")
    return CameraSpec(name, size, K, pose)


def _relief(path: Path, index: int, table: dict) -> ReliefSpec:
    r = _Reader(path, f"[[relief]] #{index + 1}", table, _RELIEF_KEYS)
    spec = ReliefSpec(name=r.get("name", str, f"relief{index + 1}"))
    sources = [k for k in ("file", "color", "builtin") if r.has(k)]
    if len(sources) != 1:
        r.fail(None, "needs exactly one source: file (a relief EXR), color + displacement "
               "(images), or builtin = \"demo\"" if not sources else
               f"gives {' and '.join(sources)}; use exactly one source")
    if r.has("file"):
        spec.file = r.file("file")
        for key in ("displacement", "normal", "mask"):
            if r.has(key):
                r.fail(key, "only goes with color (separate images), not with file")
    elif r.has("color"):
        spec.color = r.file("color")
        spec.displacement = r.file("displacement", required=True)
        spec.normal = r.file("normal")
        spec.mask = r.file("mask")
        spec.normal_convention = r.choice("normal_convention", ("opengl", "directx"), "opengl")
        spec.invert = r.get("invert", bool, False)
        spec.normalize = r.get("normalize", bool, False)
    else:
        spec.builtin = r.choice("builtin", ("demo",), "demo")
    if r.has("frame") and r.has("quad"):
        r.fail("quad", "cannot be combined with frame; give one placement")
    if r.has("frame"):
        f = r.table_of("frame", _FRAME_KEYS)
        spec.frame = {k: f.vector(k, required=True) for k in ("origin", "u_axis", "v_axis",
                                                               "height")}
    elif r.has("quad"):
        q = r.table_of("quad", _QUAD_KEYS)
        spec.quad = {"center": q.vector("center", default=[0.0, 0.0, 0.0]),
                     "size": q.vector("size", 2, default=[1.0, 1.0]),
                     "height_scale": q.number("height_scale", default=0.2, positive=True),
                     "rotation": q.matrix("rotation")}
    elif spec.color is not None:
        r.fail(None, "needs a placement: frame = {origin, u_axis, v_axis, height} or quad = "
               "{center, size, height_scale}", "separate images carry no frame")
    return spec


def _light(path: Path, index: int, table: dict) -> dict[str, Any]:
    r = _Reader(path, f"[[light]] #{index + 1}", table, _LIGHT_KEYS)
    kind = r.choice("type", ("directional", "point"), "directional")
    light = {"type": kind, "color": r.vector("color", default=[1.0, 1.0, 1.0])}
    if kind == "directional":
        light["direction"] = r.vector("direction", required=True)
        if not any(light["direction"]):
            r.fail("direction", "must be a non-zero vector (from the surface toward the light)")
        for key in ("position", "attenuation"):
            if r.has(key):
                r.fail(key, "only goes with type = \"point\"")
    else:
        light["position"] = r.vector("position", required=True)
        light["attenuation"] = r.number("attenuation", default=0.0, minimum=0.0)
        if r.has("direction"):
            r.fail("direction", "only goes with type = \"directional\"")
    return light


def _as_list(path: Path, data: dict, key: str) -> list[dict]:
    value = data.get(key, [])
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise SceneError(f"{path}: key '{key}' must be an array of tables ([[{key}]]), "
                         f"but got {value!r}")
    return value


@contextlib.contextmanager
def collect_errors() -> Iterator[list[str]]:
    """Within the block, readers append one message per unknown key, and per bad value of a
    key with a default, to the yielded list and read on, instead of raising
    :class:`SceneError` at the first (errors with nothing to read on with still raise)."""
    sink: list[str] = []
    token = _COLLECTED.set(sink)
    try:
        yield sink
    finally:
        _COLLECTED.reset(token)


def read_toml(path: Path) -> dict[str, Any]:
    """The parsed TOML of a scene (or dataset spec) file.

    Raises:
        SceneError: a missing file, a folder, unreadable bytes or invalid TOML (with line and
            column).
    """
    if not path.is_file():
        raise SceneError(f"{path}: scene file does not exist" + (
            " (it is a folder)" if path.is_dir() else ""))
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{path}: invalid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise SceneError(f"{path}: cannot read the scene file: {err}") from None


def parse_render_table(path: Path, top: _Reader, have_lights: bool,
                       ) -> tuple[dict[str, Any], dict[str, Any], _Reader]:
    """The ``[render]`` table: the render options, the shading options and its reader (for
    checks that need other tables, e.g. ``"reflect"`` needs an environment)."""
    render_r = top.table_of("render", _RENDER_KEYS) or _Reader(path, "[render]", {},
                                                                _RENDER_KEYS)
    def read_margin():
        margin = render_r.get("margin", (str, int), "auto")
        if margin != "auto" and (isinstance(margin, str) or margin < 0):
            render_r.fail("margin", f"must be \"auto\" or a non-negative integer, but got "
                          f"{margin!r}")
        if margin != "auto":
            # the pre-warp domain of the smallest texture (1 x 1) grown by the margin
            render_r.fits("margin", "render", float(2 * margin + 1) ** 2
                          * _budget.PREWARP_WORK_SCALARS * 4,
                          f"a pre-warp domain of at least {2 * margin + 1}^2 texels")
        return margin

    margin = render_r._or_default("auto", read_margin)
    render_opts = {
        "method": render_r.choice("method", RENDER_METHODS, "mesh"),
        "shading": render_r.choice("shading", SHADINGS, "color"),
        "eye": render_r.choice("eye", EYES, "per_pixel"),
        "margin": margin,
        "backend": render_r.choice("backend", BACKENDS, "torch"),
        "dtype": render_r.choice("dtype", ("float32", "float64"), "float32"),
    }
    shading_options: dict[str, Any] = {}
    for key in ("reflectivity", "ambient", "specular", "shininess"):
        if render_r.has(key):
            shading_options[key] = render_r.number(key, minimum=0.0)
    if render_r.has("fresnel"):
        shading_options["fresnel"] = render_r.number("fresnel", minimum=0.0)
    if render_r.has("shadows"):
        shading_options["shadows"] = render_r.get("shadows", bool)
    for key, read in (("env_filter", lambda: render_r.choice("env_filter", ENV_FILTERS, "mip")),
                      ("roughness", lambda: render_r.number("roughness", minimum=0.0))):
        if render_r.has(key):
            if render_opts["shading"] != "reflect":
                render_r.fail(key, 'only applies to shading = "reflect"',
                              'set shading = "reflect", or drop it')
            shading_options[key] = read()
    if shading_options.get("roughness", 0.0) > 1.0:
        render_r.fail("roughness", f"must be in [0, 1], but got {shading_options['roughness']}",
                      "0 is a mirror, 1 the roughest")
    if shading_options and render_opts["shading"] == "color":
        render_r.fail(sorted(shading_options)[0], "only applies to a lit shading",
                      "set shading = \"lambert\", \"phong\" or \"reflect\", or drop it")
    if render_opts["shading"] in ("lambert", "phong") and not have_lights:
        render_r.fail("shading", f"\"{render_opts['shading']}\" needs at least one light",
                      "add a [[light]] table with direction = [x, y, z]")

    return render_opts, shading_options, render_r


def parse_environment_table(path: Path, top: _Reader) -> dict[str, Any] | None:
    """The ``[environment]`` table, or None."""
    environment = None
    env_r = top.table_of("environment", _ENV_KEYS)
    if env_r is not None:
        sources = [k for k in ("file", "builtin") if env_r.has(k)]
        if len(sources) != 1:
            env_r.fail(None, "needs exactly one source: file (a cube map or lat-long image) "
                       "or builtin = \"sky\"")
        layout = env_r.choice("layout", LAYOUTS, "auto")
        environment = {"file": env_r.file("file", pattern=layout == "faces"
                                          or "{face}" in str(env_r.table.get("file", ""))),
                       "builtin": env_r.choice("builtin", ("sky",), "sky")
                       if env_r.has("builtin") else None,
                       "layout": layout, "face_size": env_r.integer("face_size", minimum=1),
                       "up": env_r.vector("up", default=[0.0, -1.0, 0.0]),
                       "yaw_deg": env_r.number("yaw_deg", default=0.0)}
        if not any(environment["up"]):
            env_r.fail("up", "must be a non-zero vector (the world direction of the "
                       "environment's up)", "e.g. up = [0, -1, 0]")
    return environment


def environment_placement(environment: dict[str, Any]) -> torch.Tensor:
    """The ``(3, 3)`` rotation that puts a parsed ``[environment]`` in the world: its up
    (a file's ``+y``, the top of a lat-long; the built-in sky's ``-y``) to ``up``, then
    ``yaw_deg`` about ``up``."""
    native_up = (0.0, -1.0, 0.0) if environment["builtin"] else (0.0, 1.0, 0.0)
    return environment_rotation(environment["up"], environment["yaw_deg"], native_up)


def parse_scene(path: str | os.PathLike) -> SceneSpec:
    """Read and validate a scene file; nothing is loaded or rendered.

    Raises:
        SceneError: a missing or unreadable file, invalid TOML (with line and column), an
            unknown, missing or ill-typed key, a referenced file that does not exist, or an
            inconsistent combination; one line naming the file, the key and the fix.
    """
    path = Path(path)
    data = read_toml(path)
    # Every table is read even after an error in another, and every bad key with a default
    # is reported and read on with the default: the user sees all of a file's errors at once.
    with collect_errors() as lines:
        errors = _Errors(lines)
        top = _Reader(path, "top level", data, _TOP_KEYS)

        def tables(key: str) -> list[dict]:
            return errors.take(lambda: _as_list(path, data, key), [])

        relief_tables, object_tables = tables("relief"), tables("object")
        camera_tables, light_tables = tables("camera"), tables("light")
        reliefs = [errors.take(lambda i=i, t=t: _relief(path, i, t))
                   for i, t in enumerate(relief_tables)]
        objects = [errors.take(lambda i=i, t=t: _object(path, i, t))
                   for i, t in enumerate(object_tables)]
        if not relief_tables and not object_tables and "relief" not in data and (
                "object" not in data):
            errors.take(lambda: top.fail(None, "has nothing to render",
                                         "add a [[relief]] or an [[object]] table"))
        cameras = [errors.take(lambda i=i, t=t: _camera(path, i, t))
                   for i, t in enumerate(camera_tables)]
        if not camera_tables and "camera" not in data:
            errors.take(lambda: top.fail(None, "has no camera", "add a [[camera]] table with "
                                         "size, fov_deg and a pose"))
        lights = [errors.take(lambda i=i, t=t: _light(path, i, t))
                  for i, t in enumerate(light_tables)]

        render_opts, shading_options, render_r = errors.take(
            lambda: parse_render_table(path, top, bool(light_tables)), (None, None, None))
        environment_failed = len(lines)
        environment = errors.take(lambda: parse_environment_table(path, top))
        environment_failed = len(lines) > environment_failed
        if (render_opts is not None and render_opts["shading"] == "reflect"
                and environment is None and not environment_failed):
            errors.take(lambda: render_r.fail(
                "shading", "\"reflect\" needs an environment",
                "add [environment] with file = \"sky.exr\" or builtin = \"sky\""))
        output = errors.take(lambda: _output(path, top, environment is not None
                                             or environment_failed))
    if lines:
        raise SceneError(lines)
    return SceneSpec(path, reliefs, objects, cameras, lights, environment, render_opts,
                     shading_options, output)


def _object(path: Path, index: int, table: dict) -> ObjectSpec:
    r = _Reader(path, f"[[object]] #{index + 1}", table, _OBJECT_KEYS)
    sources = [k for k in ("file", "builtin") if r.has(k)]
    if len(sources) != 1:
        r.fail(None, "needs exactly one source: file (an object EXR from "
               "reliefops.io.save_object) or builtin = \"demo\"")
    resolution = r.integer("resolution", 48, minimum=4)
    r.fits("resolution", "object_from_sdf", 6.0 * resolution**2 * _budget.OBJECT_TEXEL_BYTES,
           f"six faces of {resolution}x{resolution} texels")
    return ObjectSpec(r.get("name", str, f"object{index + 1}"), r.file("file"),
                      r.choice("builtin", ("demo",), "demo") if r.has("builtin") else None,
                      resolution)


def _output(path: Path, top: _Reader, have_environment: bool) -> dict[str, Any]:
    """The ``[output]`` table."""
    out_r = top.table_of("output", _OUTPUT_KEYS) or _Reader(path, "[output]", {}, _OUTPUT_KEYS)
    collecting = _COLLECTED.get()
    errors = _Errors(collecting if collecting is not None else [])
    formats = out_r.get("formats", list, ["png", "exr"])
    for fmt in formats:
        if fmt not in FORMATS:
            errors.take(lambda fmt=fmt: out_r.fail(
                "formats", f"must list formats among {', '.join(FORMATS)}, but got {fmt!r}"))
    if not formats:
        errors.take(lambda: out_r.fail("formats", "must name at least one format",
                                       "e.g. formats = [\"png\", \"exr\"]"))
    background = out_r.get("background", (str, list), "black")
    if isinstance(background, str) and background not in ("black", "environment"):
        errors.take(lambda: out_r.fail("background", f"must be \"black\", \"environment\" or "
                                       f"[r, g, b], but got {background!r}"))
        background = "black"
    if isinstance(background, list):
        background = out_r.vector("background", default=[0.0, 0.0, 0.0])
    if background == "environment" and not have_environment:
        errors.take(lambda: out_r.fail("background",
                                       "\"environment\" needs an [environment] table"))
    name = errors.take(lambda: out_r.name_part("name", "view"), "view")
    dir_value = out_r.get("dir", str, None)
    if dir_value is not None and ("\0" in dir_value or not dir_value):
        errors.take(lambda: out_r.fail("dir", f"must be a folder path without NUL "
                                       f"characters, but got {dir_value!r}"))
        dir_value = None
    output = {
        "dir": (path.parent / dir_value) if dir_value else path.parent / f"{path.stem}_out",
        "name": name,
        "formats": list(dict.fromkeys(f for f in formats if f in FORMATS)),
        "depth_scale": out_r.number("depth_scale", default=1000.0, positive=True),
        "background": background,
        "alpha": out_r.get("alpha", bool, False),
    }
    if output["alpha"] and "jpg" in formats and len(formats) == 1:
        errors.take(lambda: out_r.fail("alpha", "has no effect on jpg (no alpha channel)",
                                       "add \"png\""))
    if collecting is None and errors.lines:
        raise SceneError(errors.lines)
    return output


# -- loading and rendering --------------------------------------------------------------------

@dataclass
class Scene:
    """A loaded scene: tensors ready for :func:`reliefops.render`."""

    spec: SceneSpec
    reliefs: list[tuple[str, Any, Any]]   # (name, ReliefTexture, ReliefFrame)
    objects: list[tuple[str, Any]]        # (name, ReliefObject)
    cameras: list[tuple[str, Any]]        # (name, Camera batch of its views)
    lights: list[Any]
    env: Any | None


def _tensor(x, dtype, device):
    return torch.tensor(x, dtype=dtype, device=device)


def load_scene(spec: SceneSpec, device: str | torch.device = "cpu") -> Scene:
    """Load the files and build the tensors of a validated scene.

    Raises:
        ReliefIOError: a referenced file is unreadable, truncated or of the wrong kind.
        SceneError: a relief file without a frame and no frame/quad in the scene; a frame
            or camera the types reject (degenerate axes, a non-rotation R).
    """
    dtype = torch.float64 if spec.render["dtype"] == "float64" else torch.float32
    path = spec.path

    def wrap(where: str, fn):
        try:
            return fn()
        except (ReliefValueError, ReliefTypeError) as err:
            raise SceneError(f"{path}: {where}: {err}") from None

    reliefs = []
    for i, r in enumerate(spec.reliefs):
        where = f"[[relief]] #{i + 1}"
        frame = None
        if r.file is not None:
            tex, frame = load_relief(r.file, dtype=dtype, device=device)
        elif r.color is not None:
            tex = load_relief_images(r.color, r.displacement, r.normal, r.mask,
                                     normal_convention=r.normal_convention, invert=r.invert,
                                     normalize=r.normalize, dtype=dtype, device=device)
        else:
            tex, frame = demo_texture(dtype=dtype).to(device), demo_frame(dtype)
        if r.frame is not None:
            frame = wrap(where + ": frame", lambda r=r: ReliefFrame(
                *(_tensor(r.frame[k], dtype, device) for k in ("origin", "u_axis", "v_axis",
                                                              "height"))))
        elif r.quad is not None:
            q = r.quad
            frame = wrap(where + ": quad", lambda q=q: ReliefFrame.from_quad(
                _tensor(q["center"], dtype, device), q["size"], q["height_scale"],
                None if q["rotation"] is None else _tensor(q["rotation"], dtype, device)))
        if frame is None:
            raise SceneError(f"{path}: {where}: the relief file {r.file} stores no frame (fix: "
                             "add frame = {origin, u_axis, v_axis, height} or quad = {center, "
                             "size, height_scale})")
        reliefs.append((r.name, tex, frame.to(dtype=dtype, device=device)))

    objects = []
    for o in spec.objects:
        if o.file is not None:
            obj = load_object(o.file, dtype=dtype, device=device)
        else:
            obj = demo_object(o.resolution, dtype=dtype).to(device=device)
        objects.append((o.name, obj))

    cameras = []
    for i, c in enumerate(spec.cameras):
        where = f"[[camera]] #{i + 1}"
        K = _tensor(c.K, dtype, device)
        p = c.pose

        def build(p=p, K=K, c=c):
            if p["kind"] == "look_at":
                return Camera.look_at(_tensor(p["eye"], dtype, device),
                                      _tensor(p["target"], dtype, device),
                                      _tensor(p["up"], dtype, device), K, c.size)
            if p["kind"] == "extrinsics":
                return Camera(K, _tensor(p["R"], dtype, device), _tensor(p["t"], dtype, device),
                              c.size)
            if p["kind"] == "opencv":
                return Camera.from_opencv(K, p["rvec"], p["tvec"], c.size).to(device=device)
            cams = orbit_cameras(p["views"], p["radius"], p["elevation_deg"], c.size,
                                 target=p["target"], axis=p["axis"], start_deg=p["start_deg"],
                                 sweep_deg=p["sweep_deg"], dtype=dtype)
            return Camera(K.expand(p["views"], 3, 3), cams.R, cams.t, c.size).to(device=device)

        cameras.append((c.name, wrap(where, build)))

    lights = []
    for i, light in enumerate(spec.lights):
        where = f"[[light]] #{i + 1}"
        color = _tensor(light["color"], dtype, device)
        if light["type"] == "directional":
            lights.append(wrap(where, lambda light=light, color=color: DirectionalLight(
                _tensor(light["direction"], dtype, device), color)))
        else:
            lights.append(wrap(where, lambda light=light, color=color: PointLight(
                _tensor(light["position"], dtype, device), color, light["attenuation"])))

    env = None
    if spec.environment is not None:
        e = spec.environment
        rotation = environment_placement(e)
        if e["file"] is not None:
            env = load_cubemap(e["file"], layout=e["layout"], face_size=e["face_size"],
                               dtype=dtype, device=device, rotation=rotation)
        else:
            env = demo_environment(e["face_size"] or 64, dtype=dtype).to(device)
            if not torch.equal(rotation, torch.eye(3, dtype=rotation.dtype)):
                env = env.rotated(rotation.to(dtype=dtype, device=device))
    return Scene(spec, reliefs, objects, cameras, lights, env)


def _slice_camera(cams, start: int, stop: int):
    def part(x):
        return x if x.shape[0] == 1 else x[start:stop]

    return type(cams)(part(cams.K), part(cams.R), part(cams.t), cams.size)


def _slice_result(result, k: int):
    def part(x):
        return None if x is None else x[k:k + 1]

    return type(result)(part(result.color), part(result.depth), part(result.mask),
                        part(result.coords), part(result.normal), part(result.face))


def _box_corners(frame) -> torch.Tensor:
    """``(B, 8, 3)`` world corners of a relief frame's volume (base quad to ``height``)."""
    f = frame.to(dtype=torch.float64, device="cpu")
    steps = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)],
                         dtype=torch.float64)
    axes = torch.stack([f.u_axis, f.v_axis, f.height], dim=1).expand(
        max(f.origin.shape[0], f.u_axis.shape[0], f.v_axis.shape[0], f.height.shape[0]), 3, 3)
    return f.origin[:, None, :] + steps @ axes


def _object_corners(obj) -> torch.Tensor:
    """``(B, 8, 3)`` world corners of a relief object's box."""
    signs = torch.tensor([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)],
                         dtype=torch.float64)
    center = obj.center.detach().to(device="cpu", dtype=torch.float64).reshape(-1, 3)
    half = obj.half_extents.detach().to(device="cpu", dtype=torch.float64).reshape(-1, 3)
    rotation = obj.rotation.detach().to(device="cpu", dtype=torch.float64).reshape(-1, 3, 3)
    local = signs[None] * half[:, None, :]
    return center[:, None, :] + local @ rotation.transpose(-1, -2)


def _depth_range(scene: Scene, cams) -> tuple[float, float] | None:
    """The nearest and farthest camera z (in front of the cameras) any corner of what the
    scene draws can have in ``cams``: every drawn depth lies in it."""
    corners = [_box_corners(frame) for _, _, frame in scene.reliefs]
    corners += [_object_corners(obj) for _, obj in scene.objects]
    R = cams.R.detach().to(device="cpu", dtype=torch.float64)
    t = cams.t.detach().to(device="cpu", dtype=torch.float64)
    zs = []
    for points in corners:
        # (cams, points): z = R[2] . X + t[2], every corner against every camera
        pts = points.reshape(-1, 3)
        zs.append(R[:, 2, :] @ pts.T + t[:, 2:3])
    z = torch.cat(zs, dim=1)
    z = z[z > 0]
    return (float(z.min()), float(z.max())) if z.numel() else None


def _check_depth_scale(scene: Scene, where: str) -> None:
    """Refuse a ``depth_scale`` at which the scene's depths cannot fit a 16-bit PNG, before
    anything is rendered or written (from the bounds of what is drawn: the farthest point
    of a relief's volume or an object's box must fit)."""
    scale = scene.spec.output["depth_scale"]
    for cam_name, cams in scene.cameras:
        bounds = _depth_range(scene, cams)
        if bounds is None:
            continue
        _, far = bounds
        if far * scale > 65535:
            raise SceneError(f"{where}: key 'depth_scale': must be at most {65535 / far:.6g} "
                             f"so the farthest depth {far:.6g} camera {cam_name!r} can see "
                             f"fits in a 16-bit depth PNG, but got {scale!r}")


def _check_chunk_depths(result, scale: float, where: str) -> None:
    """The rendered depths of one chunk fit ``depth_scale`` (checked before the chunk's
    files are written); save_depth_png's own rules, named by the scene key."""
    z = result.depth.detach().to(device="cpu", dtype=torch.float64)
    valid = torch.isfinite(z) & (z != 0)
    if not bool(valid.any()):
        return
    lo, hi = float(z[valid].min()), float(z[valid].max())
    if hi * scale > 65535:
        raise SceneError(f"{where}: key 'depth_scale': must be at most {65535 / hi:.6g} so "
                         f"the largest depth {hi:.6g} fits in 16 bits, but got {scale!r}")
    if lo * scale < 0.5:
        raise SceneError(f"{where}: key 'depth_scale': must be at least {0.5 / lo:.6g} so the "
                         f"smallest depth {lo:.6g} does not round to 0 (0 means empty), but "
                         f"got {scale!r}")


def _check_render_budget(scene: Scene, chunk: int, lit: bool) -> None:
    """Every camera's chunk of views must fit the memory budget, for every relief and
    object at once (they are z-composited), before anything is written."""
    spec = scene.spec
    for i, (cam_name, cams) in enumerate(scene.cameras):
        views = min(chunk, cams.batch)
        layers = [(tex.size, tex.color.shape[1], tex.color.element_size())
                  for _, tex, _ in scene.reliefs]
        layers += [(obj.faces[0].size, obj.faces[0].color.shape[1],
                    obj.faces[0].color.element_size()) for _, obj in scene.objects]
        total = 0.0
        margin = spec.render["margin"]
        for (th, tw), channels, itemsize in layers:
            grow = 2 * margin if isinstance(margin, int) else 0
            outputs, working = _budget.render_estimate(
                views, cams.size, channels, itemsize, lit, (th + grow) * (tw + grow))
            total += outputs + working  # the layers' results are all held to composite
        try:
            _budget.check_memory("render", total, f"{views} view(s) of {cams.size[0]}x"
                                 f"{cams.size[1]} per chunk of camera {cam_name!r}, "
                                 f"{len(layers)} layer(s)")
        except ReliefValueError as err:
            raise SceneError(f"{spec.path}: [[camera]] #{i + 1}: key 'size': is too large: "
                             f"{err}") from None


def render_scene(scene: Scene, out_dir: str | os.PathLike | None = None,
                 progress: bool = True, chunk: int = 4, where: str | None = None
                 ) -> list[Path]:
    """Render every camera's views of every relief and object, z-composited into one image
    per view, and write the requested formats.

    Files: ``<dir>/<name>_<camera>_<view:03d>.<ext>`` with ``.png``/``.jpg`` (colour over the
    background), ``.exr`` (colour, A = mask, Z = camera depth, coords) and
    ``_depth.png`` (16-bit, ``round(z * depth_scale)``, 0 = empty).

    Everything is checked before the first file is written: the output folder (a folder or
    a new one in an existing folder), every file name (inside the folder), the memory
    budget of every camera's chunk of views and the depth scale against the depths the
    cameras can see.

    Args:
        scene: a loaded scene.
        out_dir: the output folder (default: the scene's ``[output] dir``).
        progress: show a progress bar.
        chunk: views per render call.
        where: how errors name ``out_dir`` (the CLI: ``"--out"``).

    Returns:
        The paths written, in order.

    Raises:
        SceneError: any of the checks above, naming the file and key.
    """
    spec = scene.spec
    if out_dir is None:
        out_where = f"{spec.path}: [output]: key 'dir'"
        out = output_checks.check_output_folder(spec.output["dir"], out_where)
    else:
        out_where = where or f"output folder {os.fspath(out_dir)!r}"
        out = output_checks.check_output_folder(out_dir, out_where)
    options = dict(method=spec.render["method"], shading=spec.render["shading"],
                   eye=spec.render["eye"], margin=spec.render["margin"],
                   backend=spec.render["backend"])
    if spec.render["shading"] != "color":
        options.update(env=scene.env, lights=scene.lights or None, **spec.shading_options)
    stems = {}
    for i, (cam_name, cams) in enumerate(scene.cameras):
        for k in range(cams.batch):
            name = f"{spec.output['name']}_{cam_name}_{k:03d}"
            where = f"{spec.path}: [[camera]] #{i + 1}: key 'name'"
            stems[cam_name, k] = output_checks.confined(out, name, where)
            for fmt in spec.output["formats"]:
                output_checks.confined(out, name + _FORMAT_ENDINGS[fmt], where)
    _check_render_budget(scene, chunk, spec.render["shading"] != "color")
    output_where = f"{spec.path}: [output]"
    if "depth_png" in spec.output["formats"]:
        _check_depth_scale(scene, output_where)
    output_checks.make_output_folder(out, out_where)
    total = sum(cam.batch for _, cam in scene.cameras)
    written: list[Path] = []
    with tqdm(total=total, desc="render", unit="view", disable=not progress or total < 2,
              file=sys.stderr) as bar:
        for cam_name, cams in scene.cameras:
            # Views go through render in batches (one call per chunk, no per-view loop in
            # the renderer), small enough to keep memory flat and the progress bar moving.
            for start in range(0, cams.batch, chunk):
                stop = min(start + chunk, cams.batch)
                cam = _slice_camera(cams, start, stop)
                results = [render(tex, frame, cam, **options) for _, tex, frame in scene.reliefs]
                if scene.objects:
                    results += [render_object(obj, cam, **options) for _, obj in scene.objects]
                result = results[0] if len(results) == 1 else composite_results(results)
                if "depth_png" in spec.output["formats"]:
                    _check_chunk_depths(result, spec.output["depth_scale"], output_where)
                for k in range(stop - start):
                    written += _write_view(stems[cam_name, start + k], _slice_result(result, k),
                                           spec.output, scene.env, _slice_camera(cam, k, k + 1))
                    bar.update(1)
    return written


def _write_view(stem: Path, result, output: dict, env, cam) -> list[Path]:
    written = []
    background = output["background"]
    if "png" in output["formats"] or "jpg" in output["formats"]:
        if background == "environment":
            backdrop = environment_background(env, cam).to(result.color.dtype)
        elif background == "black":
            backdrop = torch.zeros_like(result.color)
        else:
            backdrop = torch.tensor(background, dtype=result.color.dtype,
                                    device=result.color.device).view(1, -1, 1, 1)
        if backdrop.shape[1] != result.color.shape[1]:
            backdrop = backdrop[:, :1].expand_as(result.color)
        color = torch.where(result.mask, result.color, backdrop.expand_as(result.color))
        composed = type(result)(color, result.depth, result.mask, result.coords)
        if "png" in output["formats"]:
            written.append(save_render(stem.with_suffix(".png"), composed,
                                       alpha=output["alpha"]))
        if "jpg" in output["formats"]:
            written.append(save_render(stem.with_suffix(".jpg"), composed))
    if "exr" in output["formats"]:
        written.append(save_render(stem.with_suffix(".exr"), result))
    if "depth_png" in output["formats"]:
        written.append(save_depth_png(stem.with_name(stem.name + "_depth.png"),
                                      result.depth[:1], output["depth_scale"]))
    return written
