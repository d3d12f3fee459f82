"""Objects as six relief textures on a box (Oliveira et al. 2000, section 4)."""

from reliefops.objects.box import (
    FACE_NAMES,
    ReliefObject,
    chosen_faces,
    face_axes,
    face_directions,
    face_frames,
    face_points,
    face_sampling,
    object_from_mesh,
    object_from_sdf,
    render_object,
    visible_faces,
)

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
