"""Environments on disk: cube maps as cross layouts or six face images, and lat-long maps.

Convention:
    Faces are ``(B, 6, C, S, S)`` in OpenGL order +X, -X, +Y, -Y, +Z, -Z with OpenGL's
    per-face ``(s, t)`` orientation, row 0 = ``t = 0`` (docs/conventions.md).  The cross layouts put
    every face in a grid cell of ``S x S`` pixels, stored as in memory (row 0 at the top),
    so that neighbouring faces share their edges texel for texel::

        horizontal cross (4S wide, 3S high)     vertical cross (3S wide, 4S high)
              .   +Y   .    .                         .   +Y   .
             -X   +Z   +X   -Z                       -X   +Z   +X
              .   -Y   .    .                         .   -Y   .
                                                      .   -Z*  .     (* rotated 180 deg)

    Empty cells are written as 0.  ``"faces"`` layout: six files, the path contains the
    placeholder ``{face}``, replaced by ``px, nx, py, ny, pz, nz``.
    ``"latlong"``: an equirectangular ``2H x H`` map in OpenImageIO's y-up convention,
    converted by :func:`reliefops.ops.cubemap.latlong_to_cubemap` /
    :func:`~reliefops.ops.cubemap.cubemap_to_latlong`; the cross layouts are
    :func:`~reliefops.ops.cubemap.cubemap_to_cross` / ``cross_to_cubemap``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from reliefops import _validation as V
from reliefops.io._core import open_spec, read_pixels
from reliefops.io.errors import ReliefIOError
from reliefops.io.images import write_image
from reliefops.ops.cubemap import (
    cross_to_cubemap,
    cubemap_to_cross,
    cubemap_to_latlong,
    latlong_to_cubemap,
)
from reliefops.types import CubeMap

__all__ = ["save_cubemap", "load_cubemap", "FACE_FILE_NAMES", "LAYOUTS"]

FACE_FILE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
LAYOUTS = ("hcross", "vcross", "faces", "latlong")
_CROSS_NAMES = {"hcross": "horizontal", "vcross": "vertical"}


def _faces_tensor(faces: np.ndarray, dtype, device) -> torch.Tensor:
    """``6 x S x S x C`` -> ``(1, 6, C, S, S)``."""
    return torch.from_numpy(np.ascontiguousarray(faces)).permute(0, 3, 1, 2)[None].to(
        dtype=dtype, device=device)


def _cross_to_faces(path, pixels: np.ndarray, layout: str, dtype, device) -> torch.Tensor:
    (cols, rows) = (4, 3) if layout == "hcross" else (3, 4)
    height, width = pixels.shape[:2]
    size = width // cols
    if size == 0 or width != cols * size or height != rows * size:
        raise ReliefIOError(path, f"is {width}x{height}, not a {layout} ({cols}S x {rows}S "
                            "pixels for faces of S x S)", "pass the right layout=")
    image = torch.from_numpy(np.ascontiguousarray(pixels)).permute(2, 0, 1)[None]
    return cross_to_cubemap(image.to(dtype=dtype, device=device), _CROSS_NAMES[layout])


def _detect_layout(path: Path) -> str:
    if "{face}" in str(path):
        return "faces"
    spec = open_spec(path)
    layout = spec.getattribute("reliefops:layout")
    if layout in LAYOUTS:
        return layout
    w, h = spec.width, spec.height
    if w * 3 == h * 4:
        return "hcross"
    if w * 4 == h * 3:
        return "vcross"
    if w == 2 * h:
        return "latlong"
    raise ReliefIOError(path, f"is {w}x{h}, which is no cube-map layout (4:3 horizontal cross, "
                        "3:4 vertical cross, 2:1 lat-long)",
                        "pass layout= explicitly, or '{face}' in the path for six files")


def load_cubemap(path: str | os.PathLike, layout: str = "auto", face_size: int | None = None,
                 dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None,
                 rotation: torch.Tensor | None = None) -> CubeMap:
    """Load an environment as a :class:`CubeMap` (batch 1).

    Args:
        path: a cross image, a lat-long image, or a path containing ``{face}`` for six face
            images (``px`` ... ``nz``).
        layout: ``"auto"`` (the header's ``reliefops:layout``, else from the aspect ratio:
            4:3 hcross, 3:4 vcross, 2:1 latlong), or one of ``hcross, vcross, faces,
            latlong``.
        face_size: lat-long only: the cube's face size (default: the converter's).
        dtype, device: of the faces (integer files scale to ``[0, 1]``).
        rotation: optional ``(3, 3)`` rotation placing the environment in the world
            (``world = R @ file direction``; see :func:`reliefops.environment_rotation`).
            A lat-long file is sampled once along the rotated directions; a cube map is
            resampled by :meth:`reliefops.CubeMap.rotated`.

    Raises:
        ReliefIOError: missing/unreadable files, sizes that fit no layout, face images of
            different sizes or non-square faces.
        ReliefValueError: an unknown layout.
    """
    op = "load_cubemap"
    V.check_choice(op, "layout", layout, ("auto",) + LAYOUTS)
    path = Path(path)
    if layout == "auto":
        layout = _detect_layout(path)
    if layout == "faces":
        if "{face}" not in str(path):
            V.fail(op, "path", "a pattern containing '{face}' for the 'faces' layout",
                   repr(str(path)), "e.g. 'env_{face}.png' for env_px.png ... env_nz.png")
        faces = []
        for name in FACE_FILE_NAMES:
            face_path = Path(str(path).replace("{face}", name))
            pixels, _ = read_pixels(face_path)
            if pixels.shape[0] != pixels.shape[1]:
                raise ReliefIOError(face_path, f"is {pixels.shape[1]}x{pixels.shape[0]}; cube "
                                    "faces must be square")
            if faces and pixels.shape != faces[0].shape:
                raise ReliefIOError(face_path, f"is {pixels.shape[1]}x{pixels.shape[0]}x"
                                    f"{pixels.shape[2]} but the px face is "
                                    f"{faces[0].shape[1]}x{faces[0].shape[0]}x"
                                    f"{faces[0].shape[2]}", "all six faces must match")
            faces.append(pixels)
        return _rotated(CubeMap(_faces_tensor(np.stack(faces), dtype, device)), rotation)
    pixels, _ = read_pixels(path)
    if layout == "latlong":
        height, width = pixels.shape[:2]
        if width != 2 * height:
            raise ReliefIOError(path, f"is {width}x{height}; a lat-long map is 2H x H",
                                "resize it to twice as wide as high")
        image = torch.from_numpy(pixels).permute(2, 0, 1)[None].to(dtype=dtype, device=device)
        if rotation is not None:
            rotation = torch.as_tensor(rotation).to(dtype=dtype, device=device)
        return CubeMap(latlong_to_cubemap(image, face_size, rotation))
    return _rotated(CubeMap(_cross_to_faces(path, pixels, layout, dtype, device)), rotation)


def _rotated(env: CubeMap, rotation) -> CubeMap:
    if rotation is None:
        return env
    return env.rotated(torch.as_tensor(rotation).to(dtype=env.faces.dtype,
                                                    device=env.faces.device))


def save_cubemap(path: str | os.PathLike, env: CubeMap, layout: str = "hcross",
                 index: int = 0, bits: int | None = None, latlong_height: int | None = None,
                 ) -> list[Path]:
    """Save one environment of a :class:`CubeMap` batch (atomically).

    Args:
        path: destination; the extension picks the format (``.exr``/``.hdr`` keep floats,
            ``.png`` quantises to 8 or 16 bits).  For ``layout="faces"`` it must contain
            ``{face}``.
        env: the cube map.
        layout: ``hcross`` (default), ``vcross``, ``faces`` or ``latlong``.
        index: which batch item.
        bits: see :func:`reliefops.io.write_image`.
        latlong_height: lat-long only: the map's height (default: the converter's).

    Returns:
        The paths written (one, or six for ``faces``).
    """
    op = "save_cubemap"
    if not isinstance(env, CubeMap):
        V.fail(op, "env", "a CubeMap", type(env).__name__, kind=V.ReliefTypeError)
    V.check_choice(op, "layout", layout, LAYOUTS)
    if not -env.batch <= index < env.batch:
        V.fail(op, "index", f"a batch index in [0, {env.batch})", index)
    faces = env.faces[index].detach().cpu().float()  # (6, C, S, S)
    if layout == "latlong":
        image = cubemap_to_latlong(faces[None], latlong_height)[0]
        return [write_image(path, image.permute(1, 2, 0).numpy(), bits=bits)]
    if layout == "faces":
        if "{face}" not in str(path):
            V.fail(op, "path", "a pattern containing '{face}' for the 'faces' layout",
                   repr(os.fspath(path)), "e.g. 'env_{face}.png'")
        faces_np = faces.permute(0, 2, 3, 1).numpy()
        return [write_image(str(path).replace("{face}", name), faces_np[k], bits=bits)
                for k, name in enumerate(FACE_FILE_NAMES)]
    cross = cubemap_to_cross(faces[None], _CROSS_NAMES[layout])[0]
    return [write_image(path, cross.permute(1, 2, 0).numpy(), bits=bits)]
