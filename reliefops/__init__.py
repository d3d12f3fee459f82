"""reliefops: relief texture mapping as batched, composable torch ops.

Oliveira et al. (SIGGRAPH 2000) factor McMillan's 3D image warp into a pre-warp in texture
space plus texture mapping; Fujita and Kanai (2003) make the pre-warp write an offset map so one
map re-samples colour, normals and any texel image, with per-pixel shading and depth.

Example:
    >>> import torch, reliefops as ro
    >>> tex = ro.ReliefTexture(torch.rand(1, 3, 32, 32), torch.rand(1, 1, 32, 32) * 0.5)
    >>> frame = ro.ReliefFrame.from_quad([0., 0, 0], (1.0, 1.0), height_scale=0.2)
    >>> K = torch.tensor([[60., 0, 31.5], [0, 60., 31.5], [0, 0, 1]])
    >>> cam = ro.Camera.look_at([0.3, -0.4, -2.0], [0., 0, 0], [0., -1, 0], K, (64, 64))
    >>> ro.render(tex, frame, cam).mask.any().item()
    True
"""

from reliefops import budget, engines
from reliefops._validation import ReliefTypeError, ReliefValueError
from reliefops.budget import memory_budget, set_memory_budget
from reliefops.objects import ReliefObject, object_from_mesh, object_from_sdf, render_object
from reliefops.ops.cubemap import environment_rotation
from reliefops.ops.depth import (
    camera_depth_from_ndc,
    camera_depth_from_window,
    composite,
    composite_results,
    ndc_depth,
    window_depth,
)
from reliefops.ops.fetch import fetch_offset, sample_offset_map, sample_texels
from reliefops.ops.prewarp import (
    OffsetMap,
    frame_coordinates,
    offset_map,
    prewarp_constants,
    prewarp_coordinates,
)
from reliefops.render import render, visible_surface
from reliefops.types import (
    Camera,
    CubeMap,
    DirectionalLight,
    PointLight,
    ReliefFrame,
    ReliefTexture,
    RenderResult,
)
from reliefops.warp_frame import warp_frame

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "CubeMap",
    "DirectionalLight",
    "OffsetMap",
    "ReliefObject",
    "PointLight",
    "ReliefFrame",
    "ReliefTexture",
    "ReliefTypeError",
    "ReliefValueError",
    "RenderResult",
    "budget",
    "camera_depth_from_ndc",
    "camera_depth_from_window",
    "composite",
    "composite_results",
    "engines",
    "environment_rotation",
    "fetch_offset",
    "frame_coordinates",
    "memory_budget",
    "ndc_depth",
    "object_from_mesh",
    "object_from_sdf",
    "offset_map",
    "prewarp_constants",
    "prewarp_coordinates",
    "render",
    "render_object",
    "sample_offset_map",
    "sample_texels",
    "set_memory_budget",
    "visible_surface",
    "warp_frame",
    "window_depth",
]
