"""Render results on disk: EXR with colour, alpha, Z (and more); PNG/JPEG colour; 16-bit
PNG depth.

Convention (the render EXR):
    float32, ZIP compression.  Channels: colour (``R, G, B`` [``A`` of the colour] or
    ``Y`` / ``color.i``, see :func:`reliefops.io.relief.color_channel_names`), then
    ``A`` = the alpha (the mask: 1 where relief is seen, 0 elsewhere; for an antialiased
    render, ``render(samples=S)``, the coverage in ``[0, 1]``; a 4-channel colour's own
    alpha is stored as ``color.alpha``), ``Z`` = camera-space depth (OpenCV/kornia ``z``,
    ``+inf`` where empty), ``coords.u, coords.v`` = the source texel seen (NaN where empty),
    and, when the result has them, ``N.x, N.y, N.z`` world normals, ``face`` (object face
    index, -1 where empty) and ``mask`` (an antialiased render's "any sample drew here").
    Colour is premultiplied by the alpha (0 where empty), as EXR expects.  Header:
    ``reliefops:kind = "render"``.

Convention (16-bit depth PNG, :func:`save_depth_png`):
    ``value = round(z * scale)`` as uint16, ``0`` = no depth (empty pixels).  With a scene in
    metres, ``scale=1000`` stores millimetres (the Kinect / OpenNI convention; TUM RGB-D uses
    5000).  Depth must fit: ``0.5 <= z * scale <= 65535`` on every non-empty pixel, otherwise
    the save is refused with the scale that would fit.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from reliefops import _validation as V
from reliefops.io._core import read_pixels, write_pixels
from reliefops.io.errors import ReliefIOError
from reliefops.io.images import quantize
from reliefops.io.relief import color_channel_names
from reliefops.types import RenderResult

__all__ = ["save_render", "load_render", "save_depth_png", "load_depth_png"]

_COLOR_EXT = {".png", ".jpg", ".jpeg", ".tif", ".tiff"}


def _item(op: str, tensor: torch.Tensor, index: int) -> np.ndarray:
    if not -tensor.shape[0] <= index < tensor.shape[0]:
        V.fail(op, "index", f"a batch index in [0, {tensor.shape[0]})", index)
    return tensor[index].detach().cpu().permute(1, 2, 0).numpy()


def _color_names(channels: int) -> list[str]:
    names = color_channel_names(channels)
    return ["R", "G", "B", "color.alpha"] if names == ["R", "G", "B", "A"] else names


def save_render(path: str | os.PathLike, result: RenderResult, index: int = 0,
                alpha: bool = False, bits: int = 8,
                attributes: Mapping[str, object] | None = None) -> Path:
    """Save one view of a :class:`RenderResult`.

    Args:
        path: ``.exr`` for colour + alpha + Z (camera depth) + coords [+ normals, face];
            ``.png`` / ``.jpg`` / ``.tif`` for colour only (clipped to ``[0, 1]``, no
            colour-space conversion).  Alpha is :attr:`RenderResult.alpha`: the mask, or
            an antialiased render's coverage (its mask then goes in an EXR ``mask``
            channel).
        result: the render.
        index: which batch item to save.
        alpha: PNG/TIFF only: append :attr:`RenderResult.alpha` as an alpha channel
            (unassociated, as PNG defines it: an antialiased colour is divided by its
            coverage).
        bits: PNG/TIFF only: 8 or 16 bits per channel (JPEG is always 8).
        attributes: extra header attributes (str, int, float, 3-vectors, row-major 3x3
            matrices as 9 numbers), e.g. the camera, or a fixed ``DateTime`` (OpenImageIO
            otherwise stamps EXRs with the wall clock, so two writes differ).

    Returns:
        The path written (atomically).

    Raises:
        ReliefValueError: unsupported extension, bad index, alpha with JPEG.
        ReliefIOError: missing folder or a failed write.

    Example:
        >>> import tempfile, os
        >>> res = RenderResult(torch.ones(1, 3, 2, 2), torch.full((1, 1, 2, 2), 2.0),
        ...                    torch.ones(1, 1, 2, 2, dtype=torch.bool), torch.zeros(1, 2, 2, 2))
        >>> p = save_render(os.path.join(tempfile.mkdtemp(), "v.exr"), res)
        >>> float(load_render(p).depth.max())
        2.0
    """
    op = "save_render"
    if not isinstance(result, RenderResult):
        V.fail(op, "result", "a RenderResult", type(result).__name__, kind=V.ReliefTypeError)
    ext = Path(path).suffix.lower()
    color = _item(op, result.color, index).astype(np.float32)
    if ext == ".exr":
        # An antialiased render's A is its coverage (OpenEXR's alpha is associated, as the
        # render's colour is); its mask ("any sample drew here") then gets its own channel.
        planes = [color, _item(op, result.alpha, index).astype(np.float32),
                  _item(op, result.depth, index).astype(np.float32),
                  _item(op, result.coords, index).astype(np.float32)]
        names = _color_names(color.shape[-1]) + ["A", "Z", "coords.u", "coords.v"]
        if result.coverage is not None:
            planes.append(_item(op, result.mask, index).astype(np.float32))
            names.append("mask")
        if result.normal is not None:
            planes.append(_item(op, result.normal, index).astype(np.float32))
            names += ["N.x", "N.y", "N.z"]
        if result.face is not None:
            planes.append(_item(op, result.face, index).astype(np.float32))
            names.append("face")
        return write_pixels(path, np.concatenate(planes, axis=-1), channel_names=names,
                            attributes={"reliefops:kind": "render", "reliefops:version": 1,
                                        **(attributes or {})},
                            compression="zip")
    if ext not in _COLOR_EXT:
        V.fail(op, "path", "an .exr, .png, .jpg or .tif file", repr(os.fspath(path)))
    if ext in {".jpg", ".jpeg"}:
        if alpha:
            V.fail(op, "alpha", "False for JPEG (JPEG has no alpha channel)", "True",
                   "save a .png instead")
        bits = 8
    if bits not in (8, 16):
        V.fail(op, "bits", "8 or 16", repr(bits))
    if alpha:
        coverage = _item(op, result.alpha, index).astype(np.float32)
        if result.coverage is not None:
            # PNG and TIFF alpha is unassociated: divide the coverage back out of the colour.
            color = np.where(coverage > 0, color / np.maximum(coverage, 1e-12), 0.0)
        color = np.concatenate([color, coverage], -1)
    names = None if not alpha else color_channel_names(color.shape[-1])
    if alpha:
        # The pixels are unassociated already: OpenImageIO must not divide them again.
        attributes = {"oiio:UnassociatedAlpha": 1, **(attributes or {})}
    return write_pixels(path, quantize(color, bits), channel_names=names, attributes=attributes)


def load_render(path: str | os.PathLike, dtype: torch.dtype = torch.float32) -> RenderResult:
    """Load a render EXR written by :func:`save_render` back into a batch-1 RenderResult.

    Raises:
        ReliefIOError: missing/unreadable/truncated file, or no ``A`` / ``Z`` channel.
    """
    pixels, spec = read_pixels(path)
    names = list(spec.channelnames)
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in ("A", "Z") if n not in index]
    if missing:
        raise ReliefIOError(path, f"has no {' / '.join(missing)} channel, so it is not a "
                            f"render file (channels: {', '.join(names)})",
                            "write renders with reliefops.io.save_render(path.exr, result)")

    def plane(channel_names):
        array = pixels[..., [index[n] for n in channel_names]]
        return torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None].to(dtype)

    if "R" in index:
        color_names = [n for n in ("R", "G", "B", "color.alpha") if n in index]
    elif "Y" in index:
        color_names = ["Y"]
    else:
        color_names = sorted((n for n in names if n.startswith("color.")),
                             key=lambda n: int(n[6:]))
    # A render saved with coverage keeps its mask in "mask" and its coverage in A.
    coverage = plane(["A"]) if "mask" in index else None
    mask = plane(["mask"] if "mask" in index else ["A"]) > 0.5
    h, w = pixels.shape[:2]
    coords = (plane(["coords.u", "coords.v"]) if "coords.u" in index
              else torch.full((1, 2, h, w), float("nan"), dtype=dtype))
    normal = plane(["N.x", "N.y", "N.z"]) if "N.x" in index else None
    face = plane(["face"]).to(torch.int64) if "face" in index else None
    color = plane(color_names) if color_names else torch.zeros(1, 0, h, w, dtype=dtype)
    return RenderResult(color, plane(["Z"]), mask, coords, normal, face, coverage=coverage)


def _depth_array(op: str, depth) -> np.ndarray:
    if isinstance(depth, torch.Tensor):
        depth = depth.detach().cpu().double().numpy()
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 4 and depth.shape[:2] == (1, 1):
        depth = depth[0, 0]
    elif depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    elif depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        V.fail(op, "depth", "one depth image: (1, 1, H, W), (1, H, W), (H, W, 1) or (H, W)",
               f"shape {depth.shape}", "pass result.depth[i:i+1] for batch item i")
    return depth


DEPTH_PNG_KIND = "depth_png"


def save_depth_png(path: str | os.PathLike, depth, scale: float = 1000.0) -> Path:
    """Save camera depth as a 16-bit PNG: ``value = round(z * scale)``, 0 where empty.

    Args:
        path: destination ``.png`` (or ``.tif``).
        depth: one depth image (tensor or array, see :func:`load_depth_png` for the shapes),
            camera z, ``+inf`` (or NaN, or 0) where empty.
        scale: stored units per scene unit (1000: millimetres for a scene in metres); kept
            in the file's metadata (``reliefops:depth_scale``, read by ``reliefops info``).

    Raises:
        ReliefValueError: a non-positive scale, negative depth, or depth that does not fit
            in 16 bits at this scale (the message gives a scale that fits).
        ReliefIOError: missing folder or a failed write.

    Example:
        >>> import tempfile, os
        >>> z = torch.tensor([[[[1.5, float("inf")]]]])
        >>> p = save_depth_png(os.path.join(tempfile.mkdtemp(), "z.png"), z, scale=1000)
        >>> load_depth_png(p, scale=1000).flatten().tolist()
        [1.5, inf]
    """
    op = "save_depth_png"
    if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
        V.fail(op, "scale", "a positive finite number (stored units per scene unit)",
               repr(scale))
    if Path(path).suffix.lower() not in {".png", ".tif", ".tiff"}:
        V.fail(op, "path", "a .png or .tif file (16-bit)", repr(os.fspath(path)))
    z = _depth_array(op, depth)
    valid = np.isfinite(z) & (z != 0)
    if (z[valid] < 0).any():
        V.fail(op, "depth", "non-negative camera z", f"minimum {z[valid].min():.6g}")
    if valid.any():
        lo, hi = float(z[valid].min()), float(z[valid].max())
        if hi * scale > 65535:
            V.fail(op, "scale", f"at most {65535 / hi:.6g} so the largest depth {hi:.6g} fits "
                   "in 16 bits", repr(scale))
        if lo * scale < 0.5:
            V.fail(op, "scale", f"at least {0.5 / lo:.6g} so the smallest depth {lo:.6g} does "
                   "not round to 0 (0 means empty)", repr(scale))
    stored = np.where(valid, np.rint(np.where(valid, z, 0.0) * scale), 0.0).astype(np.uint16)
    # The scale travels with the file (``reliefops info`` shows the depth in scene units).
    # As a string: PNG keeps only text metadata, a float attribute would be dropped.
    return write_pixels(path, stored[..., None],
                        attributes={"reliefops:kind": DEPTH_PNG_KIND,
                                    "reliefops:depth_scale": repr(float(scale))})


def load_depth_png(path: str | os.PathLike, scale: float = 1000.0,
                   dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Read a 16-bit depth PNG written by :func:`save_depth_png` as ``(1, 1, H, W)`` camera
    z (``value / scale``), ``+inf`` where the value is 0.

    Raises:
        ReliefIOError: missing/unreadable file, or a file that is not 1-channel 16-bit.
    """
    if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
        V.fail("load_depth_png", "scale", "a positive finite number", repr(scale))
    pixels, _ = read_pixels(path, native=True)
    if pixels.dtype != np.uint16 or pixels.shape[-1] != 1:
        raise ReliefIOError(path, f"is {pixels.shape[-1]}-channel {pixels.dtype}, not a 1-channel "
                            "16-bit depth image", "write depth with save_depth_png")
    raw = pixels[..., 0].astype(np.float64)
    z = np.where(raw > 0, raw / scale, np.inf)
    return torch.from_numpy(z)[None, None].to(dtype)
