"""Relief objects (six faces plus the box) on disk: one multi-part OpenEXR file.

Convention (the object EXR):
    One scanline OpenEXR file with six parts (OpenImageIO subimages), one per face in the
    order +X, -X, +Y, -Y, +Z, -Z, float32, ZIP compression (lossless). Each part has the
    channels of a relief EXR (:mod:`reliefops.io.relief`): colour (``R, G, B`` ...),
    ``displacement`` (inward depth, fraction of the box's extent), ``mask`` (1 = texel
    exists) and optionally ``N.x, N.y, N.z`` and the mesh's lateral vertex offsets
    ``offset.u, offset.v`` (``ReliefTexture.offset``). Header attributes of every part:

    =========================  ==========================================================
    ``name``                   the face, ``"+X"`` ... ``"-Z"`` (the EXR part name)
    ``reliefops:kind``         ``"relief_object"``
    ``reliefops:version``      1
    ``reliefops:face``         face index 0..5
    ``reliefops:box``          JSON ``{"center", "half_extents", "rotation"}`` (exact
                               float64 numbers; rotation row-major 3x3)
    ``reliefops:frame`` ...    the face's own :class:`ReliefFrame` (as in a relief EXR), so
                               every part also reads as a framed relief texture
    =========================  ==========================================================

    float64 objects are stored as float32 textures and an exact float64 box.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import torch

from reliefops import _validation as V
from reliefops.io._core import (
    _oiio_error,
    atomic_path,
    check_readable,
    check_writable,
    quiet_native,
    replace_when_done,
    text_attribute,
)
from reliefops.io.errors import ReliefIOError
from reliefops.io.relief import (
    NORMAL_CHANNELS,
    OFFSET_CHANNELS,
    _find_color,
    color_channel_names,
    frame_attributes,
    json_numbers,
)
from reliefops.objects import FACE_NAMES, ReliefObject, face_frames
from reliefops.types import ReliefTexture

__all__ = ["save_object", "load_object"]

_KIND = "relief_object"


def _set(spec: oiio.ImageSpec, name: str, value) -> None:
    if isinstance(value, (tuple, list)):
        spec.attribute(name, oiio.TypeDesc("vector"), tuple(float(v) for v in value))
    else:
        spec.attribute(name, value)


def _face_pixels(tex: ReliefTexture) -> tuple[np.ndarray, list[str]]:
    def plane(t: torch.Tensor) -> np.ndarray:
        return t[0].detach().cpu().permute(1, 2, 0).numpy().astype(np.float32)

    planes = [plane(tex.color), plane(tex.displacement)]
    names = color_channel_names(tex.color.shape[1]) + ["displacement"]
    if tex.normal is not None:
        planes.append(plane(tex.normal))
        names += list(NORMAL_CHANNELS)
    mask = tex.mask if tex.mask is not None else torch.ones_like(tex.displacement,
                                                                 dtype=torch.bool)
    planes.append(plane(mask.float()))
    names.append("mask")
    if tex.offset is not None:
        planes.append(plane(tex.offset))
        names += list(OFFSET_CHANNELS)
    return np.ascontiguousarray(np.concatenate(planes, axis=-1)), names


def save_object(path: str | os.PathLike, obj: ReliefObject) -> Path:
    """Save a :class:`ReliefObject` (batch 1) as one six-part EXR, atomically.

    Args:
        path: destination ``.exr``.
        obj: the object; its box and faces must have batch 1.

    Returns:
        The path written.

    Raises:
        ReliefValueError: batch > 1 or a path that is not ``.exr``.
        ReliefIOError: the folder is missing or the write failed.

    Example:
        >>> import tempfile
        >>> faces = [ReliefTexture(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> p = save_object(os.path.join(tempfile.mkdtemp(), "obj.exr"), obj)
        >>> bool((load_object(p).faces[2].color == obj.faces[2].color).all())
        True
    """
    op = "save_object"
    if not isinstance(obj, ReliefObject):
        V.fail(op, "obj", "a ReliefObject", type(obj).__name__, kind=V.ReliefTypeError)
    if obj.batch != 1:
        V.fail(op, "obj", "a batch of 1 (one file holds one object)", f"batch {obj.batch}",
               "save each object in its own file")
    path = V.check_path(op, "path", path)
    if path.suffix.lower() != ".exr":
        V.fail(op, "path", "an .exr file (multi-part OpenEXR holds the six faces)",
               repr(os.fspath(path)))
    check_writable(path)
    box = {"center": obj.center[0].double().tolist(),
           "half_extents": obj.half_extents[0].double().tolist(),
           "rotation": obj.rotation[0].double().reshape(-1).tolist()}
    frames = face_frames(obj)
    specs, images = [], []
    for k, tex in enumerate(obj.faces):
        pixels, names = _face_pixels(tex)
        h, w, c = pixels.shape
        spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
        spec.channelnames = tuple(names)
        spec.attribute("compression", "zip")
        spec.attribute("name", FACE_NAMES[k])
        spec.attribute("reliefops:kind", _KIND)
        spec.attribute("reliefops:version", 1)
        spec.attribute("reliefops:face", k)
        spec.attribute("reliefops:box", json.dumps(box))
        for name, value in frame_attributes(frames[k]).items():
            _set(spec, name, value)
        specs.append(spec)
        images.append(pixels)
    tmp = atomic_path(path)
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        oiio.geterror()
        raise ReliefIOError(path, "no OpenEXR writer in this OpenImageIO build")
    with replace_when_done(path, tmp, out):
        if not out.supports("multiimage"):
            raise ReliefIOError(path, "this OpenImageIO's EXR writer has no multi-part support")
        if not out.open(str(tmp), specs):
            raise ReliefIOError(path, f"cannot open for writing ({_oiio_error(out)})")
        for k, (spec, pixels) in enumerate(zip(specs, images, strict=True)):
            if k > 0 and not out.open(str(tmp), spec, "AppendSubimage"):
                raise ReliefIOError(path, f"cannot append face {FACE_NAMES[k]} "
                                    f"({_oiio_error(out)})")
            if not out.write_image(pixels):
                raise ReliefIOError(path, f"write of face {FACE_NAMES[k]} failed "
                                    f"({_oiio_error(out)})")
        if not out.close():
            raise ReliefIOError(path, f"write failed ({_oiio_error(out)})")
    return path


def load_object(path: str | os.PathLike, dtype: torch.dtype = torch.float32,
                device: torch.device | str | None = None) -> ReliefObject:
    """Load an object EXR written by :func:`save_object`.

    Returns:
        A batch-1 :class:`ReliefObject` of ``dtype`` on ``device``.

    Raises:
        ReliefIOError: missing, unreadable or truncated file, not a relief-object file,
            fewer than six parts, a malformed box, or faces a ReliefObject cannot hold.
    """
    path = check_readable(V.check_path("load_object", "path", path))
    with quiet_native(path):
        faces, box_text = _read_faces(path, dtype, device)
    try:
        box = json.loads(box_text)
        if not isinstance(box, dict):
            raise ValueError(f"expected a JSON object, got {type(box).__name__}")
        center = torch.tensor(json_numbers(box["center"], 3), dtype=torch.float64)
        half = torch.tensor(json_numbers(box["half_extents"], 3), dtype=torch.float64)
        rotation = torch.tensor(json_numbers(box["rotation"], 9),
                                dtype=torch.float64).reshape(3, 3)
    except (TypeError, ValueError, KeyError, RuntimeError) as err:
        raise ReliefIOError(path, f"has a malformed 'reliefops:box' attribute ({err})",
                            "re-save it with reliefops.io.objects.save_object") from None
    try:
        return ReliefObject(center.to(dtype=dtype, device=device),
                            half.to(dtype=dtype, device=device),
                            rotation.to(dtype=dtype, device=device), faces)
    except (V.ReliefValueError, V.ReliefTypeError) as err:
        raise ReliefIOError(path, f"does not hold a valid object: {err}") from None


def _read_faces(path: Path, dtype, device) -> tuple[list[ReliefTexture], str | None]:
    """The six faces of an object EXR and its ``reliefops:box`` text."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ReliefIOError(path, f"not a readable image ({_oiio_error()})")
    faces, box_text = [], None
    try:
        for k in range(6):
            if not inp.seek_subimage(k, 0):
                raise ReliefIOError(path, f"has {k} part(s), not six faces "
                                    "(+X, -X, +Y, -Y, +Z, -Z)",
                                    "write it with reliefops.io.objects.save_object")
            spec = inp.spec()
            if text_attribute(spec, "reliefops:kind") != _KIND:
                raise ReliefIOError(path, "is not a relief-object file (no "
                                    f"reliefops:kind = {_KIND!r} in part {k})",
                                    "for a single relief texture use reliefops.io.load_relief")
            box_text = box_text or text_attribute(spec, "reliefops:box")
            pixels = inp.read_image(k, 0, 0, spec.nchannels, "float")
            if pixels is None:
                raise ReliefIOError(path, f"truncated or corrupted face {FACE_NAMES[k]} "
                                    f"({_oiio_error(inp)})")
            pixels = np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)
            names = list(spec.channelnames)
            index = {n: i for i, n in enumerate(names)}
            color_names = _find_color(path, names)
            if color_names is None or "displacement" not in index or "mask" not in index:
                raise ReliefIOError(path, f"face {FACE_NAMES[k]} lacks colour, "
                                    f"'displacement' or 'mask' (channels: {', '.join(names)})")

            def plane(channel_names, pixels=pixels, index=index):
                array = pixels[..., [index[n] for n in channel_names]]
                t = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
                return t.to(dtype=dtype, device=device)

            has_normal = all(n in index for n in NORMAL_CHANNELS)
            has_offset = all(n in index for n in OFFSET_CHANNELS)
            try:
                faces.append(ReliefTexture(plane(color_names), plane(["displacement"]),
                                           plane(list(NORMAL_CHANNELS)) if has_normal else None,
                                           plane(["mask"]) > 0.5,
                                           plane(list(OFFSET_CHANNELS)) if has_offset else None))
            except (V.ReliefValueError, V.ReliefTypeError) as err:
                raise ReliefIOError(path, f"face {FACE_NAMES[k]} is not a valid relief "
                                    f"texture: {err}") from None
    finally:
        inp.close()
    return faces, box_text
