"""What a file holds, in words (``reliefops info FILE``)."""

from __future__ import annotations

import json
import os

import numpy as np

from reliefops import _validation as V
from reliefops.io._core import read_pixels, text_attribute
from reliefops.io.errors import ReliefIOError
from reliefops.io.relief import relief_channels
from reliefops.io.results import DEPTH_PNG_KIND

__all__ = ["describe"]


def _fmt(values) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in values) + ")"


def _range(array: np.ndarray) -> str:
    finite = array[np.isfinite(array)]
    if finite.size == 0:
        return "no finite values"
    return f"[{finite.min():.6g}, {finite.max():.6g}]"


# The occupied cells (row, column) of the cross layouts in reliefops.io.cubemap.
_CROSSES = {"horizontal": ((4, 3), {(0, 1), (1, 0), (1, 1), (1, 2), (1, 3), (2, 1)}),
            "vertical": ((3, 4), {(0, 1), (1, 0), (1, 1), (1, 2), (2, 1), (3, 1)})}


def _cross(pixels: np.ndarray) -> str | None:
    """``"horizontal"`` / ``"vertical"`` when the image is a cube-map cross: square cells and
    nothing but zeros in the cells the cross leaves empty; otherwise None.  The aspect ratio
    alone is not enough: a 4:3 render or depth image is no cube map."""
    h, w = pixels.shape[:2]
    for name, ((cols, rows), filled) in _CROSSES.items():
        if w * rows != h * cols or w % cols:
            continue
        size = w // cols
        if all(not np.any(pixels[r * size:(r + 1) * size, c * size:(c + 1) * size])
               for r in range(rows) for c in range(cols) if (r, c) not in filled):
            return name
    return None


def _depth_scale(spec) -> float | None:
    try:
        scale = float(spec.getattribute("reliefops:depth_scale"))
    except (TypeError, ValueError):  # missing, a string, an array, undecodable bytes
        return None
    return scale if np.isfinite(scale) and scale > 0 else None


def _face_index(spec) -> str:
    face = spec.getattribute("reliefops:face")
    return str(face) if isinstance(face, int) else "(unknown)"


def describe(path: str | os.PathLike) -> str:
    """A multi-line description of an image file: format, size, channels, what reliefops
    sees in it (relief texture, render, cube map, object face or plain image), the stored
    frame, and value ranges.

    Raises:
        ReliefIOError: missing, unreadable or truncated files.
    """
    path = V.check_path("describe", "path", path)
    pixels, spec = read_pixels(path)
    names = list(spec.channelnames)
    index = {n: i for i, n in enumerate(names)}
    kind_attr = text_attribute(spec, "reliefops:kind")
    h, w = pixels.shape[:2]
    scale = _depth_scale(spec)
    lines = [f"file:     {os.fspath(path)}",
             f"pixels:   {w} x {h}, {len(names)} channel(s) of {spec.format}",
             f"channels: {', '.join(names)}"]
    if kind_attr == "relief_object":
        kind = ("relief object: six faces + box in a multi-part EXR; this is face "
                f"{_face_index(spec)} (reliefops.io.load_object)")
    elif "displacement" in index:
        try:
            relief_channels(path, names)
            kind = "relief texture (reliefops.io.load_relief)"
        except ReliefIOError as err:
            # describe what is there, but never call a file loadable that load_relief refuses
            kind = f"relief texture channels, but not loadable: {err.problem}"
    elif "A" in index and "Z" in index:
        kind = "render (colour, alpha = mask, Z = camera depth; reliefops.io.load_render)"
    elif kind_attr == DEPTH_PNG_KIND and scale is not None and len(names) == 1:
        kind = (f"depth image: 16-bit camera z x {scale:.6g}, 0 = empty "
                f"(reliefops.io.load_depth_png(path, scale={scale:.6g}))")
    elif kind_attr:
        kind = str(kind_attr)
    elif (cross := _cross(pixels)) is not None:
        kind = f"image; loads as a cube map in a {cross} cross (reliefops.io.load_cubemap)"
    elif w == 2 * h:
        kind = "image; loads as a lat-long environment (reliefops.io.load_cubemap)"
    else:
        kind = "image (reliefops.io.read_image)"
    lines.append(f"kind:     {kind}")
    frame_text = text_attribute(spec, "reliefops:frame")
    if frame_text:
        try:
            frame = json.loads(frame_text)
            for name in ("origin", "u_axis", "v_axis", "height"):
                lines.append(f"frame.{name + ':':8s}{_fmt(frame[name])}")
            lines.append(f"physical: {np.linalg.norm(frame['u_axis']):.6g} x "
                         f"{np.linalg.norm(frame['v_axis']):.6g} world units, relief height "
                         f"{np.linalg.norm(frame['height']):.6g}")
        except (ValueError, KeyError, TypeError):
            lines.append("frame:    (malformed reliefops:frame attribute)")
    for attr in spec.extra_attribs:
        if attr.name.startswith("reliefops:") and attr.name[10:] not in (
                "kind", "frame", "origin", "u_axis", "v_axis", "height", "physical_width",
                "physical_height", "height_scale", "depth_scale"):
            lines.append(f"{attr.name[10:] + ':':10s}{attr.value}")
    if "mask" in index:
        lines.append(f"mask:     {100 * (pixels[..., index['mask']] > 0.5).mean():.1f} % of "
                     "texels present")
    if "A" in index and "Z" in index:
        seen = pixels[..., index["A"]] > 0.5
        lines.append(f"coverage: {100 * seen.mean():.1f} % of pixels show relief")
        lines.append(f"depth Z:  {_range(pixels[..., index['Z']][seen])} (camera z; +inf "
                     "where empty)")
    if kind.startswith("depth image"):
        # read_pixels gives a 16-bit file in 0..1; back to the stored integers, then to
        # scene units (metres for a scene in metres).
        stored = np.rint(pixels[..., 0].astype(np.float64) * 65535)
        seen = stored > 0
        lines.append(f"coverage: {100 * seen.mean():.1f} % of pixels have depth")
        lines.append(f"depth:    {_range(stored[seen] / scale)} scene units (camera z; "
                     "metres for a scene in metres)")
        return "\n".join(lines)
    for name in names:
        if name not in ("mask", "A", "Z"):
            lines.append(f"  {name:14s} {_range(pixels[..., index[name]])}")
    return "\n".join(lines)
