"""Files in and out, through OpenImageIO: the only place reliefops touches the disk.

- :mod:`.images`   plain images (NumPy ``H x W x C`` at the boundary, tensors inside)
- :mod:`.relief`   relief textures: one EXR, or colour + displacement + normal images
- :mod:`.results`  renders: EXR with colour, A (mask), Z (camera depth); PNG/JPEG; depth PNG
- :mod:`.cubemap`  environments: six faces, cross layouts, lat-long
- :mod:`.objects`  relief objects: six faces plus the box in one multi-part EXR
- :mod:`.info`     what a file holds (``reliefops info``)

Every write is atomic (a temporary file in the same folder, then :func:`os.replace`), and
every unreadable, truncated or mismatched file raises :class:`ReliefIOError` naming the path.
"""

from reliefops.io._core import write_npz
from reliefops.io.cubemap import load_cubemap, save_cubemap
from reliefops.io.errors import ReliefIOError
from reliefops.io.images import (
    from_numpy_image,
    load_image,
    read_image,
    to_numpy_image,
    write_image,
)
from reliefops.io.info import describe
from reliefops.io.objects import load_object, save_object
from reliefops.io.relief import load_relief, load_relief_images, save_relief
from reliefops.io.results import load_depth_png, load_render, save_depth_png, save_render

__all__ = [
    "ReliefIOError",
    "read_image",
    "write_image",
    "load_image",
    "from_numpy_image",
    "to_numpy_image",
    "save_relief",
    "load_relief",
    "load_relief_images",
    "save_render",
    "load_render",
    "save_depth_png",
    "load_depth_png",
    "save_cubemap",
    "load_cubemap",
    "describe",
    "save_object",
    "load_object",
    "write_npz",
]
