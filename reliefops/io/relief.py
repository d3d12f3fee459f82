"""Relief textures on disk: one EXR with named channels, or separate colour / displacement /
normal-map images.

Convention (the relief EXR):
    One flat scanline OpenEXR file, float32, ZIP compression (lossless: the displacement
    round-trips bit-exactly).  Channels, by name (order in the file is irrelevant):

    ============================  ===============================================
    ``R, G, B`` (``A``)            colour (1-channel colour is ``Y``; any other
                                   count is ``color.0, color.1, ...``)
    ``displacement``               ``[0, 1]``, fraction of the frame's ``height``
    ``N.x, N.y, N.z`` (optional)   tangent-frame unit normal, stored raw (not
                                   ``0.5 n + 0.5``: EXR holds signed floats)
    ``mask`` (optional)            1 where a texel exists, 0 where it is empty
    ============================  ===============================================

    Header attributes: ``reliefops:kind = "relief"``, ``reliefops:version = 1`` and, when a
    frame is saved, ``reliefops:frame`` (JSON of ``origin, u_axis, v_axis, height`` as exact
    float64 numbers), the same four as float ``vector`` attributes
    (``reliefops:origin`` ...) for other tools, and the physical size
    ``reliefops:physical_width = |u_axis|``, ``reliefops:physical_height = |v_axis|``,
    ``reliefops:height_scale = |height|`` in world units.

Convention (separate images, :func:`load_relief_images`):
    Integer images scale to ``[0, 1]`` (``v / 255`` or ``v / 65535``); float EXR/TIFF
    displacement must already lie in ``[0, 1]`` (or pass ``normalize=True``).  Normal maps
    decode through :func:`reliefops.ops.shading.decode_normal_map` (the one decoder of the
    library): ``n = 2 rgb - 1`` in the texture's tangent frame (x along ``u_axis``, y along
    ``v_axis``, z along ``height``; files store ``rgb = 0.5 n + 0.5``) for
    ``normal_convention="opengl"`` (default), with green negated for ``"directx"``;
    renormalised to unit length (zero vectors stay zero).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from reliefops import _validation as V
from reliefops.io._core import open_spec, read_pixels, text_attribute, write_pixels
from reliefops.io.errors import ReliefIOError
from reliefops.io.images import read_image
from reliefops.ops.shading import decode_normal_map
from reliefops.types import ReliefFrame, ReliefTexture

__all__ = ["save_relief", "load_relief", "load_relief_images", "color_channel_names",
           "frame_attributes", "frame_from_spec"]

NORMAL_CHANNELS = ("N.x", "N.y", "N.z")
# lateral vertex offsets of the mesh (ReliefTexture.offset), texels
OFFSET_CHANNELS = ("offset.u", "offset.v")
FRAME_FIELDS = ("origin", "u_axis", "v_axis", "height")


def color_channel_names(channels: int) -> list[str]:
    """EXR names of ``channels`` colour channels: Y, RGB, RGBA or ``color.i``."""
    if channels == 1:
        return ["Y"]
    if channels == 3:
        return ["R", "G", "B"]
    if channels == 4:
        return ["R", "G", "B", "A"]
    return [f"color.{i}" for i in range(channels)]


_INDEXED_COLOR = "color."


def _find_color(path, names: list[str]) -> list[str] | None:
    """The colour channels among ``names``: ``R, G, B[, A]``, ``Y``, else ``color.0`` ...
    ``color.{C-1}`` in index order; None when there are none.

    Raises:
        ReliefIOError: an indexed colour channel whose suffix is no index (``color.x``), an
            index given twice, or indices with a gap (``color.0, color.2``): the colour
            would be misread.
    """
    for candidate in (["R", "G", "B", "A"], ["R", "G", "B"], ["Y"]):
        if all(c in names for c in candidate):
            return candidate
    indexed = [n for n in names if n.startswith(_INDEXED_COLOR)]
    if not indexed:
        return None
    by_index: dict[int, str] = {}
    for name in indexed:
        suffix = name[len(_INDEXED_COLOR):]
        if not (suffix.isascii() and suffix.isdigit()):
            raise ReliefIOError(path, f"has a colour channel {name!r} whose suffix is not an "
                                f"index (indexed colour is color.0, color.1, ...; channels: "
                                f"{', '.join(names)})",
                                "rename the channels, e.g. with oiiotool --chnames")
        if int(suffix) in by_index:
            raise ReliefIOError(path, f"has colour channels {by_index[int(suffix)]!r} and "
                                f"{name!r} with the same index")
        by_index[int(suffix)] = name
    if sorted(by_index) != list(range(len(by_index))):
        expected = ", ".join(f"color.{i}" for i in range(len(by_index)))
        raise ReliefIOError(path, f"has colour channels {', '.join(sorted(indexed))} with a "
                            f"gap in their indices (expected {expected})",
                            "a missing channel would shift every later one; re-save it")
    return [by_index[i] for i in range(len(by_index))]


def relief_channels(path, names: list[str]) -> list[str]:
    """The colour channels of a relief file with channels ``names`` (what
    :func:`load_relief` reads), after every check of the channel set.

    Raises:
        ReliefIOError: no ``displacement``, no or malformed colour channels
            (:func:`_find_color`), an incomplete normal map.
    """
    index = set(names)
    if "displacement" not in index:
        raise ReliefIOError(path, f"has no 'displacement' channel, so it is not a relief "
                            f"file (channels: {', '.join(names)})",
                            "for a colour image plus a displacement image use "
                            "reliefops.io.load_relief_images")
    color_names = _find_color(path, names)
    if color_names is None:
        raise ReliefIOError(path, f"has no colour channels (R,G,B[,A], Y or color.N; "
                            f"channels: {', '.join(names)})")
    present = [n for n in NORMAL_CHANNELS if n in index]
    if present and len(present) != 3:
        raise ReliefIOError(path, f"has an incomplete normal map: {', '.join(present)} "
                            "without all of N.x, N.y, N.z")
    return color_names


def json_numbers(value, length: int) -> list[float]:
    """``value`` (parsed JSON) as ``length`` finite floats.

    Raises:
        ValueError: not a list of ``length`` numbers (booleans and strings are no numbers,
            though Python's ``float`` would take them), or a non-finite one.
    """
    if not isinstance(value, list) or len(value) != length:
        raise ValueError(f"expected a list of {length} numbers, got {str(value)[:80]}")
    numbers = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ValueError(f"expected numbers, got {type(x).__name__} {x!r}")
        if not np.isfinite(x):
            raise ValueError(f"expected finite numbers, got {x!r}")
        numbers.append(float(x))
    return numbers


def _single(op: str, arg: str, t: torch.Tensor | None) -> np.ndarray | None:
    """Batch-1 tensor -> ``H x W x C`` float32 array."""
    if t is None:
        return None
    if t.shape[0] != 1:
        V.fail(op, arg, "a batch of 1 (one file holds one texture)", f"batch {t.shape[0]}",
               "save each item, e.g. save_relief(f'tex_{i}.exr', tex_i)")
    return t[0].detach().cpu().permute(1, 2, 0).numpy().astype(np.float32)


def frame_attributes(frame: ReliefFrame) -> dict[str, object]:
    """The header attributes that store ``frame`` (batch 1) exactly."""
    if frame.batch != 1:
        V.fail("save_relief", "frame", "a batch of 1", f"batch {frame.batch}")
    vectors = {name: [float(x) for x in getattr(frame, name)[0].double().tolist()]
               for name in FRAME_FIELDS}
    attributes: dict[str, object] = {"reliefops:frame": json.dumps(vectors)}
    for name, vec in vectors.items():
        attributes[f"reliefops:{name}"] = tuple(vec)
    attributes["reliefops:physical_width"] = float(np.linalg.norm(vectors["u_axis"]))
    attributes["reliefops:physical_height"] = float(np.linalg.norm(vectors["v_axis"]))
    attributes["reliefops:height_scale"] = float(np.linalg.norm(vectors["height"]))
    return attributes


def frame_from_spec(path, spec, dtype=torch.float32, device=None) -> ReliefFrame | None:
    """The frame stored in a header by :func:`frame_attributes`, or None when there is none."""
    text = text_attribute(spec, "reliefops:frame")
    if text is None:
        return None
    try:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object, got {type(data).__name__}")
        vectors = [torch.tensor(json_numbers(data[name], 3), dtype=dtype, device=device)
                   for name in FRAME_FIELDS]
        return ReliefFrame(*vectors)
    except (ValueError, KeyError, TypeError) as err:
        raise ReliefIOError(path, f"has a malformed 'reliefops:frame' header attribute ({err})",
                            "re-save it with reliefops.io.save_relief") from None


def save_relief(path: str | os.PathLike, tex: ReliefTexture,
                frame: ReliefFrame | None = None) -> Path:
    """Save a relief texture (and optionally its frame) as one EXR.

    Args:
        path: destination ``.exr`` (written atomically: temporary file, then rename).
        tex: a batch-1 :class:`ReliefTexture`; float64 fields are stored as float32.
        frame: optional batch-1 :class:`ReliefFrame` stored in the header.

    Returns:
        The path written.

    Raises:
        ReliefValueError: batch > 1, or a path that is not ``.exr``.
        ReliefIOError: the folder is missing or the write failed.

    Example:
        >>> import tempfile, os
        >>> tex = ReliefTexture(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4))
        >>> p = save_relief(os.path.join(tempfile.mkdtemp(), "r.exr"), tex)
        >>> bool((load_relief(p)[0].displacement == tex.displacement).all())
        True
    """
    op = "save_relief"
    if not isinstance(tex, ReliefTexture):
        V.fail(op, "tex", "a ReliefTexture", type(tex).__name__, kind=V.ReliefTypeError)
    path = V.check_path(op, "path", path)
    if path.suffix.lower() != ".exr":
        V.fail(op, "path", "an .exr file (the only format with named float channels)",
               repr(os.fspath(path)))
    color = _single(op, "tex.color", tex.color)
    planes = [color, _single(op, "tex.displacement", tex.displacement)]
    names = color_channel_names(color.shape[-1]) + ["displacement"]
    if tex.normal is not None:
        planes.append(_single(op, "tex.normal", tex.normal))
        names += list(NORMAL_CHANNELS)
    if tex.mask is not None:
        planes.append(_single(op, "tex.mask", tex.mask.float()))
        names.append("mask")
    if tex.offset is not None:
        planes.append(_single(op, "tex.offset", tex.offset))
        names += list(OFFSET_CHANNELS)
    attributes: dict[str, object] = {"reliefops:kind": "relief", "reliefops:version": 1}
    if frame is not None:
        V.check_instance(op, "frame", frame, ReliefFrame, "a reliefops.ReliefFrame or None")
        attributes.update(frame_attributes(frame))
    pixels = np.concatenate(planes, axis=-1)
    return write_pixels(path, pixels, channel_names=names, attributes=attributes,
                        compression="zip")


def load_relief(path: str | os.PathLike, dtype: torch.dtype = torch.float32,
                device: torch.device | str | None = None,
                ) -> tuple[ReliefTexture, ReliefFrame | None]:
    """Load a relief EXR written by :func:`save_relief` (or any EXR with the same channels).

    Returns:
        ``(tex, frame)``: a batch-1 :class:`ReliefTexture` and the stored
        :class:`ReliefFrame`, or ``None`` when the header has none.

    Raises:
        ReliefIOError: missing, unreadable or truncated file, no ``displacement`` or colour
            channel, an incomplete normal (``N.x, N.y, N.z``), or values a relief cannot
            hold (displacement outside ``[0, 1]``, non-finite values).
    """
    path = V.check_path("load_relief", "path", path)
    pixels, spec = read_pixels(path, native=False)
    names = list(spec.channelnames)
    index = {n: i for i, n in enumerate(names)}
    color_names = relief_channels(path, names)
    present = [n for n in NORMAL_CHANNELS if n in index]

    def plane(channel_names):
        array = pixels[..., [index[n] for n in channel_names]]
        tensor = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
        return tensor.to(dtype=dtype, device=device)

    mask = plane(["mask"]) > 0.5 if "mask" in index else None
    offset = (plane(list(OFFSET_CHANNELS)) if all(n in index for n in OFFSET_CHANNELS)
              else None)
    try:
        tex = ReliefTexture(plane(color_names), plane(["displacement"]),
                            plane(list(NORMAL_CHANNELS)) if present else None, mask, offset)
    except (V.ReliefValueError, V.ReliefTypeError) as err:
        raise ReliefIOError(path, f"holds an invalid relief texture: {err}") from None
    return tex, frame_from_spec(path, spec, dtype, device)


def _size(array: np.ndarray) -> str:
    return f"{array.shape[1]}x{array.shape[0]}"


def load_relief_images(color_path: str | os.PathLike, displacement_path: str | os.PathLike,
                       normal_path: str | os.PathLike | None = None,
                       mask_path: str | os.PathLike | None = None, *,
                       normal_convention: str = "opengl", displacement_channel: int | None = None,
                       invert: bool = False, normalize: bool = False,
                       dtype: torch.dtype = torch.float32,
                       device: torch.device | str | None = None) -> ReliefTexture:
    """A relief texture from a colour image plus a separate displacement image.

    Args:
        color_path: colour image (PNG/TIFF/JPEG/EXR, any channel count).
        displacement_path: 8/16-bit PNG/TIFF (scaled to ``[0, 1]``) or float EXR/TIFF
            (values in ``[0, 1]``); one channel, or several identical ones (greyscale saved
            as RGB), or pick one with ``displacement_channel``.
        normal_path: optional normal map, ``n = 2 rgb - 1``, renormalised.
        mask_path: optional mask image, a texel exists where its first channel is > 0.5.
        normal_convention: ``"opengl"`` (``n = 2 rgb - 1``) or ``"directx"`` (green
            negated), as :func:`reliefops.ops.shading.decode_normal_map`.
        displacement_channel: which channel of a multi-channel displacement image to use.
        invert: use ``1 - d`` (for depth maps where white is deep).
        normalize: rescale the displacement to ``(d - min) / (max - min)`` (all-equal maps
            become 0) instead of rejecting values outside ``[0, 1]``.
        dtype: float32 or float64.
        device: target device.

    Returns:
        A batch-1 :class:`ReliefTexture`.

    Raises:
        ReliefIOError: missing/unreadable/truncated files, sizes that do not match the colour
            image, ambiguous multi-channel displacement, displacement outside ``[0, 1]``,
            a normal map without 3 channels.
        ReliefValueError: an unknown ``normal_convention``.
    """
    op = "load_relief_images"
    V.check_choice(op, "normal_convention", normal_convention, ("opengl", "directx"))
    color_path = V.check_path(op, "color_path", color_path)
    displacement_path = V.check_path(op, "displacement_path", displacement_path)
    if normal_path is not None:
        normal_path = V.check_path(op, "normal_path", normal_path)
    if mask_path is not None:
        mask_path = V.check_path(op, "mask_path", mask_path)
    color = read_image(color_path, np.float64)
    disp_all = read_image(displacement_path, np.float64)
    if disp_all.shape[:2] != color.shape[:2]:
        raise ReliefIOError(displacement_path, f"is {_size(disp_all)} but the colour image "
                            f"{os.fspath(color_path)} is {_size(color)}",
                            "resize one of them so that they match texel for texel")
    channels = disp_all.shape[-1]
    if displacement_channel is not None:
        if not 0 <= displacement_channel < channels:
            raise ReliefIOError(displacement_path, f"has {channels} channel(s); "
                                f"displacement_channel={displacement_channel} does not exist")
        disp = disp_all[..., displacement_channel]
    else:
        gray = disp_all[..., : min(channels, 3)]  # ignore an alpha channel
        if channels > 1 and not np.array_equal(gray.min(axis=-1), gray.max(axis=-1),
                                               equal_nan=True):
            raise ReliefIOError(displacement_path, f"has {channels} channels that differ, so "
                                "the displacement is ambiguous",
                                "pass displacement_channel=0, or the channel you mean")
        disp = gray[..., 0]
    if not np.isfinite(disp).all():
        raise ReliefIOError(displacement_path, "holds NaN or infinite displacement")
    if normalize:
        lo, hi = float(disp.min()), float(disp.max())
        disp = (disp - lo) / (hi - lo) if hi > lo else np.zeros_like(disp)
    lo, hi = float(disp.min()), float(disp.max())
    if lo < 0.0 or hi > 1.0:
        raise ReliefIOError(displacement_path, f"holds displacement in [{lo:.4g}, {hi:.4g}], "
                            "outside [0, 1]", "pass normalize=True, or rescale the file")
    if invert:
        disp = 1.0 - disp

    def tensor(array):
        if array.ndim == 2:
            array = array[..., None]
        t = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
        return t.to(dtype=dtype, device=device)

    normal = None
    if normal_path is not None:
        rgb = read_image(normal_path, np.float64)
        if rgb.shape[:2] != color.shape[:2]:
            raise ReliefIOError(normal_path, f"is {_size(rgb)} but the colour image "
                                f"{os.fspath(color_path)} is {_size(color)}",
                                "resize one of them so that they match texel for texel")
        if rgb.shape[-1] not in (3, 4):
            raise ReliefIOError(normal_path, f"has {rgb.shape[-1]} channel(s); a normal map "
                                "needs 3 (RGB, n = 2 rgb - 1)")
        normal = decode_normal_map(tensor(rgb[..., :3]).double(), normal_convention).to(dtype)
    mask = None
    if mask_path is not None:
        m = read_image(mask_path, np.float64)
        if m.shape[:2] != color.shape[:2]:
            raise ReliefIOError(mask_path, f"is {_size(m)} but the colour image "
                                f"{os.fspath(color_path)} is {_size(color)}")
        mask = tensor(m[..., 0]) > 0.5
    return ReliefTexture(tensor(color), tensor(disp), normal, mask)


def is_relief_file(path: str | os.PathLike) -> bool:
    """True when ``path`` is an image whose channels include ``displacement``."""
    path = V.check_path("is_relief_file", "path", path)
    return "displacement" in list(open_spec(path).channelnames)
