"""Plain images in and out: NumPy ``H x W x C`` at the file boundary, tensors inside.

Convention:
    Files and NumPy arrays are ``H x W x C`` (row first), channels in file order (RGB, not
    OpenCV's BGR, unless ``bgr=True`` is asked for).  Tensors are ``(B, C, H, W)``.  Integer
    pixels map to floats by ``v / 255`` (uint8) and ``v / 65535`` (uint16); floats map back by
    ``round(clip(x, 0, 1) * max)``.  No colour-space conversion happens anywhere: values are
    taken and written as stored (an sRGB PNG stays sRGB-encoded numbers).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from reliefops import _validation as V
from reliefops.io._core import read_pixels, write_pixels

__all__ = ["read_image", "write_image", "load_image", "from_numpy_image", "to_numpy_image",
           "quantize"]

_INT_MAX = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}
_FLOAT_EXT = {".exr", ".hdr"}
_NUMPY_OUTPUT_DTYPES = tuple(np.dtype(t) for t in (np.float32, np.float64, np.uint8, np.uint16))


def read_image(path: str | os.PathLike, dtype=np.float32) -> np.ndarray:
    """Read an image file as an ``H x W x C`` NumPy array.

    Args:
        path: any format OpenImageIO reads (PNG, TIFF, JPEG, EXR, HDR, ...).
        dtype: ``np.float32`` / ``np.float64`` (integer files scaled to ``[0, 1]``,
            exactly ``v / 255`` or ``v / 65535`` computed in float64), or ``None`` for the
            file's native type (uint8, uint16, float16, float32).

    Returns:
        ``H x W x C`` array; single-channel files give ``C = 1``.

    Raises:
        ReliefIOError: missing, unreadable or truncated file.

    Example:
        >>> import numpy as np, tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "a.png")
        >>> _ = write_image(p, np.full((2, 3, 3), 255, np.uint8))
        >>> read_image(p).shape, float(read_image(p).max())
        ((2, 3, 3), 1.0)
    """
    path = V.check_path("read_image", "path", path)
    pixels, _ = read_pixels(path, native=True)
    if dtype is None:
        return pixels
    dtype = np.dtype(dtype)
    # A signalling NaN (a flipped bit in a float file) raises NumPy's "invalid value" flag
    # on any cast; it stays a NaN, which the callers that need finite values refuse.
    with np.errstate(invalid="ignore", over="ignore"):
        if pixels.dtype in _INT_MAX:
            return (pixels.astype(np.float64) / _INT_MAX[pixels.dtype]).astype(dtype)
        return pixels.astype(dtype)


def quantize(image: np.ndarray, bits: int) -> np.ndarray:
    """Float ``[0, 1]`` -> uint8 / uint16 by ``round(clip(x, 0, 1) * (2**bits - 1))``;
    NaN becomes 0.  Integer arrays of the right type pass through."""
    target = {8: np.uint8, 16: np.uint16}[bits]
    if image.dtype == target:
        return image
    if image.dtype in _INT_MAX:
        image = image.astype(np.float64) / _INT_MAX[image.dtype]
    scaled = np.nan_to_num(np.clip(image.astype(np.float64), 0.0, 1.0), nan=0.0)
    return np.rint(scaled * (2**bits - 1)).astype(target)


def write_image(path: str | os.PathLike, image, bits: int | None = None,
                channel_names=None) -> Path:
    """Write an image atomically (temporary file, then rename).

    Args:
        path: destination; the extension picks the format.
        image: ``H x W x C`` or ``H x W`` NumPy array (uint8, uint16, float), or a tensor
            ``(C, H, W)`` / ``(1, C, H, W)``.
        bits: 8 or 16 for integer formats (PNG/TIFF/JPEG; JPEG is always 8), 16 (half) or
            32 (float) for EXR.  Default: the array's own type where the format holds it,
            8-bit for float data into PNG/JPEG, float32 into EXR/TIFF/HDR.
        channel_names: optional names (``("R", "G", "B", "A")``...), EXR/TIFF only.

    Returns:
        The path written.

    Raises:
        ReliefIOError: unknown extension, missing folder or a failed write.
    """
    path = V.check_path("write_image", "path", path)
    if isinstance(image, torch.Tensor):
        image = to_numpy_image(image)
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3:
        V.fail("write_image", "image", "an H x W x C or H x W array",
               f"shape {tuple(image.shape)}")
    if not (np.issubdtype(image.dtype, np.floating) or image.dtype in _INT_MAX
            or image.dtype == np.bool_):
        V.fail("write_image", "image", "uint8, uint16, bool or float pixels",
               f"dtype {image.dtype}", kind=V.ReliefTypeError)
    ext = path.suffix.lower()
    if bits not in (None, 8, 16, 32):
        V.fail("write_image", "bits", "None, 8, 16 or 32", repr(bits))
    if ext in _FLOAT_EXT:
        if image.dtype in _INT_MAX:
            image = image.astype(np.float64) / _INT_MAX[image.dtype]
        image = image.astype(np.float16 if (bits == 16 and ext == ".exr") else np.float32)
    elif ext in {".jpg", ".jpeg"}:
        image = quantize(image, 8)
    elif bits in (8, 16):
        image = quantize(image, bits)
    elif image.dtype in _INT_MAX:
        pass  # keep the array's own 8/16-bit type
    elif ext in {".tif", ".tiff"}:
        image = image.astype(np.float32)
    else:
        image = quantize(image, 8)
    return write_pixels(path, image, channel_names=channel_names,
                        compression="zip" if ext == ".exr" else None)


def load_image(path: str | os.PathLike, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """Read an image file as a ``(1, C, H, W)`` tensor (integer files scaled to ``[0, 1]``)."""
    path = V.check_path("load_image", "path", path)
    return from_numpy_image(read_image(path, np.float64), dtype=dtype, device=device)


def from_numpy_image(image, dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None, bgr: bool = False) -> torch.Tensor:
    """An OpenCV/NumPy image as a ``(B, C, H, W)`` float tensor.

    Args:
        image: ``H x W``, ``H x W x C`` or ``N x H x W x C``; uint8 (``/ 255``), uint16
            (``/ 65535``) or float (as is).
        dtype: float32 or float64.
        device: target device.
        bgr: the array is in OpenCV's BGR(A) order; it is flipped to RGB(A).

    Example:
        >>> import numpy as np
        >>> from_numpy_image(np.zeros((4, 5, 3), np.uint8)).shape
        torch.Size([1, 3, 4, 5])
    """
    if isinstance(image, torch.Tensor):
        image = V.check_tensor("from_numpy_image", "image", image).detach().cpu()
    try:
        array = np.asarray(image)
    except (TypeError, ValueError, RuntimeError):
        V.fail("from_numpy_image", "image", "an image array", V._describe(image),
               kind=V.ReliefTypeError)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim == 3:
        array = array[None]
    if array.ndim != 4:
        V.fail("from_numpy_image", "image", "an H x W, H x W x C or N x H x W x C array",
               f"shape {tuple(np.shape(image))}")
    if not (np.issubdtype(array.dtype, np.floating) or array.dtype in _INT_MAX):
        V.fail("from_numpy_image", "image", "uint8, uint16 or float pixels",
               f"dtype {array.dtype}", kind=V.ReliefTypeError)
    if bgr and array.shape[-1] in (3, 4):
        array = np.concatenate([array[..., 2::-1], array[..., 3:]], axis=-1)
    scale = _INT_MAX.get(array.dtype)
    tensor = torch.from_numpy(np.ascontiguousarray(array)).permute(0, 3, 1, 2)
    tensor = tensor.to(dtype=torch.float64 if scale else dtype, device=device)
    if scale:
        tensor = (tensor / scale).to(dtype)
    return tensor.contiguous()


def to_numpy_image(image: torch.Tensor, dtype=np.float32, bgr: bool = False) -> np.ndarray:
    """A ``(B, C, H, W)`` (or ``(C, H, W)``) tensor as an OpenCV/NumPy ``H x W x C`` array.

    Args:
        image: the tensor (any device; detached and copied to the CPU).
        dtype: ``np.float32``/``np.float64`` (values as is), ``np.uint8`` or ``np.uint16``
            (``round(clip(x, 0, 1) * max)``).
        bgr: return OpenCV's BGR(A) channel order.

    Returns:
        ``H x W x C`` for a batch of 1 (or a 3-D input), ``N x H x W x C`` otherwise.

    Example:
        >>> to_numpy_image(torch.ones(1, 3, 2, 2), np.uint8)[0, 0].tolist()
        [255, 255, 255]
    """
    image = V.check_tensor("to_numpy_image", "image", image)
    squeeze_batch = image.ndim == 3
    if squeeze_batch:
        image = image[None]
    V.check_image("to_numpy_image", "image", image, float_only=False)
    if image.is_complex():
        V.fail("to_numpy_image", "image", "a real tensor", f"dtype {image.dtype}",
               kind=V.ReliefTypeError)
    array = image.detach().cpu().permute(0, 2, 3, 1).numpy()
    if image.dtype == torch.bool:
        array = array.astype(np.float32)
    if bgr and array.shape[-1] in (3, 4):
        array = np.concatenate([array[..., 2::-1], array[..., 3:]], axis=-1)
    requested = dtype
    try:
        # np.dtype(None) is float64: None is refused, not taken as the default
        dtype = None if requested is None else np.dtype(requested)
    except (TypeError, ValueError):  # not a dtype at all (a tensor, a number)
        dtype = None
    if dtype is None or dtype not in _NUMPY_OUTPUT_DTYPES:
        V.fail("to_numpy_image", "dtype", "one of np.float32, np.float64, np.uint8, np.uint16",
               V._describe(requested), kind=V.ReliefTypeError)
    if dtype in (np.dtype(np.uint8), np.dtype(np.uint16)):
        array = quantize(array, 8 if dtype == np.uint8 else 16)
    else:
        array = array.astype(dtype)
    array = np.ascontiguousarray(array)
    return array[0] if (squeeze_batch or array.shape[0] == 1) else array
