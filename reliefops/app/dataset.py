"""Batched dataset rendering: ``reliefops dataset SPEC.toml --out DIR``.

A dataset spec is a scene file (``docs/scene-file.md``: ``[render]``, ``[[light]]``,
``[environment]``, ``[[relief]]`` textures and ``[[camera]]`` views) plus a ``[dataset]``
table: more textures (relief files, globs, a seeded procedural generator), seeded random
views per texture (``[[dataset.views]]``), randomised lights, the outputs and the shard size.
The full reference is ``docs/dataset.md``; a minimal spec::

    [dataset]
    seed = 0
    outputs = ["png", "exr", "npz"]
    textures = { procedural = { count = 4, size = 64 } }

    [[dataset.views]]
    name = "rand"
    count = 16
    size = [64, 64]
    distance = [1.8, 2.6]
    elevation_deg = [30, 80]

Every view has a stable id (``<texture>_<camera>_<index:04d>``) and a fixed place in the
plan, and every random draw comes from a generator seeded by ``(seed, texture, views table)``,
so the same spec gives bit-identical files whatever the worker count, the batch
composition is fixed by ``--batch`` alone, and a rerun skips the views already in
``DIR/manifest.jsonl``.

Convention:
    Cameras follow OpenCV (``x_cam = R X + t``, +z forward, +y down, pixel centres at
    integers); the manifest stores ``K``, ``R``, ``t`` exactly as rendered (rounded to the
    render dtype).  ``transforms.json`` converts to nerfstudio / instant-ngp: camera-to-world
    with the camera's y and z axes flipped (OpenGL: x right, y up, z back) and the principal
    point shifted by half a pixel (their pixel centres sit at ``i + 0.5``).
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import hashlib
import json
import math
import multiprocessing
import os
import re
import signal
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from reliefops import budget as _budget
from reliefops._validation import fail
from reliefops.app.demo import demo_frame, orbit_cameras
from reliefops.app.scene import (
    _CAMERA_KEYS,
    CameraSpec,
    ReliefSpec,
    SceneError,
    SceneSpec,
    _as_list,
    _camera,
    _Errors,
    _light,
    _Reader,
    _relief,
    collect_errors,
    load_scene,
    parse_environment_table,
    parse_render_table,
    read_toml,
)
from reliefops.io import save_depth_png, save_render, write_npz
from reliefops.io._core import atomic_path, set_io_threads, sweep_stale_temporaries
from reliefops.ops.cubemap import environment_rotation
from reliefops.ops.shading import texel_normals
from reliefops.render import render
from reliefops.types import Camera, DirectionalLight, ReliefTexture, RenderResult

__all__ = ["DatasetError", "DatasetSpec", "View", "parse_dataset", "plan_views",
           "run_dataset", "procedural_texture", "transforms_json", "MANIFEST", "TRANSFORMS"]

MANIFEST = "manifest.jsonl"
TRANSFORMS = "transforms.json"
STATE = "dataset.json"
OUTPUTS = ("png", "exr", "depth_png", "npz")
VIEW_KINDS = ("random", "orbit")
# Written into every EXR header: OpenImageIO stamps the wall clock otherwise, and two runs of
# the same spec must give the same bytes.
FIXED_DATETIME = "2000:01:01 00:00:00"
STATE_VERSION = 1
_OP = "reliefops dataset"

_TOP_KEYS = {"render", "relief", "camera", "light", "environment", "dataset"}
_DATASET_KEYS = {"seed", "shard_size", "outputs", "depth_scale", "background", "alpha",
                 "pattern", "textures", "views", "lights", "environment", "samples"}
_TEXTURE_KEYS = {"files", "glob", "procedural"}
_PROCEDURAL_KEYS = {"count", "seed", "size"}
_VIEW_KEYS = {"name", "kind", "count", "size", "fov_deg", "distance", "elevation_deg",
              "azimuth_deg", "roll_deg", "jitter", "axis", "start_deg", "sweep_deg"}
_RANDOM_ONLY = ("azimuth_deg", "roll_deg", "jitter")
_ORBIT_ONLY = ("axis", "start_deg", "sweep_deg")
_LIGHTS_KEYS = {"count", "elevation_deg", "azimuth_deg", "intensity", "color"}
_ENVIRONMENT_KEYS = {"yaw_deg"}
SAMPLES = (1, 4, 16)
# Names become file names: one plain path component, nothing that could climb out of DIR.
# procedural_texture's float64 working arrays per texel (coordinates, noise octaves,
# colour, displacement, gradients)
PROCEDURAL_TEXEL_BYTES = 256
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class DatasetError(SceneError):
    """A dataset spec is malformed; ``errors`` holds every problem, one line each (the
    message is those lines joined by newlines)."""

    def __init__(self, errors: list[str]):
        super().__init__(list(errors))


# -- the validated spec (plain data, nothing loaded) -------------------------------------------

@dataclass(frozen=True)
class TextureSource:
    """Where one texture comes from: a scene ``[[relief]]`` spec, or the procedural
    generator with its seed."""

    name: str
    relief: ReliefSpec | None = None
    seed: int = 0
    size: int = 64


@dataclass(frozen=True)
class ViewSampler:
    """One ``[[dataset.views]]`` table: ``count`` views per texture.  ``ranges`` maps each
    drawn quantity to its ``(low, high)`` (equal for a fixed value)."""

    name: str
    kind: str
    count: int
    size: tuple[int, int]
    ranges: dict[str, tuple[float, float]]
    axis: str = "-z"
    start_deg: float = 0.0
    sweep_deg: float = 360.0


@dataclass(frozen=True)
class LightSampler:
    """``[dataset.lights]``: ``count`` directional lights per view, directions drawn above
    the relief (elevation from its base plane, azimuth about its normal)."""

    count: int
    elevation_deg: tuple[float, float]
    azimuth_deg: tuple[float, float]
    intensity: tuple[float, float]
    color: tuple[float, float, float]


@dataclass(frozen=True)
class EnvironmentSampler:
    """``[dataset.environment]``: each view turns the ``[environment]`` about its ``up`` by
    a yaw drawn from ``yaw_deg``."""

    yaw_deg: tuple[float, float]


@dataclass
class DatasetSpec:
    """A validated dataset spec: every key checked, every referenced file known to exist."""

    path: Path
    scene: SceneSpec                   # render options, fixed lights, environment, cameras
    textures: list[TextureSource]
    samplers: list[ViewSampler]
    lights: LightSampler | None
    seed: int = 0
    shard_size: int = 256
    outputs: list[str] = field(default_factory=lambda: ["png", "exr"])
    depth_scale: float = 1000.0
    background: Any = "black"
    alpha: bool = False
    pattern: str = "shard_{shard:05d}/{view}"
    fingerprint: str = ""
    samples: int = 1                   # sub-pixel samples per pixel (render(samples=))
    environment: EnvironmentSampler | None = None


class _DatasetReader(_Reader):
    """A reader of the ``[dataset]`` tables (its messages point at docs/dataset.md)."""

    doc = "docs/dataset.md"


def _range(r: _Reader, errors: _Errors, key: str, default, lo: float | None = None,
           hi: float | None = None, positive: bool = False) -> tuple[float, float] | None:
    """A number or a ``[low, high]`` pair, within ``[lo, hi]``."""
    def read():
        value = r.table.get(key, default)
        if value is None:
            return None
        pair = value if isinstance(value, list) else [value, value]
        if len(pair) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                     and math.isfinite(v) for v in pair):
            r.fail(key, f"must be a number or a [low, high] pair of finite numbers, but got "
                   f"{value!r}")
        low, high = float(pair[0]), float(pair[1])
        if low > high:
            r.fail(key, f"must have low <= high, but got {value!r}", f"e.g. [{high}, {low}]")
        if (lo is not None and low < lo) or (hi is not None and high > hi):
            r.fail(key, f"must lie within [{lo}, {hi}], but got {value!r}")
        if positive and low <= 0:
            r.fail(key, f"must be > 0, but got {value!r}")
        return low, high

    return errors.take(read)


def _name(r: _Reader, errors: _Errors, key: str, value: str) -> None:
    if not _NAME.match(value):
        errors.take(lambda: r.fail(key, f"must be a plain file name (letters, digits, '.', "
                                   f"'_', '-'; no '/' or '..': it names files inside DIR), "
                                   f"but got {value!r}"))


def _views_table(path: Path, index: int, table: Any, errors: _Errors) -> ViewSampler | None:
    where = f"[[dataset.views]] #{index + 1}"
    if not isinstance(table, dict):
        errors.lines.append(f"{path}: {where}: must be a table, but got {table!r}")
        return None
    r = _DatasetReader(path, where, table, _VIEW_KEYS)
    name = errors.take(lambda: r.get("name", str, f"views{index + 1}"), f"views{index + 1}")
    _name(r, errors, "name", name)
    kind = errors.take(lambda: r.choice("kind", VIEW_KINDS, "random"), "random")
    size = errors.take(lambda: _size(r), (32, 32))
    count = errors.take(lambda: r.integer("count", default=8, minimum=1), 1)
    fov = _range(r, errors, "fov_deg", 45.0, lo=1e-3, hi=179.0)
    distance = _range(r, errors, "distance", 2.5, positive=True)
    ranges: dict[str, tuple[float, float]] = {"fov_deg": fov or (45.0, 45.0),
                                              "distance": distance or (2.5, 2.5)}
    if kind == "random":
        ranges["elevation_deg"] = _range(r, errors, "elevation_deg", [15.0, 75.0], -90.0,
                                         90.0) or (15.0, 75.0)
        ranges["azimuth_deg"] = _range(r, errors, "azimuth_deg", [0.0, 360.0]) or (0.0, 360.0)
        ranges["roll_deg"] = _range(r, errors, "roll_deg", 0.0, -180.0, 180.0) or (0.0, 0.0)
        ranges["jitter"] = _range(r, errors, "jitter", 0.0, 0.0) or (0.0, 0.0)
        for key in _ORBIT_ONLY:
            if r.has(key):
                errors.take(lambda key=key: r.fail(key, "only goes with kind = \"orbit\""))
        return ViewSampler(name, kind, count, size, ranges)
    for key in ("fov_deg", "distance", "elevation_deg"):
        value = ranges.get(key) or _range(r, errors, key, 30.0, -90.0, 90.0)
        if value is not None and value[0] != value[1]:
            errors.take(lambda key=key: r.fail(key, "must be one number for kind = \"orbit\"",
                                               "ranges are for kind = \"random\""))
        ranges[key] = value or (30.0, 30.0)
    for key in _RANDOM_ONLY:
        if r.has(key):
            errors.take(lambda key=key: r.fail(key, "only goes with kind = \"random\""))
    axis = errors.take(lambda: r.choice("axis", ("-z", "y"), "-z"), "-z")
    start = errors.take(lambda: r.number("start_deg", default=0.0), 0.0)
    sweep = errors.take(lambda: r.number("sweep_deg", default=360.0), 360.0)
    return ViewSampler(name, kind, count, size, ranges, axis, start, sweep)


def _size(r: _Reader) -> tuple[int, int]:
    value = r.get("size", list, [32, 32])
    if len(value) != 2 or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0
                                  for s in value):
        r.fail("size", f"must be [height, width] in pixels (two positive integers), but got "
               f"{value!r}")
    size = int(value[0]), int(value[1])
    # one lit float32 view: a request past the budget is refused before anything is written
    r.fits("size", "render", sum(_budget.render_estimate(1, size, 3, 4, lit=True)),
           f"one view of {size[0]}x{size[1]}")
    return size


def _textures(path: Path, ds: _Reader, errors: _Errors) -> list[TextureSource]:
    t = errors.take(lambda: ds.table_of("textures", _TEXTURE_KEYS))
    if t is None:
        return []
    sources: list[TextureSource] = []
    files = errors.take(lambda: t.get("files", list, []), [])
    globs = errors.take(lambda: t.get("glob", (str, list), []), [])
    globs = [globs] if isinstance(globs, str) else globs
    paths: list[Path] = []
    for value in files:
        def one(value=value):
            if not isinstance(value, str):
                t.fail("files", f"must list file names (strings), but got {value!r}")
            try:
                p = Path(value).expanduser()
                p = p if p.is_absolute() else path.parent / p
                exists = p.is_file()
            except (RuntimeError, OSError) as err:  # "~nouser", a name too long
                t.fail("files", f"file {value!r} cannot be looked up ({err})")
            if not exists:
                t.fail("files", f"file {value!r} does not exist", "paths are relative to the "
                       f"spec file's folder {path.parent}")
            return p
        found = errors.take(one)
        if found is not None:
            paths.append(found)
    for pattern in globs:
        def matches(pattern=pattern):
            if not isinstance(pattern, str):
                t.fail("glob", f"must be a pattern (a string) or a list of them, but got "
                       f"{pattern!r}")
            try:
                base = Path(pattern).expanduser()
                if base.is_absolute():
                    hits = sorted(Path(base.anchor).glob(str(base.relative_to(base.anchor))))
                else:
                    hits = sorted(path.parent.glob(pattern))
                hits = [h for h in hits if h.is_file()]
            except (RuntimeError, OSError, ValueError) as err:  # "", "~nouser", too long
                t.fail("glob", f"pattern {pattern!r} cannot be searched ({err})")
            if not hits:
                t.fail("glob", f"pattern {pattern!r} matches no file", "patterns are relative "
                       f"to the spec file's folder {path.parent}")
            return hits
        paths += errors.take(matches, [])
    for p in paths:
        if not _NAME.match(p.stem):
            errors.lines.append(f"{path}: [dataset.textures]: file {str(p)!r}: its name "
                                f"{p.stem!r} cannot name files (letters, digits, '.', '_', "
                                f"'-' only; rename the file)")
        sources.append(TextureSource(p.stem, ReliefSpec(p.stem, file=p)))
    proc = errors.take(lambda: t.table_of("procedural", _PROCEDURAL_KEYS))
    if proc is not None:
        count = errors.take(lambda: proc.integer("count", default=4, minimum=1), 0)
        seed = errors.take(lambda: proc.integer("seed", default=0, minimum=0), 0)
        size = errors.take(lambda: proc.integer("size", default=64, minimum=4), 64)
        errors.take(lambda: proc.fits("size", "procedural_texture",
                                      float(size) ** 2 * PROCEDURAL_TEXEL_BYTES,
                                      f"a {size}x{size} texture"))
        sources += [TextureSource(f"procedural_{k:04d}", seed=seed + k, size=size)
                    for k in range(count or 0)]
    return sources


def _lights(path: Path, ds: _Reader, errors: _Errors) -> LightSampler | None:
    lr = errors.take(lambda: ds.table_of("lights", _LIGHTS_KEYS))
    if lr is None:
        return None
    count = errors.take(lambda: lr.integer("count", default=1, minimum=1), 1)
    return LightSampler(
        count,
        _range(lr, errors, "elevation_deg", [30.0, 80.0], 0.0, 90.0) or (30.0, 80.0),
        _range(lr, errors, "azimuth_deg", [0.0, 360.0]) or (0.0, 360.0),
        _range(lr, errors, "intensity", [0.7, 1.2], 0.0) or (1.0, 1.0),
        tuple(errors.take(lambda: lr.vector("color", default=[1.0, 1.0, 1.0]),
                          [1.0, 1.0, 1.0])))


def _environment_sampler(ds: _Reader, errors: _Errors, have_environment: bool,
                         ) -> EnvironmentSampler | None:
    er = errors.take(lambda: ds.table_of("environment", _ENVIRONMENT_KEYS))
    if er is None:
        return None
    if not have_environment:
        errors.take(lambda: er.fail(None, "turns the environment, but the spec has no "
                                    "[environment] table", "add [environment] with "
                                    "builtin = \"sky\" or a file"))
    return EnvironmentSampler(_range(er, errors, "yaw_deg", [0.0, 360.0]) or (0.0, 360.0))


def _check_pattern(ds: _Reader, errors: _Errors, pattern: str) -> None:
    def check():
        try:
            sample = pattern.format(shard=0, view="v", texture="t", camera="c", index=0)
        except (KeyError, IndexError, ValueError) as err:
            ds.fail("pattern", f"must be a format string with {{shard}}, {{view}}, "
                    f"{{texture}}, {{camera}}, {{index}} only, but got {pattern!r} ({err})")
        parts = Path(sample).parts
        if "{view" not in pattern:
            ds.fail("pattern", f"must contain {{view}} (one file per view), but got "
                    f"{pattern!r}")
        if Path(sample).is_absolute() or ".." in parts or not parts or "\\" in sample:
            ds.fail("pattern", f"must be a relative path inside DIR (no leading '/', no "
                    f"'..'), but got {pattern!r}")
    errors.take(check)


def parse_dataset(path: str | os.PathLike) -> DatasetSpec:
    """Read and validate a dataset spec; nothing is loaded or rendered.

    Raises:
        DatasetError: every problem at once (``.errors``, one line each naming the file, the
            table, the key and the fix): unknown, missing or ill-typed keys, files that do
            not exist, names or a file pattern that would leave the output folder.
    """
    path = Path(path)
    data = read_toml(path)
    errors = _Errors()
    with collect_errors() as unknown:
        top = _Reader(path, "top level", data, _TOP_KEYS)
        for key in ("object", "output"):
            if key in data:
                errors.lines.append(f"{path}: top level: key '{key}': is not used by a "
                                    f"dataset spec (" + ("datasets render relief textures "
                                    "only" if key == "object" else "set outputs, "
                                    "depth_scale, background and alpha in [dataset]")
                                    + "; see docs/dataset.md)")
        reliefs = [errors.take(lambda i=i, t=t: _relief(path, i, t))
                   for i, t in enumerate(errors.take(lambda: _as_list(path, data, "relief"),
                                                     []))]
        cameras: list[CameraSpec] = [
            errors.take(lambda i=i, t=t: _camera(path, i, t))
            for i, t in enumerate(errors.take(lambda: _as_list(path, data, "camera"), []))]
        lights = [errors.take(lambda i=i, t=t: _light(path, i, t))
                  for i, t in enumerate(errors.take(lambda: _as_list(path, data, "light"),
                                                    []))]
        environment = errors.take(lambda: parse_environment_table(path, top))

        # The [dataset] tables' messages point at docs/dataset.md, the scene tables' at
        # docs/scene-file.md.
        dataset_top = _DatasetReader(path, "top level", {"dataset": data.get("dataset")},
                                     {"dataset"})
        ds = errors.take(lambda: dataset_top.table_of("dataset", _DATASET_KEYS)
                         if "dataset" in data else None)
        if ds is None and "dataset" not in data:
            errors.lines.append(f"{path}: top level: has no [dataset] table (add one with "
                                f"textures and [[dataset.views]]; see docs/dataset.md)")
        ds = ds or _DatasetReader(path, "[dataset]", {}, _DATASET_KEYS)
        textures = _textures(path, ds, errors)
        view_tables = errors.take(lambda: ds.get("views", list, []), [])
        samplers = [_views_table(path, i, t, errors) for i, t in enumerate(view_tables)]
        light_sampler = _lights(path, ds, errors)
        environment_sampler = _environment_sampler(ds, errors, environment is not None)
        render_opts = errors.take(lambda: parse_render_table(
            path, top, bool(lights) or light_sampler is not None), ({}, {}, None))
        render, shading_options, render_r = render_opts
        if render.get("shading") == "reflect" and environment is None and render_r:
            errors.take(lambda: render_r.fail("shading", "\"reflect\" needs an environment",
                                              "add [environment] with builtin = \"sky\""))
        if light_sampler is not None and render_r is not None and render["shading"] == "color":
            errors.lines.append(f"{path}: [dataset.lights]: lights only apply to a lit "
                                f"shading (set [render] shading = \"lambert\" or \"phong\", "
                                f"or drop [dataset.lights])")

        seed = errors.take(lambda: ds.integer("seed", default=0, minimum=0), 0)
        shard_size = errors.take(lambda: ds.integer("shard_size", default=256, minimum=1), 256)
        outputs = errors.take(lambda: ds.get("outputs", list, ["png", "exr"]), ["png", "exr"])
        for fmt in outputs:
            if fmt not in OUTPUTS:
                errors.take(lambda fmt=fmt: ds.fail("outputs", f"must list outputs among "
                                                    f"{', '.join(OUTPUTS)}, but got {fmt!r}"))
        if not outputs:
            errors.take(lambda: ds.fail("outputs", "must name at least one output",
                                        "e.g. outputs = [\"png\", \"exr\"]"))
        depth_scale = errors.take(lambda: ds.number("depth_scale", default=1000.0,
                                                    positive=True), 1000.0)
        background = errors.take(lambda: ds.get("background", (str, list), "black"), "black")
        if isinstance(background, str) and background != "black":
            errors.take(lambda: ds.fail("background", f"must be \"black\" or [r, g, b], but "
                                        f"got {background!r}"))
        elif isinstance(background, list):
            background = errors.take(lambda: ds.vector("background"), "black")
        alpha = errors.take(lambda: ds.get("alpha", bool, False), False)
        pattern = errors.take(lambda: ds.get("pattern", str, "shard_{shard:05d}/{view}"),
                              "shard_{shard:05d}/{view}")
        samples = errors.take(lambda: ds.integer("samples", default=1), 1)
        if samples not in SAMPLES:
            errors.take(lambda: ds.fail("samples", f"must be one of 1, 4, 16 (sub-pixel "
                                        f"samples per pixel), but got {samples!r}"))
        _check_pattern(ds, errors, pattern)
    errors.lines[:0] = unknown  # unknown keys first, in the order of the tables

    reliefs = [r for r in reliefs if r is not None]
    cameras = [c for c in cameras if c is not None]
    for i, r in enumerate(reliefs):
        _name(_Reader(path, f"[[relief]] #{i + 1}", {}, set()), errors, "name", r.name)
    for i, c in enumerate(cameras):
        _name(_Reader(path, f"[[camera]] #{i + 1}", {}, _CAMERA_KEYS), errors, "name", c.name)
    textures = [TextureSource(r.name, r) for r in reliefs] + textures
    samplers = [s for s in samplers if s is not None]
    if not textures:
        errors.lines.append(f"{path}: [dataset]: has no textures (add [dataset.textures] "
                            f"with files, glob or procedural = {{ count = 4 }}, or a "
                            f"[[relief]] table)")
    if not samplers and not cameras:
        errors.lines.append(f"{path}: [dataset]: has no views (add a [[dataset.views]] "
                            f"table with count, size, distance and elevation_deg, or a "
                            f"[[camera]] table)")
    for what, names in (("texture", [t.name for t in textures]),
                        ("camera", [c.name for c in cameras] + [s.name for s in samplers])):
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            errors.lines.append(f"{path}: {what} names must be unique (they name the files), "
                                f"but {', '.join(map(repr, duplicates))} repeat (set name = "
                                f"... in the tables, or rename the files)")
    if errors.lines:
        raise DatasetError(errors.lines)
    lights = [li for li in lights if li is not None]
    scene = SceneSpec(path, [], [], cameras, lights, environment, render, shading_options, {})
    fingerprint = hashlib.sha256(path.read_bytes()).hexdigest()
    return DatasetSpec(path, scene, textures, samplers, light_sampler, seed, shard_size,
                       list(dict.fromkeys(outputs)), depth_scale, background, alpha, pattern,
                       fingerprint, samples=samples, environment=environment_sampler)


# -- textures --------------------------------------------------------------------------------

def procedural_texture(seed: int, size: int = 64, dtype: torch.dtype = torch.float64,
                       ) -> ReliefTexture:
    """A seeded procedural relief: 3 to 8 domes and ridges of random place, radius and
    height over a gently waved base, coloured by height with a random palette.

    The same ``seed`` and ``size`` give the same texture, bit for bit (NumPy's PCG64 in
    float64, converted once to ``dtype``).

    Returns:
        :class:`ReliefTexture` with colour ``(1, 3, size, size)`` and displacement
        ``(1, 1, size, size)`` in ``[0, 1]`` (normals from its gradient).
    """
    rng = np.random.default_rng([seed, 0x5E1F])
    coords = (np.arange(size) + 0.5) / size
    y, x = np.meshgrid(coords, coords, indexing="ij")
    phase = rng.uniform(0, 2 * np.pi, 2)
    height = 0.08 * (1 + np.sin(2 * np.pi * 2 * x + phase[0]) * np.sin(2 * np.pi * 2 * y
                                                                      + phase[1]))
    for _ in range(int(rng.integers(3, 9))):
        cx, cy = rng.uniform(0.15, 0.85, 2)
        radius, peak = rng.uniform(0.08, 0.25), rng.uniform(0.3, 0.95)
        r2 = ((x - cx) ** 2 + (y - cy) ** 2) / radius**2
        height = np.maximum(height, peak * np.sqrt(np.clip(1 - r2, 0, None)))
    height = np.clip(height, 0, 1)
    low, high = rng.uniform(0.15, 0.9, (2, 3, 1, 1))
    checker = ((np.floor(x * 8) + np.floor(y * 8)) % 2)[None]
    color = low + (high - low) * height[None] + 0.08 * checker
    return ReliefTexture(torch.from_numpy(np.clip(color, 0, 1)[None]).to(dtype),
                         torch.from_numpy(height[None, None]).to(dtype))


def _dtype(spec: DatasetSpec) -> torch.dtype:
    return torch.float64 if spec.scene.render.get("dtype") == "float64" else torch.float32


def load_texture(spec: DatasetSpec, index: int, device: str | torch.device = "cpu"):
    """The ``index``-th texture of the spec and its frame: ``(ReliefTexture, ReliefFrame)``.

    Raises:
        SceneError: a relief file without a frame; ReliefIOError: an unreadable file.
    """
    source = spec.textures[index]
    dtype = _dtype(spec)
    if source.relief is None:
        return (procedural_texture(source.seed, source.size, dtype).to(device),
                demo_frame(dtype).to(device=device))
    one = SceneSpec(spec.path, [source.relief], [], [], [], None, spec.scene.render, {}, {})
    _, tex, frame = load_scene(one, device=device).reliefs[0]
    return tex, frame


# -- the plan: every view, its camera, its lights and its files --------------------------------

@dataclass(frozen=True)
class View:
    """One view of the plan.  ``K``, ``R``, ``t`` are nested lists of floats (OpenCV), already
    rounded to the render dtype; ``lights`` is a list of ``(direction, color)`` pairs."""

    index: int
    id: str
    texture: int
    camera: str
    group: int          # views of one group share texture and image size: a batch
    size: tuple[int, int]
    K: list
    R: list
    t: list
    frame: dict
    stem: str           # the files' path relative to DIR, without extension
    lights: list | None = None
    environment_yaw_deg: float | None = None  # [dataset.environment]'s turn of this view


def _frame_basis(frame) -> tuple[np.ndarray, ...]:
    """The frame's centre, unit normal (toward its front) and tangents, float64."""
    o, u, v, f = (getattr(frame, k)[0].detach().cpu().double().numpy()
                  for k in ("origin", "u_axis", "v_axis", "height"))
    n = f / np.linalg.norm(f)
    e1 = u - (u @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return o + 0.5 * u + 0.5 * v, n, e1, e2, v / np.linalg.norm(v)


def _directions(n, e1, e2, elevation, azimuth) -> np.ndarray:
    el, az = np.radians(elevation)[:, None], np.radians(azimuth)[:, None]
    return np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * n


def _draw(rng: np.random.Generator, bounds: tuple[float, float], count: int) -> np.ndarray:
    return rng.uniform(bounds[0], bounds[1], count)


def _random_cameras(sampler: ViewSampler, frame, rng: np.random.Generator) -> Camera:
    centre, n, e1, e2, v_hat = _frame_basis(frame)
    count, (h, w), g = sampler.count, sampler.size, sampler.ranges
    # Elevation uniform over the sphere band's area (sin(el) uniform), not over the angle,
    # so a [0, 90] band is the uniform hemisphere.
    s_lo, s_hi = (math.sin(math.radians(a)) for a in g["elevation_deg"])
    elevation = np.degrees(np.arcsin(rng.uniform(s_lo, s_hi, count)))
    azimuth = _draw(rng, g["azimuth_deg"], count)
    distance = _draw(rng, g["distance"], count)
    fov = _draw(rng, g["fov_deg"], count)
    roll = np.radians(_draw(rng, g["roll_deg"], count))
    jitter = rng.uniform(-1, 1, (count, 3)) * g["jitter"][1]
    target = centre + jitter
    eye = target + distance[:, None] * _directions(n, e1, e2, elevation, azimuth)
    # The texture's top row appears up; looking along v itself, its u axis does.
    forward = (target - eye) / np.linalg.norm(target - eye, axis=1, keepdims=True)
    up = np.where(np.abs(forward @ v_hat)[:, None] > 1 - 1e-6, -e1, -v_hat)
    f = 0.5 * w / np.tan(np.radians(fov) / 2)
    K = np.zeros((count, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, (w - 1) / 2, \
        (h - 1) / 2, 1.0
    cam = Camera.look_at(torch.from_numpy(eye), torch.from_numpy(target), torch.from_numpy(up),
                         torch.from_numpy(K), (h, w))
    # Roll turns the image about the viewing axis: R' = Rz(roll) R, t' = Rz(roll) t.
    c, s = torch.from_numpy(np.cos(roll)), torch.from_numpy(np.sin(roll))
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rz = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1),
                      torch.stack([zero, zero, one], -1)], -2)
    return Camera(cam.K, rz @ cam.R, (rz @ cam.t[..., None])[..., 0], (h, w))


def _orbit(sampler: ViewSampler, frame) -> Camera:
    centre = _frame_basis(frame)[0]
    g = sampler.ranges
    return orbit_cameras(sampler.count, g["distance"][0], g["elevation_deg"][0], sampler.size,
                         fov_deg=g["fov_deg"][0], target=tuple(centre), axis=sampler.axis,
                         start_deg=sampler.start_deg, sweep_deg=sampler.sweep_deg,
                         dtype=torch.float64)


def _lights_for(sampler: LightSampler, frame, rng: np.random.Generator, count: int) -> list:
    _, n, e1, e2, _ = _frame_basis(frame)
    per_view = []
    s_lo, s_hi = (math.sin(math.radians(a)) for a in sampler.elevation_deg)
    elevation = np.degrees(np.arcsin(rng.uniform(s_lo, s_hi, (count, sampler.count))))
    azimuth = rng.uniform(*sampler.azimuth_deg, (count, sampler.count))
    intensity = rng.uniform(*sampler.intensity, (count, sampler.count))
    for i in range(count):
        dirs = _directions(n, e1, e2, elevation[i], azimuth[i])
        per_view.append([(d.tolist(), (intensity[i, k] * np.asarray(sampler.color)).tolist())
                         for k, d in enumerate(dirs)])
    return per_view


def _rounded(x: torch.Tensor, dtype: torch.dtype) -> list:
    # What the renderer sees: the float64 plan rounded once to the render dtype, written back
    # as float64 so the manifest holds the exact camera that was rendered.
    return x.to(dtype).double().tolist()


def plan_views(spec: DatasetSpec, frames: list | None = None) -> list[View]:
    """Every view of the dataset in its fixed order: texture by texture, then the
    ``[[camera]]`` tables, then the ``[[dataset.views]]`` tables, each view's index.

    Args:
        spec: the parsed spec.
        frames: the textures' frames (:class:`ReliefFrame`, batch 1), if already loaded;
            otherwise each texture is loaded once to read its frame.

    Returns:
        The views; ``view.index`` is the position in this list.
    """
    dtype = _dtype(spec)
    fixed = load_scene(SceneSpec(spec.path, [], [], spec.scene.cameras, [], None,
                                 spec.scene.render, {}, {})).cameras if spec.scene.cameras \
        else []
    views: list[View] = []
    group = 0
    for k, source in enumerate(spec.textures):
        frame = frames[k] if frames is not None else load_texture(spec, k)[1]
        frame_dict = {key: _rounded(getattr(frame, key)[0], dtype)
                      for key in ("origin", "u_axis", "v_axis", "height")}
        sets = [(name, cam.to(torch.float64), None) for name, cam in fixed]
        for j, sampler in enumerate(spec.samplers):
            rng = np.random.default_rng([spec.seed, k, j])
            cam = _orbit(sampler, frame) if sampler.kind == "orbit" else _random_cameras(
                sampler, frame, rng)
            sets.append((sampler.name, cam, j))
        for s, (cam_name, cam, _) in enumerate(sets):
            n = cam.batch
            lights = None
            if spec.lights is not None:
                # Its own stream per (texture, camera set): adding lights changes no camera.
                lights = _lights_for(spec.lights, frame, np.random.default_rng(
                    [spec.seed, k, s, 1]), n)
            yaws = None
            if spec.environment is not None:
                # Its own stream too: turning the environment changes no camera or light.
                low, high = spec.environment.yaw_deg
                yaws = np.random.default_rng([spec.seed, k, s, 2]).uniform(low, high, n)
            K, R, t = (x.expand(n, *x.shape[1:]) for x in (cam.K, cam.R, cam.t))
            for i in range(n):
                index = len(views)
                vid = f"{source.name}_{cam_name}_{i:04d}"
                stem = spec.pattern.format(shard=index // spec.shard_size, view=vid,
                                           texture=source.name, camera=cam_name, index=index)
                views.append(View(index, vid, k, cam_name, group, tuple(cam.size),
                                  _rounded(K[i], dtype), _rounded(R[i], dtype),
                                  _rounded(t[i], dtype), frame_dict, stem,
                                  None if lights is None else lights[i],
                                  None if yaws is None else float(yaws[i])))
            group += 1
    return views


def batches(views: list[View], size: int) -> list[list[View]]:
    """Consecutive views of one group, ``size`` at a time: fixed by the plan and ``size``
    alone, so every run renders the same batches (batched float results must not depend on
    which views happened to be left)."""
    out: list[list[View]] = []
    for view in views:
        if out and out[-1][0].group == view.group and len(out[-1]) < size:
            out[-1].append(view)
        else:
            out.append([view])
    return out


def _files(spec: DatasetSpec, view: View) -> dict[str, str]:
    names = {"png": view.stem + ".png", "exr": view.stem + ".exr",
             "depth_png": view.stem + "_depth.png", "npz": view.stem + ".npz"}
    return {kind: names[kind] for kind in spec.outputs}


def record(spec: DatasetSpec, view: View) -> dict[str, Any]:
    """The manifest line of a view (a JSON object)."""
    line = {"view": view.id, "index": view.index, "texture": spec.textures[view.texture].name,
            "camera": view.camera, "K": view.K, "R": view.R, "t": view.t,
            "size": list(view.size), "frame": view.frame, "files": _files(spec, view)}
    if view.lights is not None:
        line["lights"] = [{"direction": d, "color": c} for d, c in view.lights]
    if view.environment_yaw_deg is not None:
        line["environment"] = {"up": spec.scene.environment["up"],
                               "yaw_deg": view.environment_yaw_deg}
    return line


# -- rendering and writing one batch --------------------------------------------------------

def _view_normals(tex: ReliefTexture, frame, result: RenderResult) -> torch.Tensor:
    """World normals at each pixel for shadings that do not compute them: the texel normals
    fetched at the coords the pixel sees (bilinear, renormalised), 0 where empty."""
    normals = texel_normals(tex, frame)
    h_t, w_t = normals.shape[-2:]
    coords = torch.nan_to_num(result.coords, nan=0.0)
    # Texel (u, v) lies at grid (2u / W - 1, 2v / H - 1) with align_corners=False.
    grid = torch.stack([2 * coords[:, 0] / w_t - 1, 2 * coords[:, 1] / h_t - 1], dim=-1)
    fetched = F.grid_sample(normals.to(grid.dtype).expand(grid.shape[0], -1, -1, -1), grid,
                            mode="bilinear", padding_mode="border", align_corners=False)
    fetched = fetched / fetched.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return torch.where(result.mask, fetched, torch.zeros_like(fetched))


def _camera_attributes(view: View, spec: DatasetSpec) -> dict[str, object]:
    return {"DateTime": FIXED_DATETIME, "reliefops:view": view.id,
            "reliefops:texture": spec.textures[view.texture].name,
            "reliefops:K": [v for row in view.K for v in row],
            "reliefops:R": [v for row in view.R for v in row],
            "reliefops:t": view.t,
            "reliefops:convention": "opencv x_cam = R X + t, pixel centres at integers"}


def _write_view(spec: DatasetSpec, out: Path, view: View, result: RenderResult) -> None:
    files = _files(spec, view)
    (out / view.stem).parent.mkdir(parents=True, exist_ok=True)
    if "png" in files:
        if spec.background == "black":
            backdrop = torch.zeros_like(result.color)
        else:
            backdrop = torch.tensor(spec.background, dtype=result.color.dtype).view(
                1, -1, 1, 1)[:, :result.color.shape[1]].expand_as(result.color)
        # "Over" the backdrop: the colour is premultiplied by the alpha (a coverage for
        # antialiased views, else the mask), so the backdrop shows through the rest.
        color = result.color + (1 - result.alpha) * backdrop
        if spec.alpha and result.coverage is not None:
            color = result.color  # saved unassociated: the backdrop must not mix in
        save_render(out / files["png"], RenderResult(color, result.depth, result.mask,
                                                     result.coords,
                                                     coverage=result.coverage),
                    alpha=spec.alpha)
    if "exr" in files:
        save_render(out / files["exr"], result, attributes=_camera_attributes(view, spec))
    if "depth_png" in files:
        save_depth_png(out / files["depth_png"], result.depth, spec.depth_scale)
    if "npz" in files:
        arrays = {name: getattr(result, name)[0].detach().cpu().numpy()
                  for name in ("color", "depth", "mask", "coords", "normal")}
        if result.coverage is not None:
            arrays["alpha"] = result.coverage[0].detach().cpu().numpy()
        arrays.update(K=np.asarray(view.K), R=np.asarray(view.R), t=np.asarray(view.t))
        write_npz(out / files["npz"], arrays)


class _Renderer:
    """Renders and writes batches of one spec (in the main process or in a worker); keeps the
    last texture loaded, since a batch never mixes textures and batches come in order."""

    def __init__(self, spec: DatasetSpec, out: Path, device: str | torch.device = "cpu"):
        self.spec, self.out, self.device = spec, out, torch.device(device)
        scene = load_scene(SceneSpec(spec.path, [], [], [], spec.scene.lights,
                                     spec.scene.environment, spec.scene.render,
                                     spec.scene.shading_options, {}), device=self.device)
        self.lights, self.env = scene.lights, scene.env
        self.dtype = _dtype(spec)
        self._texture: tuple[int, Any] | None = None

    def texture(self, index: int):
        if self._texture is None or self._texture[0] != index:
            self._texture = (index, load_texture(self.spec, index, self.device))
        return self._texture[1]

    def __call__(self, task: tuple[list[View], set[str]]) -> list[dict[str, Any]]:
        views, skip = task
        spec, dtype, device = self.spec, self.dtype, self.device
        tex, frame = self.texture(views[0].texture)

        def stack(key):
            return torch.tensor([getattr(v, key) for v in views], dtype=dtype, device=device)

        cam = Camera(stack("K"), stack("R"), stack("t"), views[0].size)
        options = dict(method=spec.scene.render["method"], shading=spec.scene.render["shading"],
                       eye=spec.scene.render["eye"], margin=spec.scene.render["margin"],
                       backend=spec.scene.render["backend"])
        if options["shading"] != "color":
            lights = list(self.lights)
            if views[0].lights is not None:
                for k in range(len(views[0].lights)):
                    lights.append(DirectionalLight(
                        torch.tensor([v.lights[k][0] for v in views], dtype=dtype,
                                     device=device),
                        torch.tensor([v.lights[k][1] for v in views], dtype=dtype,
                                     device=device)))
            env = self.env
            if env is not None and views[0].environment_yaw_deg is not None:
                up = spec.scene.environment["up"]
                env = env.rotated(torch.stack([
                    environment_rotation(up, v.environment_yaw_deg, native_up=up)
                    for v in views]).to(dtype=env.faces.dtype, device=device))
            options.update(env=env, lights=lights or None, **spec.scene.shading_options)
        result = render(tex, frame, cam, samples=spec.samples, **options)
        normal = result.normal if result.normal is not None else _view_normals(tex, frame,
                                                                               result)
        written = []
        for b, view in enumerate(views):
            if view.id in skip:
                continue
            one = RenderResult(*(x[b:b + 1].cpu() for x in (result.color, result.depth,
                                                            result.mask, result.coords,
                                                            normal)),
                               coverage=None if result.coverage is None
                               else result.coverage[b:b + 1].cpu())
            _write_view(spec, self.out, view, one)
            written.append(record(spec, view))
        _return_freed_memory()
        return written


def _return_freed_memory() -> None:
    # Each batch allocates and frees many buffers of many sizes (the render, its slices,
    # the files' pixels); glibc keeps the freed pages in fragmented heaps, so a long run's
    # resident memory crept up with the view count (+35 MiB over 800 views of 128^2).
    # Handing them back after every batch keeps it flat; it costs well under a millisecond.
    with contextlib.suppress(OSError, AttributeError):
        _LIBC.malloc_trim(0)


try:  # glibc only; elsewhere nothing to do
    _LIBC = ctypes.CDLL("libc.so.6")
except OSError:
    _LIBC = None


_WORKER: _Renderer | None = None


def _die_with_parent() -> None:
    # A worker must not outlive a main process killed with SIGKILL: it would go on writing
    # into DIR while a rerun cleans up.  Linux: PR_SET_PDEATHSIG (1) delivers SIGKILL.
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)


def _share_the_cores(processes: int) -> None:
    """OpenImageIO's threads (EXR compression) split between the processes writing at once:
    with its default of every core per process, two workers on two cores run four threads,
    and the second worker gained 1.45x instead of 2x (benchmarks/dataset.py)."""
    set_io_threads(max(1, (os.cpu_count() or 1) // max(1, processes)))


def _init_worker(spec: DatasetSpec, out: Path, device: str, processes: int = 1) -> None:
    global _WORKER
    _die_with_parent()
    # One thread per process: parallelism is across processes, and every process computes
    # with the same thread count, so results do not depend on --workers (the file encoding's
    # threads change nothing in the files).
    torch.set_num_threads(1)
    _share_the_cores(processes)
    _WORKER = _Renderer(spec, out, device)


def _work(task: tuple[list[View], set[str]]) -> list[dict[str, Any]]:
    assert _WORKER is not None
    return _WORKER(task)


def _render_shard(spec: DatasetSpec, out: Path, device: str,
                  tasks: list[tuple[list[View], set[str]]]) -> list[dict[str, Any]]:
    """One Ray task: the batches of one shard, rendered and written like a local worker's."""
    torch.set_num_threads(1)
    _share_the_cores(os.cpu_count() or 1)  # Ray runs a task per core at once
    renderer = _Renderer(spec, out, device)
    return [line for task in tasks for line in renderer(task)]


def _run_ray(address: str, spec: DatasetSpec, out: Path, device: str,
             tasks: list[tuple[list[View], set[str]]], finished: Callable) -> None:
    """Render the tasks as Ray tasks, one per shard (the shard of a batch's first view);
    ``finished`` gets each shard's manifest lines as it completes."""
    try:
        import ray  # optional dependency: pip install "reliefops[ray]"
    except ImportError:
        fail(_OP, "--ray", "used with the optional dependency ray installed",
             "no module named 'ray'", "pip install \"reliefops[ray]\" or pip install ray")
    started = not ray.is_initialized()
    if started:
        # A bare --ray starts a local Ray; an address joins a cluster, whose workers must see
        # DIR at the same path (a shared filesystem): they write the files themselves.
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    try:
        shards: dict[int, list] = {}
        for task in tasks:
            shards.setdefault(task[0][0].index // spec.shard_size, []).append(task)
        remote = ray.remote(num_cpus=1, max_retries=2)(_render_shard)
        spec_ref = ray.put(spec)
        pending = [remote.remote(spec_ref, out, device, shard) for _, shard in
                   sorted(shards.items())]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                finished(ray.get(ref))
    finally:
        if started:
            ray.shutdown()


# -- the run: resume, workers, manifest, transforms -------------------------------------------

def _write_text(path: Path, text: str) -> None:
    tmp = atomic_path(path)  # carries the pid: a killed run's leftover is swept later
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _json_line(line: dict[str, Any]) -> str:
    return json.dumps(line, separators=(",", ":")) + "\n"


def read_manifest(out: Path) -> list[dict[str, Any]]:
    """The complete lines of ``out/manifest.jsonl`` (a torn last line, from a killed run, is
    dropped)."""
    path = out / MANIFEST
    if not path.is_file():
        return []
    lines = []
    for text in path.read_text(encoding="utf-8").splitlines(keepends=True):
        if not text.endswith("\n"):
            break
        with contextlib.suppress(json.JSONDecodeError):
            value = json.loads(text)
            if isinstance(value, dict) and "view" in value:
                lines.append(value)
    return lines


def _clean_temporaries(out: Path, folders: Iterable[Path]) -> int:
    """Delete the temporary files a killed run left (``.name.<pid>-<id>.tmp.ext``) whose
    writer is gone (a concurrent run's live temporaries stay)."""
    return sum(len(sweep_stale_temporaries(folder, force=True))
               for folder in {out, *folders} if folder.is_dir())


def transforms_json(lines: list[dict[str, Any]]) -> dict[str, Any]:
    """nerfstudio / instant-ngp ``transforms.json`` from manifest lines.

    Each frame's ``transform_matrix`` is camera-to-world in their OpenGL camera convention
    (x right, y up, z back): ``[[R^T, -R^T t], [0, 0, 0, 1]] @ diag(1, -1, -1, 1)``, i.e. the
    OpenCV camera's y and z axes flipped.  ``cx, cy`` are OpenCV's plus 0.5: nerfstudio and
    instant-ngp put pixel centres at ``i + 0.5``, OpenCV at ``i``.  Per-frame intrinsics are
    always written; the shared ones also at the top level when every frame has the same.
    """
    frames = []
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    for line in lines:
        R, t, K = (np.asarray(line[k], dtype=np.float64) for k in ("R", "t", "K"))
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
        files = line["files"]
        image = files.get("png") or files.get("exr") or next(iter(files.values()))
        frame = {"file_path": image, "transform_matrix": (c2w @ flip).tolist(),
                 "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5,
                 "w": line["size"][1], "h": line["size"][0], "view": line["view"],
                 "texture": line["texture"]}
        if "depth_png" in files:
            frame["depth_file_path"] = files["depth_png"]
        frames.append(frame)
    doc: dict[str, Any] = {"camera_model": "OPENCV"}
    shared = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    if frames and all(all(f[k] == frames[0][k] for k in shared) for f in frames):
        doc.update({k: frames[0][k] for k in shared})
    doc.update(k1=0.0, k2=0.0, p1=0.0, p2=0.0)
    doc["frames"] = frames
    return doc


@dataclass
class RunSummary:
    """What a run did: views in the plan, skipped (already done), rendered now."""

    total: int
    skipped: int
    rendered: int
    out: Path


def _check_state(out: Path, spec: DatasetSpec, overwrite: bool, views: list[View]) -> None:
    state_path = out / STATE
    state = {"version": STATE_VERSION, "spec": str(spec.path.name),
             "spec_sha256": spec.fingerprint, "views": len(views)}
    if state_path.is_file() and not overwrite:
        try:
            old = json.loads(state_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            old = {}
        if old.get("spec_sha256") != spec.fingerprint or old.get("version") != STATE_VERSION:
            fail(_OP, "--out", f"a new folder or one of this spec's dataset (resuming into "
                 f"another spec's would mix two datasets; {out} holds one of "
                 f"{old.get('spec', 'unknown')}, sha256 {str(old.get('spec_sha256'))[:12]})",
                 f"the spec {spec.path} (sha256 {spec.fingerprint[:12]})",
                 "pass --overwrite to start over, or choose another --out")
    elif not state_path.is_file() and not overwrite and (out / MANIFEST).is_file():
        fail(_OP, "--out", f"a new folder or one of this spec's dataset ({out} has a "
             f"{MANIFEST} but no {STATE}, so it is not known to come from this spec)",
             f"the spec {spec.path}", "pass --overwrite to start over")
    _write_text(state_path, json.dumps(state, indent=1) + "\n")


def _remove_previous(out: Path, views: list[View], spec: DatasetSpec) -> None:
    """``--overwrite``: delete what a dataset run writes (the files the old manifest lists,
    the files of this plan, the manifest, transforms and state), never anything else."""
    paths = {out / MANIFEST, out / TRANSFORMS, out / STATE}
    for line in read_manifest(out):
        for rel in line.get("files", {}).values():
            target = (out / rel).resolve()
            if out.resolve() in target.parents:
                paths.add(target)
    for view in views:
        paths.update(out / rel for rel in _files(spec, view).values())
    for path in paths:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def run_dataset(spec: DatasetSpec | str | os.PathLike, out: str | os.PathLike,
                workers: int | None = None, batch: int = 8, overwrite: bool = False,
                progress: bool = True, device: str | torch.device = "cpu",
                ray_address: str | None = None) -> RunSummary:
    """Render every view of a dataset spec into ``out`` (resumable).

    Args:
        spec: a parsed spec or the path of a spec file.
        out: the output folder (created).
        workers: rendering processes (default: the CPU count); 1 renders in this process.
        batch: views per ``render`` call (a batch never mixes textures or image sizes).
        overwrite: delete a previous run's files in ``out`` and start over; otherwise views
            already in ``out/manifest.jsonl`` (with all their files) are skipped.
        progress: show a tqdm bar (views, views/s, ETA) on stderr.
        device: torch device to render on.
        ray_address: render the shards as Ray tasks instead of local workers: ``"local"``
            starts a Ray on this machine, anything else is passed to ``ray.init(address=...)``
            (the cluster's workers must see ``out`` at the same path). The files are the
            same as a local run's.

    Returns:
        :class:`RunSummary`.

    Raises:
        DatasetError: a bad spec (every error at once).
        ReliefValueError: ``out`` holds another spec's dataset, bad ``workers`` / ``batch``,
            ``ray_address`` without the ray package.
    """
    if not isinstance(spec, DatasetSpec):
        spec = parse_dataset(spec)
    if workers is not None and workers < 1:
        fail(_OP, "--workers", "a positive number of processes", workers,
             "leave it out for one per CPU")
    if batch < 1:
        fail(_OP, "--batch", "a positive number of views per render call", batch)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    views = plan_views(spec)
    folders = {(out / v.stem).parent for v in views}
    if overwrite:
        _remove_previous(out, views, spec)
    _check_state(out, spec, overwrite, views)
    _clean_temporaries(out, folders)
    by_id = {v.id: v for v in views}
    done: dict[str, dict[str, Any]] = {}
    for line in read_manifest(out):
        view = by_id.get(line.get("view"))
        if view is not None and line == record(spec, view) and all(
                (out / rel).is_file() for rel in line["files"].values()):
            done[view.id] = line
    # Start from the complete lines only (a torn line, stale lines), in plan order.
    _write_text(out / MANIFEST, "".join(_json_line(done[v.id]) for v in views if v.id in done))
    tasks = [(group, {v.id for v in group if v.id in done}) for group in batches(views, batch)]
    tasks = [task for task in tasks if len(task[1]) < len(task[0])]
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
    workers = min(workers or os.cpu_count() or 1, max(len(tasks), 1))
    rendered = 0
    with open(out / MANIFEST, "a", encoding="utf-8") as manifest, tqdm(
            total=len(views), initial=len(done), unit="view", desc="dataset", file=sys.stderr,
            disable=not progress, dynamic_ncols=True) as bar:
        def finished(lines: list[dict[str, Any]]) -> None:
            nonlocal rendered
            # One write per line after all of the view's files are in place.
            for line in lines:
                manifest.write(_json_line(line))
                done[line["view"]] = line
            manifest.flush()
            rendered += len(lines)
            bar.update(len(lines))

        if ray_address is not None and tasks:
            _run_ray(ray_address, spec, out, str(device), tasks, finished)
        elif workers == 1 or not tasks:
            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # as in the workers: results must not depend on --workers
            try:
                renderer = _Renderer(spec, out, device) if tasks else None
                for task in tasks:
                    finished(renderer(task))
            finally:
                torch.set_num_threads(threads)
        else:
            context = multiprocessing.get_context("spawn")  # no fork of a threaded torch
            with context.Pool(workers, initializer=_init_worker,
                              initargs=(spec, out, str(device), workers)) as pool:
                # A bounded window of batches in flight (Pool.imap would queue every task at
                # once): memory stays flat however many views the plan has.
                window: collections.deque = collections.deque()
                for task in tasks:
                    window.append(pool.apply_async(_work, (task,)))
                    if len(window) >= 4 * workers:
                        finished(window.popleft().get())
                while window:
                    finished(window.popleft().get())
    # The final order is the plan's, whatever order the batches finished in.
    lines = [done[v.id] for v in views]
    _write_text(out / MANIFEST, "".join(_json_line(line) for line in lines))
    _write_text(out / TRANSFORMS, json.dumps(transforms_json(lines), indent=1) + "\n")
    # Again at the end: a killed run's worker still alive at the start (it dies with its
    # parent, a moment later) kept its temporary then; it is gone now.
    _clean_temporaries(out, folders)
    return RunSummary(len(views), len(views) - rendered, rendered, out)
