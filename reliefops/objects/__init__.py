"""Objects as six relief textures on a box (Oliveira et al. 2000, section 4).

A :class:`ReliefObject` is a box with one relief texture per face, each holding the object's
surface as seen orthographically from that face. :func:`render_object` draws the faces the
camera needs in ONE batched :func:`reliefops.render` call and z-composites them;
:func:`object_from_sdf` and :func:`object_from_mesh` build the six faces by orthographic depth
rendering.

Modules (the layers run one way: builders and rendering use the box, never each other):
    - :mod:`reliefops.objects.box`: the type, the face layout and its geometry (the
      conventions are documented there).
    - :mod:`reliefops.objects.rendering`: the choice of faces, the batched render and the
      faces' compositing.
    - :mod:`reliefops.objects.builders`: making objects from implicit surfaces and meshes.
"""

from reliefops.objects.box import (
    FACE_NAMES,
    ReliefObject,
    face_axes,
    face_directions,
    face_frames,
    face_points,
    face_sampling,
    visible_faces,
)
from reliefops.objects.builders import object_from_mesh, object_from_sdf
from reliefops.objects.rendering import chosen_faces, render_object

__all__ = [
    "FACE_NAMES",
    "ReliefObject",
    "chosen_faces",
    "face_axes",
    "face_directions",
    "face_frames",
    "face_points",
    "face_sampling",
    "visible_faces",
    "render_object",
    "object_from_sdf",
    "object_from_mesh",
]
