"""Thin :class:`torch.nn.Module` wrappers: they hold options (and tensors as buffers or
parameters) and their ``forward`` is one call to the functional op.

Modules whose ``forward`` maps one image tensor to another (:class:`ReliefView`,
:class:`OffsetFetch`, :class:`TexelSampler`, :class:`NormalMapDecoder`,
:class:`CubeMapSampler`, :class:`WindowDepth`) compose in :class:`torch.nn.Sequential`
with kornia's transforms, e.g. augment a texture with kornia, then view it through a relief::

    pipeline = nn.Sequential(kornia.enhance.AdjustBrightness(0.1),
                             ReliefView(displacement, frame, cam),
                             kornia.filters.GaussianBlur2d((3, 3), (0.8, 0.8)))
    views = pipeline(color)                       # (B, C, h, w), differentiable in color

Interop with OpenCV / NumPy arrays is :func:`from_numpy_image` / :func:`to_numpy_image`;
with kornia's ``PinholeCamera`` and OpenCV's ``K, rvec, tvec`` it is
:meth:`reliefops.Camera.from_kornia` / ``to_kornia`` / ``from_opencv`` / ``to_opencv``.
"""

from __future__ import annotations

import torch
from torch import nn

from reliefops import _validation as V
from reliefops.io.images import from_numpy_image, to_numpy_image
from reliefops.ops import cubemap as _cubemap
from reliefops.ops import depth as _depth
from reliefops.ops import fetch as _fetch
from reliefops.ops import prewarp as _prewarp
from reliefops.ops import shading as _shading
from reliefops.render import render
from reliefops.types import Camera, CubeMap, ReliefFrame, ReliefTexture

__all__ = [
    "ReliefRenderer",
    "ReliefView",
    "PrewarpConstants",
    "Prewarp",
    "OffsetMapper",
    "OffsetFetch",
    "TexelSampler",
    "NormalMapDecoder",
    "Shade",
    "CubeMapSampler",
    "Reflect",
    "Composite",
    "WindowDepth",
    "from_numpy_image",
    "to_numpy_image",
]


class _EnvHolder(nn.Module):
    """Keeps an optional cube map's faces as a buffer, so ``.to(device)`` moves it."""

    def _set_env(self, env: CubeMap | None) -> None:
        if env is not None and not isinstance(env, CubeMap):
            V.fail(type(self).__name__, "env", "a reliefops.CubeMap or None",
                   V._describe(env), kind=V.ReliefTypeError)
        self.register_buffer("env_faces", None if env is None else env.faces)

    @property
    def env(self) -> CubeMap | None:
        return None if self.env_faces is None else CubeMap(self.env_faces)


class ReliefRenderer(_EnvHolder):
    """:func:`reliefops.render` as a module: holds method, shading and their options.

    ``forward(tex, frame, cam)`` returns the :class:`RenderResult` of one ``render`` call.

    Args:
        method, shading, eye, margin, backend, side: as :func:`reliefops.render`.
        env: optional :class:`CubeMap` (kept as the buffer ``env_faces``).
        lights: optional light or list of lights.
        **shading_options: ``reflectivity``, ``fresnel``, ``ambient``, ``specular``,
            ``shininess``, ``shadows``...

    Example:
        >>> import reliefops as ro
        >>> renderer = ReliefRenderer(method="mesh")
        >>> tex = ro.ReliefTexture(torch.rand(1, 3, 16, 16), torch.rand(1, 1, 16, 16) * 0.5)
        >>> frame = ro.ReliefFrame.from_quad([0., 0, 0], (1., 1.), 0.2)
        >>> K = torch.tensor([[30., 0, 15.5], [0, 30., 15.5], [0, 0, 1]])
        >>> cam = ro.Camera.look_at([0., 0, -2], [0., 0, 0], [0., -1, 0], K, (32, 32))
        >>> renderer(tex, frame, cam).color.shape
        torch.Size([1, 3, 32, 32])
    """

    def __init__(self, method: str = "mesh", shading: str = "color", eye: str = "per_pixel",
                 margin: int | str = "auto", backend: str = "torch", side: str = "front",
                 env: CubeMap | None = None, lights=None, **shading_options) -> None:
        super().__init__()
        self.method, self.shading, self.eye = method, shading, eye
        self.margin, self.backend, self.side = margin, backend, side
        self.lights = lights
        self.shading_options = shading_options
        self._set_env(env)

    def forward(self, tex: ReliefTexture, frame: ReliefFrame, cam: Camera):
        return render(tex, frame, cam, method=self.method, shading=self.shading, env=self.env,
                      eye=self.eye, lights=self.lights, margin=self.margin,
                      backend=self.backend, side=self.side, **self.shading_options)

    def extra_repr(self) -> str:
        return f"method={self.method!r}, shading={self.shading!r}, eye={self.eye!r}"


class ReliefView(_EnvHolder):
    """A fixed relief and camera as an image-to-image module: ``forward(color)`` renders the
    texel image ``color (B, C, H, W)`` as seen on the relief and returns ``(B, C, h, w)``
    (0 where empty), differentiable in ``color``.

    Holds ``displacement (B, 1, H, W)`` (and optional ``normal``, ``mask``) as buffers, the
    frame and camera, and the :class:`ReliefRenderer` options.
    """

    def __init__(self, displacement: torch.Tensor, frame: ReliefFrame, cam: Camera,
                 normal: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                 method: str = "mesh", shading: str = "color", eye: str = "per_pixel",
                 margin: int | str = "auto", backend: str = "torch",
                 env: CubeMap | None = None, lights=None, **shading_options) -> None:
        super().__init__()
        self.register_buffer("displacement", displacement)
        self.register_buffer("normal", normal)
        self.register_buffer("mask", mask)
        self.frame, self.cam = frame, cam
        self.method, self.shading, self.eye = method, shading, eye
        self.margin, self.backend, self.lights = margin, backend, lights
        self.shading_options = shading_options
        self._set_env(env)

    def forward(self, color: torch.Tensor) -> torch.Tensor:
        tex = ReliefTexture(color, self.displacement, self.normal, self.mask)
        return render(tex, self.frame, self.cam, method=self.method, shading=self.shading,
                      env=self.env, eye=self.eye, lights=self.lights, margin=self.margin,
                      backend=self.backend, **self.shading_options).color


class PrewarpConstants(nn.Module):
    """``forward(frame, camera_center, tex_size)`` = :func:`~reliefops.ops.prewarp.
    prewarp_constants`: ``(B, 3)`` ``k1, k2, k3``."""

    def forward(self, frame: ReliefFrame, camera_center: torch.Tensor, tex_size):
        return _prewarp.prewarp_constants(frame, camera_center, tex_size)


class Prewarp(nn.Module):
    """``forward(displacement, constants)`` = :func:`~reliefops.ops.prewarp.
    prewarp_coordinates`: ``(B, 2, H, W)`` pre-warped ``(u_i, v_i)`` of every texel."""

    def forward(self, displacement: torch.Tensor, constants: torch.Tensor) -> torch.Tensor:
        return _prewarp.prewarp_coordinates(displacement, constants)


class OffsetMapper(nn.Module):
    """``forward(tex, frame, camera_center)`` = :func:`~reliefops.ops.prewarp.offset_map`
    with the held ``method``, ``margin`` and ``side``."""

    def __init__(self, method: str = "mesh", margin: int | str = "auto",
                 side: str = "front") -> None:
        super().__init__()
        self.method, self.margin, self.side = method, margin, side

    def forward(self, tex: ReliefTexture, frame: ReliefFrame, camera_center: torch.Tensor):
        return _prewarp.offset_map(tex, frame, camera_center, method=self.method,
                                   margin=self.margin, side=self.side)


class OffsetFetch(nn.Module):
    """The seed's offset-texture fetch with a held :class:`~reliefops.ops.prewarp.OffsetMap`:
    ``forward(image)`` = :func:`~reliefops.ops.fetch.fetch_offset` ``(B, C, Ho, Wo)``."""

    def __init__(self, offset_map: _prewarp.OffsetMap, backend: str = "torch") -> None:
        super().__init__()
        self.offset_map, self.backend = offset_map, backend

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return _fetch.fetch_offset(image, self.offset_map, self.backend)


class TexelSampler(nn.Module):
    """Bilinear, border-clamped fetch at held absolute texel ``coords (B, 2, h, w)`` (``u``
    first): ``forward(image)`` = :func:`~reliefops.ops.fetch.sample_texels`; e.g. re-sample
    any texel image through a render's ``coords``."""

    def __init__(self, coords: torch.Tensor, backend: str = "torch") -> None:
        super().__init__()
        self.register_buffer("coords", coords)
        self.backend = backend

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return _fetch.sample_texels(image, self.coords, self.backend)


class NormalMapDecoder(nn.Module):
    """``forward(rgb)`` = :func:`~reliefops.ops.shading.decode_normal_map`: colours in
    ``[0, 1]`` -> unit tangent-frame normals."""

    def __init__(self, convention: str = "opengl") -> None:
        super().__init__()
        self.convention = convention

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return _shading.decode_normal_map(rgb, self.convention)


class Shade(_EnvHolder):
    """``forward(surface)`` = :func:`~reliefops.ops.shading.shade` of a
    :class:`~reliefops.ops.shading.SurfaceSample` with the held shading, lights, env and
    options."""

    def __init__(self, shading: str = "lambert", lights=None, env: CubeMap | None = None,
                 eye: str = "per_pixel", **options) -> None:
        super().__init__()
        self.shading, self.lights, self.eye, self.options = shading, lights, eye, options
        self._set_env(env)

    def forward(self, surface: _shading.SurfaceSample) -> torch.Tensor:
        return _shading.shade(self.shading, surface, lights=self.lights, env=self.env,
                              eye=self.eye, **self.options)


class CubeMapSampler(nn.Module):
    """``forward(directions (B, 3, h, w))`` = :func:`~reliefops.ops.cubemap.sample_cubemap`
    of the held faces ``(B, 6, C, S, S)``; ``learnable=True`` makes them an
    :class:`~torch.nn.Parameter` (fit an environment by gradient descent)."""

    def __init__(self, env: CubeMap | torch.Tensor, learnable: bool = False) -> None:
        super().__init__()
        faces = env.faces if isinstance(env, CubeMap) else _cubemap.check_faces(
            "CubeMapSampler", "env", env)
        if learnable:
            self.faces = nn.Parameter(faces.detach().clone())
        else:
            self.register_buffer("faces", faces)

    def forward(self, directions: torch.Tensor) -> torch.Tensor:
        return _cubemap.sample_cubemap(self.faces, directions)


class Reflect(nn.Module):
    """``forward(incident, normal)`` = :func:`~reliefops.ops.cubemap.reflect`:
    ``R = I - 2 (N . I) N`` over dim 1."""

    def forward(self, incident: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        return _cubemap.reflect(incident, normal)


class Composite(nn.Module):
    """``forward(result, scene_color, scene_depth)`` = :func:`~reliefops.ops.depth.
    composite`: per-pixel z-test of a relief render against a polygon scene."""

    def forward(self, result, scene_color: torch.Tensor, scene_depth: torch.Tensor):
        return _depth.composite(result, scene_color, scene_depth)


class WindowDepth(nn.Module):
    """``forward(z)`` = :func:`~reliefops.ops.depth.window_depth` with held ``near``, ``far``
    (OpenGL-style ``[0, 1]`` depth of camera ``z``)."""

    def __init__(self, near: float, far: float) -> None:
        super().__init__()
        self.near, self.far = near, far

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return _depth.window_depth(z, self.near, self.far)
