"""Cube maps: direction <-> face lookup, seamless bilinear sampling, layouts, reflection.

The op reference of the cube-map maths (see its ``Convention:`` block in
:mod:`reliefops._cubemap`, where it is implemented: below :mod:`reliefops.types`, so that
:class:`reliefops.CubeMap`'s methods use it without an import running back up the layers).
"""

from reliefops._cubemap import (  # noqa: F401  (this module's public names)
    FACE_BASIS,
    FACE_NAMES,
    check_directions,
    check_faces,
    cross_to_cubemap,
    cube_atlas,
    cubemap_to_cross,
    cubemap_to_latlong,
    direction_to_face,
    direction_to_latlong,
    face_directions,
    face_to_direction,
    latlong_to_cubemap,
    latlong_to_direction,
    pad_faces,
    reflect,
    sample_cubemap,
    sample_latlong,
    split_faces,
    stack_faces,
)

__all__ = [
    "FACE_NAMES",
    "FACE_BASIS",
    "check_faces",
    "check_directions",
    "direction_to_face",
    "face_to_direction",
    "face_directions",
    "pad_faces",
    "sample_cubemap",
    "direction_to_latlong",
    "latlong_to_direction",
    "sample_latlong",
    "latlong_to_cubemap",
    "cubemap_to_latlong",
    "cubemap_to_cross",
    "cross_to_cubemap",
    "split_faces",
    "stack_faces",
    "reflect",
    "cube_atlas",
]
