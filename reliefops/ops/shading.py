"""Normals and lighting of the relief's visible points (interface; filled in by the shading work)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from reliefops.types import ReliefFrame


@dataclass
class SurfaceSample:
    """What :func:`reliefops.render` knows about every pixel after the offset-texture fetch.

    Attributes:
        albedo: ``(B, C, h, w)`` colour fetched through the offset map, 0 where empty.
        normal: ``(B, 3, h, w)`` world-space unit normals, 0 where empty.
        position: ``(B, 3, h, w)`` world-space visible point, 0 where empty.
        mask: ``(B, 1, h, w)`` bool, True where relief is seen.
        coords: ``(B, 2, h, w)`` source texel ``(u, v)``, NaN where empty.
        camera_center: ``(B, 3)`` world camera centre.
        view_axis: ``(B, 3)`` the camera's viewing axis (+z) in world space.
        displacement: ``(B, 1, H, W)`` the texture's displacement (for self-shadowing).
        frame: the texture's :class:`ReliefFrame`, expanded to batch ``B``.
    """

    albedo: torch.Tensor
    normal: torch.Tensor
    position: torch.Tensor
    mask: torch.Tensor
    coords: torch.Tensor
    camera_center: torch.Tensor
    view_axis: torch.Tensor
    displacement: torch.Tensor
    frame: ReliefFrame
