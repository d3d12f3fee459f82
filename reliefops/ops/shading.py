"""Normals and lighting of the relief's visible points: normal maps, Lambert, Blinn-Phong,
self-shadowing and cube-map reflection mapping.

Convention:
    Normal maps are ``(B, 3, H, W)`` tangent-frame vectors: x along ``u_axis``, y along
    ``v_axis``, z along ``height`` (docs/conventions.md); files store ``rgb = 0.5 n + 0.5``.  World
    normals are unit vectors on the ``height`` side.  A :class:`DirectionalLight`'s
    ``direction`` points from the surface toward the light.  Reflection follows GLSL,
    ``R = I - 2 (N . I) N`` with ``I`` the unit incident direction from the eye to the
    surface.  All images are ``(B, C, h, w)``; batch 1 broadcasts against N.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops._cache import TensorCache
from reliefops.ops.cubemap import (
    ENV_FILTERS,
    glossy_footprint,
    glossy_is_prefiltered,
    prefilter_cubemap,
    reflect,
    sample_cubemap,
    sample_cubemap_filtered,
    sample_cubemap_lod,
)
from reliefops.types import CubeMap, DirectionalLight, PointLight, ReliefFrame, ReliefTexture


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


__all__ = [
    "SurfaceSample",
    "SHADINGS",
    "EYE_MODES",
    "ENV_FILTERS",
    "tangent_to_world",
    "normals_from_displacement",
    "texel_normals",
    "decode_normal_map",
    "encode_normal_map",
    "light_vectors",
    "lambert",
    "blinn_phong",
    "schlick_fresnel",
    "frame_light_direction",
    "self_shadow",
    "incident_directions",
    "environment_lookup",
    "reflection_shading",
    "shade",
    "SHADING_OPTIONS",
    "check_lookup_options",
    "check_shading_options",
]

SHADINGS = ("lambert", "phong", "reflect")
EYE_MODES = ("per_pixel", "constant")
NORMAL_MAP_CONVENTIONS = ("opengl", "directx")


# -- helpers ----------------------------------------------------------------------------------

def _normalize(vectors: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Unit vectors along ``dim``; zero vectors stay zero with zero gradient (no NaN).

    Written with ``rsqrt`` of the clamped squared norm times a 0/1 factor: differentiating
    ``norm`` at 0 gives NaN (which a later ``where`` would not mask, 0 * NaN = NaN), and both
    ``Tensor.norm`` over dim 1 and ``torch.where`` are an order of magnitude slower on CPU
    than these elementwise products.
    """
    squared = (vectors * vectors).sum(dim, keepdim=True)
    nonzero = (squared > 0).to(vectors.dtype)
    inverse = torch.rsqrt(squared.clamp_min(torch.finfo(vectors.dtype).tiny)) * nonzero
    return vectors * inverse


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(1, keepdim=True)


def _as_image_vectors(vectors: torch.Tensor) -> torch.Tensor:
    """``(B, 3)`` -> ``(B, 3, 1, 1)``; images pass through."""
    return vectors[:, :, None, None] if vectors.ndim == 2 else vectors


def _frame_axes(frame: ReliefFrame, dtype, device):
    """Unit tangent frame ``(T, B, N)`` ``(B, 3)`` each: along ``u_axis``, ``v_axis``,
    ``height``."""
    return tuple(_normalize(getattr(frame, name).to(dtype=dtype, device=device), dim=-1)
                 for name in ("u_axis", "v_axis", "height"))


def _check_frame(op: str, frame) -> ReliefFrame:
    if not isinstance(frame, ReliefFrame):
        V.fail(op, "frame", "a reliefops.ReliefFrame", type(frame).__name__, None,
               V.ReliefTypeError)
    return frame


def _color_term(op: str, arg: str, value, channels: int, dtype, device) -> torch.Tensor:
    """A float, a ``(C,)`` or a ``(B, C)`` colour as a ``(B|1, C, 1, 1)`` tensor."""
    if isinstance(value, bool) or value is None:
        V.fail(op, arg, "a float or a (C,) / (B, C) tensor", repr(value), kind=V.ReliefTypeError)
    if not isinstance(value, torch.Tensor):
        try:
            value = float(value)
        except (TypeError, ValueError):
            V.fail(op, arg, "a float or a (C,) / (B, C) tensor", repr(value),
                   kind=V.ReliefTypeError)
        return torch.full((1, 1, 1, 1), value, dtype=dtype, device=device)
    if value.ndim == 0:
        return value.to(dtype=dtype, device=device).reshape(1, 1, 1, 1)
    if value.ndim == 1:
        value = value[None]
    if value.ndim != 2 or value.shape[1] not in (1, channels):
        V.fail(op, arg, f"a float or a ({channels},) / (B, {channels}) tensor",
               f"shape {tuple(value.shape)}")
    return value.to(dtype=dtype, device=device)[:, :, None, None]


# -- normals ----------------------------------------------------------------------------------

def tangent_to_world(normal_tangent: torch.Tensor, frame: ReliefFrame) -> torch.Tensor:
    """Tangent-frame normals of a normal map -> world-space unit normals.

    Args:
        normal_tangent: ``(B, 3, H, W)`` normals in the texture's tangent frame: x along
            ``u_axis``, y along ``v_axis``, z along ``height``.
        frame: the texture's :class:`ReliefFrame` (batch ``B`` or 1).

    Returns:
        ``(B, 3, H, W)`` world unit normals
        ``n = normalize(x T + y B + z N)`` with ``T, B, N`` the unit ``u_axis``, ``v_axis``,
        ``height`` directions.

    Edge cases:
        Non-unit tangent normals are normalised (only their direction counts); zero vectors
        give zero normals and no gradient.  For a skewed frame (axes not orthogonal) the
        combination uses the unit axes as given.

    Example:
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([2., 0, 0]),
        ...                     torch.tensor([0., 2, 0]), torch.tensor([0., 0, -0.5]))
        >>> up = torch.tensor([0., 0, 1]).view(1, 3, 1, 1)
        >>> tangent_to_world(up, frame).flatten().tolist()
        [0.0, 0.0, -1.0]
    """
    op = "tangent_to_world"
    normal_tangent = V.check_image(op, "normal_tangent", normal_tangent, channels=3)
    frame = _check_frame(op, frame)
    V.check_batch(op, {"normal_tangent": normal_tangent.shape[0], "frame": frame.batch})
    T, Bt, N = _frame_axes(frame, normal_tangent.dtype, normal_tangent.device)
    x, y, z = normal_tangent[:, 0:1], normal_tangent[:, 1:2], normal_tangent[:, 2:3]
    world = (x * T[:, :, None, None] + y * Bt[:, :, None, None] + z * N[:, :, None, None])
    return _normalize(world)


def normals_from_displacement(displacement: torch.Tensor, frame: ReliefFrame) -> torch.Tensor:
    """World-space unit normals of the height field, from the displacement's gradient.

    Args:
        displacement: ``(B, 1, H, W)`` in ``[0, 1]`` (fraction of ``frame.height``).
        frame: the texture's :class:`ReliefFrame` (batch ``B`` or 1).

    Returns:
        ``(B, 3, H, W)`` world unit normals on the ``height`` side.

    Convention:
        The surface is ``X(u, v) = origin + (u / W) u_axis + (v / H) v_axis + d(u, v) height``
        with ``(u, v)`` in texels, so with ``a = u_axis / W``, ``b = v_axis / H``,
        ``f = height``: ``n ~ (a + d_u f) x (b + d_v f)``, turned to the side of ``f``.  The
        frame's texel spacing and height scale enter through ``a, b, f`` (world units).
        ``d_u``, ``d_v`` are central differences per texel,
        ``d_u[i, j] = (d[i, j+1] - d[i, j-1]) / 2``, with replicated borders (half the
        one-sided difference at the border texels), i.e. ``kornia.filters.spatial_gradient``
        with ``mode="diff"``.

    Example:
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([1., 0, 0]),
        ...                     torch.tensor([0., 1, 0]), torch.tensor([0., 0, 1.]))
        >>> ramp = torch.arange(4.).view(1, 1, 1, 4).expand(1, 1, 4, 4) / 4
        >>> n = normals_from_displacement(ramp, frame)[0, :, 1, 1]   # slope dz/dx = 1
        >>> [round(c, 4) for c in n.tolist()]
        [-0.7071, 0.0, 0.7071]
    """
    op = "normals_from_displacement"
    displacement = V.check_image(op, "displacement", displacement, channels=1)
    frame = _check_frame(op, frame)
    batch = V.check_batch(op, {"displacement": displacement.shape[0], "frame": frame.batch})
    H, W = displacement.shape[-2:]
    dtype, device = displacement.dtype, displacement.device
    frame = frame.expand(batch).to(dtype=dtype, device=device)
    a = frame.u_axis / W
    b = frame.v_axis / H
    f = frame.height
    padded = F.pad(displacement, (1, 1, 1, 1), mode="replicate")
    d_u = 0.5 * (padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2])
    d_v = 0.5 * (padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1])
    a_x_b = torch.cross(a, b, dim=-1)
    a_x_f = torch.cross(a, f, dim=-1)
    f_x_b = torch.cross(f, b, dim=-1)
    side = torch.sign((a_x_b * f).sum(-1, keepdim=True))  # never 0: ReliefFrame checks
    normal = (a_x_b * side)[:, :, None, None] + d_v * (a_x_f * side)[:, :, None, None] \
        + d_u * (f_x_b * side)[:, :, None, None]
    return _normalize(normal)


def _value_key(t: torch.Tensor) -> tuple:
    """A small tensor's value as a cache key: its shape and bytes on the CPU (one call, where
    ``tolist`` took a few torch ops), its values as a tuple elsewhere."""
    if t.device.type == "cpu":
        return (tuple(t.shape), t.dtype, t.detach().numpy().tobytes())
    return tuple(t.detach().cpu().reshape(-1).tolist())


def texel_normals(tex, frame: ReliefFrame) -> torch.Tensor:
    """Per-texel world unit normals of a relief texture: its normal map turned into world
    space (:func:`tangent_to_world`), or, without one, the displacement's gradient
    (:func:`normals_from_displacement`).

    When no gradient is needed the result is cached (a few entries, keyed by the map's
    identity and in-place version and by the frame's values), so rendering one texture from
    many cameras converts its normals once.  Treat the returned tensor as read-only.

    Args:
        tex: :class:`reliefops.ReliefTexture`.
        frame: its :class:`ReliefFrame`.

    Returns:
        ``(B, 3, H, W)`` world unit normals, ``B`` the broadcast batch of ``tex`` and ``frame``.

    Example:
        >>> from reliefops.types import ReliefTexture
        >>> tex = ReliefTexture(torch.rand(1, 3, 4, 4), torch.zeros(1, 1, 4, 4))
        >>> frame = ReliefFrame.from_quad([0., 0, 0], (1., 1.))
        >>> texel_normals(tex, frame)[0, :, 0, 0].tolist()
        [0.0, 0.0, -1.0]
    """
    if not isinstance(tex, ReliefTexture):
        V.fail("texel_normals", "tex", "a reliefops.ReliefTexture", type(tex).__name__, None,
               V.ReliefTypeError)
    frame = _check_frame("texel_normals", frame)
    source = tex.normal if tex.normal is not None else tex.displacement
    tensors = (source, frame.u_axis, frame.v_axis, frame.height)
    cacheable = not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))
    if cacheable:
        # A static texture seen by many cameras (the seed's case) converts its normals once.
        # The key: the map by identity and in-place version, the (tiny) frame by value.
        key = (source.dtype, str(source.device), tuple(_value_key(t) for t in tensors[1:]))
        hit = _NORMALS_CACHE.get(source, key)
        if hit is not None:
            return hit
    if tex.normal is not None:
        normals = tangent_to_world(tex.normal, frame)
    else:
        normals = normals_from_displacement(tex.displacement, frame)
    if cacheable:
        _NORMALS_CACHE.put(source, normals, key)
    return normals


_NORMALS_CACHE = TensorCache(4)


def decode_normal_map(rgb: torch.Tensor, convention: str = "opengl") -> torch.Tensor:
    """Normal-map colours -> unit tangent-frame normals.

    Args:
        rgb: ``(B, 3, H, W)`` float colours in ``[0, 1]`` (8-bit files: divide by 255).
        convention: ``"opengl"`` (default): ``n = 2 rgb - 1``, green is the component along
            ``+v_axis`` (the file convention of docs/conventions.md, ``rgb = 0.5 n + 0.5``);
            ``"directx"``: the green channel stores the opposite sign, so it is negated.

    Returns:
        ``(B, 3, H, W)`` unit normals (renormalised, since quantised colours are not exactly
        unit; a colour decoding to the zero vector gives a zero normal).

    Example:
        >>> decode_normal_map(torch.tensor([0.5, 0.5, 1.0]).view(1, 3, 1, 1)).flatten().tolist()
        [0.0, 0.0, 1.0]
    """
    op = "decode_normal_map"
    rgb = V.check_image(op, "rgb", rgb, channels=3)
    V.check_choice(op, "convention", convention, NORMAL_MAP_CONVENTIONS)
    return _normalize(_green_convention(2 * rgb - 1, convention))


def encode_normal_map(normal: torch.Tensor, convention: str = "opengl") -> torch.Tensor:
    """Tangent-frame normals -> normal-map colours ``rgb = 0.5 n + 0.5`` in ``[0, 1]``
    (inverse of :func:`decode_normal_map`; normals are normalised first, ``"directx"``
    negates green).

    Example:
        >>> encode_normal_map(torch.tensor([0., 0, 1]).view(1, 3, 1, 1)).flatten().tolist()
        [0.5, 0.5, 1.0]
    """
    op = "encode_normal_map"
    normal = V.check_image(op, "normal", normal, channels=3)
    V.check_choice(op, "convention", convention, NORMAL_MAP_CONVENTIONS)
    normal = _green_convention(_normalize(normal), convention)
    return (0.5 * normal + 0.5).clamp(0.0, 1.0)


def _green_convention(normal: torch.Tensor, convention: str) -> torch.Tensor:
    """``"directx"`` stores green with the opposite sign of ``"opengl"``: the same flip
    decodes and encodes."""
    if convention == "directx":
        return normal * normal.new_tensor([1.0, -1.0, 1.0]).view(1, 3, 1, 1)
    return normal


# -- lights -----------------------------------------------------------------------------------

def _light_list(op: str, lights, batch: int) -> list:
    if lights is None:
        return []
    if isinstance(lights, (DirectionalLight, PointLight)):
        lights = [lights]
    if not isinstance(lights, (list, tuple)):
        V.fail(op, "lights", "a DirectionalLight, a PointLight or a list of them",
               type(lights).__name__, None, V.ReliefTypeError)
    for k, light in enumerate(lights):
        if not isinstance(light, (DirectionalLight, PointLight)):
            V.fail(op, f"lights[{k}]", "a reliefops.DirectionalLight or PointLight",
                   type(light).__name__, "build one with ro.DirectionalLight(direction, color)",
                   V.ReliefTypeError)
        first = light.direction if isinstance(light, DirectionalLight) else light.position
        name = "direction" if isinstance(light, DirectionalLight) else "position"
        for field, value in ((name, first), ("color", light.color)):
            if value.ndim != 2 or value.shape[-1] != 3:
                V.fail(op, f"lights[{k}].{field}", "of shape (B, 3) or (3,)",
                       f"shape {tuple(value.shape)}")
            if value.shape[0] not in (1, batch):
                V.fail(op, f"lights[{k}].{field}", f"of batch 1 or {batch} (the surface's)",
                       f"shape {tuple(value.shape)}")
    return list(lights)


def light_vectors(light, position: torch.Tensor | None, dtype, device):
    """Unit direction toward a light and its radiance at the surface.

    Args:
        light: :class:`DirectionalLight` or :class:`PointLight`.
        position: ``(B, 3, h, w)`` world surface points (needed by point lights only).

    Returns:
        ``(L, radiance)``: ``L`` ``(B, 3, 1, 1)`` (directional) or ``(B, 3, h, w)`` (point)
        unit vectors from the surface toward the light; ``radiance`` ``(B, 3, 1, 1)`` or
        ``(B, 3, h, w)``: the light's colour, for point lights divided by
        ``1 + attenuation * distance^2``.  A surface point exactly at a point light gets
        ``L = 0`` (no light).
    """
    if isinstance(light, DirectionalLight):
        direction = light.direction.to(dtype=dtype, device=device)
        return (_normalize(direction, dim=-1)[:, :, None, None],
                light.color.to(dtype=dtype, device=device)[:, :, None, None])
    if position is None:
        V.fail("light_vectors", "position", "given for a PointLight (world surface points)",
               "None")
    to_light = light.position.to(dtype=dtype, device=device)[:, :, None, None] - position
    radiance = light.color.to(dtype=dtype, device=device)[:, :, None, None]
    if float(light.attenuation) > 0:
        radiance = radiance / (1 + float(light.attenuation) * _dot(to_light, to_light))
    return _normalize(to_light), radiance


def _check_albedo_lit(op: str, albedo: torch.Tensor) -> None:
    if albedo.shape[1] != 3:
        V.fail(op, "albedo", "an RGB image (B, 3, h, w): light colours are RGB",
               f"shape {tuple(albedo.shape)}", "shade the RGB channels and append alpha after")


def _check_visibility(op, visibility, count):
    if visibility is None:
        return [None] * count
    if isinstance(visibility, torch.Tensor):
        visibility = [visibility]
    if len(visibility) != count:
        V.fail(op, "visibility", f"a list of {count} (one per light) (B, 1, h, w) tensors or None",
               f"{len(visibility)} entries")
    return list(visibility)


def lambert(albedo: torch.Tensor, normal: torch.Tensor, lights, *,
            position: torch.Tensor | None = None, ambient=0.0,
            visibility=None) -> torch.Tensor:
    """Lambert (diffuse) shading: ``albedo * (ambient + sum_l color_l max(0, N . L_l) vis_l)``.

    Args:
        albedo: ``(B, 3, h, w)`` surface colour.
        normal: ``(B, 3, h, w)`` world unit normals.
        lights: one light or a list (:class:`DirectionalLight`, :class:`PointLight`).
        position: ``(B, 3, h, w)`` world points (point lights need them).
        ambient: float or ``(3,)`` / ``(B, 3)`` ambient colour.
        visibility: optional list (one per light) of ``(B, 1, h, w)`` shadow factors.

    Returns:
        ``(B, 3, h, w)``; with one :class:`DirectionalLight` and no ambient exactly
        ``albedo * color * max(0, N . direction / |direction|)``.

    Example:
        >>> sun = DirectionalLight(torch.tensor([0., 0, 1]), torch.tensor([1., 1, 1]))
        >>> n = torch.tensor([0., 0.6, 0.8]).view(1, 3, 1, 1)
        >>> lambert(torch.ones(1, 3, 1, 1), n, sun).flatten().tolist()
        [0.800000011920929, 0.800000011920929, 0.800000011920929]
    """
    op = "lambert"
    albedo = V.check_image(op, "albedo", albedo)
    normal = V.check_image(op, "normal", normal, channels=3)
    _check_albedo_lit(op, albedo)
    batch = V.check_batch(op, {"albedo": albedo.shape[0], "normal": normal.shape[0]})
    lights = _light_list(op, lights, batch)
    visibility = _check_visibility(op, visibility, len(lights))
    dtype, device = albedo.dtype, albedo.device
    irradiance = _color_term(op, "ambient", ambient, 3, dtype, device)
    for light, vis in zip(lights, visibility, strict=True):
        L, radiance = light_vectors(light, position, dtype, device)
        term = radiance * _dot(normal, L).clamp_min(0)
        irradiance = irradiance + (term if vis is None else term * vis)
    return albedo * irradiance


def blinn_phong(albedo: torch.Tensor, normal: torch.Tensor, lights, view: torch.Tensor, *,
                position: torch.Tensor | None = None, ambient=0.0, specular=0.5,
                shininess: float = 32.0, visibility=None) -> torch.Tensor:
    """Blinn-Phong shading.

    ``albedo * (ambient + sum_l c_l max(0, N.L_l) vis_l)
    + specular * sum_l c_l max(0, N.H_l)^shininess [N.L_l > 0] vis_l``
    with ``H_l = normalize(L_l + V)``.

    Args:
        albedo: ``(B, 3, h, w)``.
        normal: ``(B, 3, h, w)`` world unit normals.
        lights: one light or a list.
        view: ``(B, 3, h, w)`` or ``(B, 3)`` unit directions from the surface toward the eye.
        position: world points (point lights).
        ambient: float or RGB ambient colour.
        specular: float or RGB specular colour (not multiplied by the albedo).
        shininess: Blinn-Phong exponent, ``> 0``.
        visibility: optional per-light ``(B, 1, h, w)`` shadow factors.

    Returns:
        ``(B, 3, h, w)``.

    Example:
        >>> sun = DirectionalLight(torch.tensor([0., 0, 1]), torch.tensor([1., 1, 1]))
        >>> n = torch.tensor([0., 0, 1.]).view(1, 3, 1, 1)
        >>> blinn_phong(torch.zeros(1, 3, 1, 1), n, sun, torch.tensor([[0., 0, 1]])).flatten()
        tensor([0.5000, 0.5000, 0.5000])
    """
    op = "blinn_phong"
    albedo = V.check_image(op, "albedo", albedo)
    normal = V.check_image(op, "normal", normal, channels=3)
    _check_albedo_lit(op, albedo)
    view = V.check_tensor(op, "view", view)
    if view.ndim not in (2, 4) or view.shape[1] != 3:
        V.fail(op, "view", "of shape (B, 3, h, w) or (B, 3)", f"shape {tuple(view.shape)}")
    batch = V.check_batch(op, {"albedo": albedo.shape[0], "normal": normal.shape[0],
                               "view": view.shape[0]})
    try:
        shininess = float(shininess)
    except (TypeError, ValueError):
        V.fail(op, "shininess", "a positive float", repr(shininess), kind=V.ReliefTypeError)
    if not shininess > 0:
        V.fail(op, "shininess", "a positive float (the Blinn-Phong exponent)", repr(shininess))
    lights = _light_list(op, lights, batch)
    visibility = _check_visibility(op, visibility, len(lights))
    dtype, device = albedo.dtype, albedo.device
    view = _normalize(_as_image_vectors(view.to(dtype=dtype, device=device)))
    spec_color = _color_term(op, "specular", specular, 3, dtype, device)
    irradiance = _color_term(op, "ambient", ambient, 3, dtype, device)
    highlight = torch.zeros((), dtype=dtype, device=device)
    for light, vis in zip(lights, visibility, strict=True):
        L, radiance = light_vectors(light, position, dtype, device)
        n_dot_l = _dot(normal, L)
        diffuse = radiance * n_dot_l.clamp_min(0)
        half = _normalize(L + view)
        n_dot_h = _dot(normal, half)
        lit = (n_dot_l > 0) & (n_dot_h > 0)
        # pow only where the base is positive: d/dx x^s is infinite at 0 for s < 1.
        base = torch.where(lit, n_dot_h, torch.ones_like(n_dot_h))
        spec = torch.where(lit, base ** shininess, torch.zeros_like(n_dot_h)) * radiance
        if vis is not None:
            diffuse, spec = diffuse * vis, spec * vis
        irradiance = irradiance + diffuse
        highlight = highlight + spec
    return albedo * irradiance + spec_color * highlight


def schlick_fresnel(cos_theta: torch.Tensor, f0) -> torch.Tensor:
    """Schlick's Fresnel approximation ``F = F0 + (1 - F0) (1 - cos theta)^5``, with
    ``cos theta`` clamped to ``[0, 1]`` (``F0``: reflectance at normal incidence)."""
    return f0 + (1 - f0) * (1 - cos_theta.clamp(0.0, 1.0)) ** 5


# -- self-shadowing ---------------------------------------------------------------------------

def frame_light_direction(direction: torch.Tensor, frame: ReliefFrame,
                          tex_size: tuple[int, int]) -> torch.Tensor:
    """A world direction written in frame coordinates ``(du, dv, dd)`` (texels, texels,
    fraction of ``height``): ``direction = du a + dv b + dd f`` with ``a = u_axis / W``,
    ``b = v_axis / H``, ``f = height``.  ``(B, 3)`` in, ``(B, 3)`` out."""
    H, W = tex_size
    M = torch.stack([frame.u_axis / W, frame.v_axis / H, frame.height], dim=-1)
    return torch.linalg.solve(M, direction.to(M.dtype)[..., None])[..., 0]


def _sample_height(displacement: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """Bilinear border-clamped ``D(u, v)`` of ``(B, 1, H, W)`` at texel coords ``(B, n, m)``."""
    H, W = displacement.shape[-2:]
    grid = torch.stack([u * (2.0 / W) - 1, v * (2.0 / H) - 1], dim=-1)
    return F.grid_sample(displacement, grid, mode="bilinear", padding_mode="border",
                         align_corners=False)[:, 0]


def self_shadow(displacement: torch.Tensor, frame: ReliefFrame, coords: torch.Tensor,
                direction: torch.Tensor, *, surface_height: torch.Tensor | None = None,
                steps: int | None = None, max_steps: int = 256,
                bias: float = 1e-3) -> torch.Tensor:
    """Visibility of a directional light from points on the height field (hard shadows).

    Args:
        displacement: ``(B, 1, H, W)`` the texture's displacement.
        frame: its :class:`ReliefFrame` (batch ``B`` or 1).
        coords: ``(B, 2, h, w)`` texel ``(u, v)`` of the shaded points (u first), NaN where
            there is no surface.
        direction: ``(B, 3)`` world direction toward the light (any length).
        surface_height: optional ``(B, 1, h, w)`` displacement at the points; default: the
            bilinear height field at ``coords``.
        steps: samples along each ray; default: two per texel of the longest ray's path
            across the texture, capped at ``max_steps`` (so shadow edges are within about
            half a texel; a capped, very long path is coarser).
        bias: a sample occludes when the surface is more than ``bias`` (fraction of
            ``height``) above the ray, which keeps smooth surfaces from shadowing themselves.

    Returns:
        ``(B, 1, h, w)`` visibility: 1 lit, 0 in shadow (1 where ``coords`` is NaN).

    Convention:
        In frame coordinates the shadow ray is ``(u, v, d0) + s (du, dv, dd)``
        (:func:`frame_light_direction`); it is sampled at ``steps`` evenly spaced points from
        the point up to where it leaves the relief volume (``d = 1``) or, for a light below
        the base plane's horizon (``dd <= 0``), where it reaches ``d = 0``, clipped to the
        texture ``[0, W] x [0, H]`` (outside it there is no relief, so nothing occludes).
        The height field is the bilinear, border-clamped one of the renderer.  Vectorised
        over pixels; the loop runs over chunks of steps.  Not differentiable (a hard test).

    Example:
        >>> disp = torch.zeros(1, 1, 8, 8); disp[..., :4] = 1.0   # a wall at u = 4
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([1., 0, 0]),
        ...                     torch.tensor([0., 1, 0]), torch.tensor([0., 0, 0.25]))
        >>> coords = torch.tensor([[[[5.0, 7.5]], [[4.0, 4.0]]]])  # two floor points
        >>> sun = torch.tensor([[-1.0, 0.0, 0.5]])                  # low, from -u
        >>> self_shadow(disp, frame, coords, sun).flatten().tolist()
        [0.0, 1.0]
    """
    op = "self_shadow"
    displacement = V.check_image(op, "displacement", displacement, channels=1)
    frame = _check_frame(op, frame)
    coords = V.check_image(op, "coords", coords, channels=2)
    direction = V.check_vec3(op, "direction", direction)
    batch = V.check_batch(op, {"displacement": displacement.shape[0], "frame": frame.batch,
                               "coords": coords.shape[0], "direction": direction.shape[0]})
    dtype, device = coords.dtype, coords.device
    H, W = displacement.shape[-2:]
    displacement = V.broadcast_batch(displacement.to(dtype), batch)
    frame = frame.expand(batch).to(dtype=dtype, device=device)
    delta = frame_light_direction(V.broadcast_batch(direction, batch).to(dtype), frame, (H, W))
    du, dv, dd = (delta[:, k, None, None] for k in range(3))
    present = torch.isfinite(coords).all(dim=1)
    u0 = torch.where(present, coords[:, 0], torch.zeros_like(coords[:, 0]))
    v0 = torch.where(present, coords[:, 1], torch.zeros_like(coords[:, 1]))
    if surface_height is None:
        d0 = _sample_height(displacement, u0, v0)
    else:
        d0 = V.check_image(op, "surface_height", surface_height, channels=1)[:, 0].to(dtype)
        d0 = torch.where(present, V.broadcast_batch(d0, batch), torch.zeros_like(d0))
    # Ray parameter where the ray leaves the slab 0 <= d <= 1 (upward: d = 1; downward: the
    # base, beyond which it is under every surface) and where it leaves the texture.
    safe_dd = torch.where(dd != 0, dd, torch.ones_like(dd))
    s_slab = torch.where(dd > 0, (1 - d0) / safe_dd,
                         torch.where(dd < 0, -d0 / safe_dd, torch.full_like(d0, math.inf)))

    def exit_param(origin, speed, size):
        safe = torch.where(speed != 0, speed, torch.ones_like(speed))
        out = torch.where(speed > 0, (size - origin) / safe, -origin / safe)
        return torch.where(speed != 0, out, torch.full_like(origin, math.inf))

    s_end = torch.minimum(s_slab, torch.minimum(exit_param(u0, du, W), exit_param(v0, dv, H)))
    s_end = torch.where(torch.isfinite(s_end), s_end.clamp_min(0), torch.zeros_like(s_end))
    speed = torch.sqrt(du * du + dv * dv)
    if steps is None:
        longest = float((s_end * speed).amax()) if s_end.numel() else 0.0
        # Two samples per texel: the bilinear surface's corners are then never stepped over
        # by more than half a texel.
        steps = int(min(max_steps, max(8, math.ceil(2 * longest))))
    steps = max(1, int(steps))
    occluded = torch.zeros_like(d0, dtype=torch.bool)
    chunk = 16
    for start in range(1, steps + 1, chunk):  # chunks of steps; every pixel at once
        k = torch.arange(start, min(start + chunk, steps + 1), dtype=dtype, device=device)
        s = s_end[:, None] * (k / steps).view(1, -1, 1, 1)       # (B, k, h, w)
        u = u0[:, None] + s * du[:, None]
        v = v0[:, None] + s * dv[:, None]
        ray_d = d0[:, None] + s * dd[:, None]
        surf = _sample_height(displacement, u.flatten(1, 2), v.flatten(1, 2))
        surf = surf.reshape(u.shape)
        occluded |= ((surf - ray_d) > bias).any(dim=1)
    visible = (~occluded | ~present).to(dtype)
    return visible[:, None]


# -- reflection -------------------------------------------------------------------------------

def incident_directions(surface: SurfaceSample, eye: str = "per_pixel") -> torch.Tensor:
    """Unit incident directions ``I`` (from the eye toward the surface).

    ``eye="per_pixel"``: ``I = normalize(position - camera_center)`` ``(B, 3, h, w)``;
    ``eye="constant"``: the camera's viewing axis ``normalize(view_axis)`` ``(B, 3, 1, 1)``
    for the whole image (the seed's DOT_PRODUCT_CONST_EYE_REFLECT_CUBE_MAP).
    """
    V.check_choice("incident_directions", "eye", eye, EYE_MODES)
    if eye == "constant":
        return _normalize(surface.view_axis.to(surface.normal.dtype), dim=-1)[:, :, None, None]
    center = surface.camera_center.to(surface.position.dtype)[:, :, None, None]
    return _normalize(surface.position - center)


def environment_lookup(faces: torch.Tensor, R: torch.Tensor, valid: torch.Tensor | None,
                       env_filter: str = "mip", roughness: float = 0.0,
                       env_lod_bias: float = 0.0) -> torch.Tensor:
    """The environment seen along an image of reflected directions ``R`` ``(B, 3, h, w)``:
    what :func:`reflection_shading` (and render's compiled reflection) look up.

    * ``env_filter="point"``: one bilinear lookup at ``R``; ``"mip"``: filtered over each
      pixel's footprint (:func:`reliefops.ops.cubemap.sample_cubemap_filtered`).
    * ``roughness > 0``: a lobe at least one texel of a 32-texel face wide (roughness >=
      about 0.07) reads the exact Phong prefilter
      (:func:`reliefops.ops.cubemap.prefilter_cubemap`); a narrower one reads the pyramid
      with the footprint raised to the lobe's width
      (:func:`reliefops.ops.cubemap.glossy_footprint`), an approximation of the lobe by
      the pyramid's filter.
    """
    floor = 0.0
    if roughness > 0:
        if glossy_is_prefiltered(roughness):
            faces = prefilter_cubemap(faces, roughness)
        else:
            floor = glossy_footprint(roughness, faces.shape[-1])
    if env_filter == "point":
        if floor == 0:
            return sample_cubemap(faces, R)
        lod = torch.full((R.shape[0], *R.shape[2:]), math.log2(floor), dtype=faces.dtype,
                         device=faces.device)
        return sample_cubemap_lod(faces, R, lod)
    return sample_cubemap_filtered(faces, R, valid, env_lod_bias, min_footprint=floor)


def reflection_shading(albedo: torch.Tensor, normal: torch.Tensor, incident: torch.Tensor,
                       env, *, reflectivity=1.0, fresnel=None,
                       base: torch.Tensor | None = None, env_filter: str = "mip",
                       roughness: float = 0.0, env_lod_bias: float = 0.0,
                       valid: torch.Tensor | None = None) -> torch.Tensor:
    """Cube-map reflection: ``w env(R) + (1 - w) base``, ``R = I - 2 (N . I) N``.

    Args:
        albedo: ``(B, C, h, w)``.
        normal: ``(B, 3, h, w)`` world unit normals.
        incident: ``(B, 3, h, w)`` or ``(B, 3, 1, 1)`` unit directions from the eye.
        env: :class:`reliefops.CubeMap`.
        reflectivity: float in ``[0, 1]`` or a tensor broadcasting to ``(B, 1, h, w)``.
        fresnel: None, or ``F0`` (float in ``[0, 1]``): then ``w = reflectivity *
            schlick_fresnel(-N . I, F0)``.
        base: the non-reflected colour (default ``albedo``; :func:`shade` passes the lit
            albedo when lights are given).
        env_filter: ``"mip"`` (default): each pixel's lookup is filtered over the footprint
            of ``R`` across the pixel (trilinear on the cube map's seamless mip pyramid,
            :func:`reliefops.ops.cubemap.sample_cubemap_filtered`); ``"point"``: the
            bilinear lookup at ``R`` alone.
        roughness: in ``[0, 1]``; above 0 the environment is seen through the Phong lobe
            of that roughness: glossy reflections (see :func:`environment_lookup`).
        env_lod_bias: added to the filtered lookup's level of detail.
        valid: ``(B, 1, h, w)`` bool, the pixels that hold a surface (the footprint's
            differences are taken between valid neighbours only).

    Returns:
        ``(B, C, h, w)``; with ``w == 1`` (the default mirror) exactly ``env(R)``.
    """
    R = reflect(incident.expand_as(normal) if incident.shape[-1] == 1 else incident, normal)
    mirrored = environment_lookup(env.faces, R, valid, env_filter, roughness, env_lod_bias)
    base = albedo if base is None else base
    if fresnel is None and not isinstance(reflectivity, torch.Tensor) and reflectivity == 1:
        return mirrored
    if mirrored.shape[1] != base.shape[1]:
        V.fail("shade", "env", f"a cube map with {base.shape[1]} channels like the albedo "
               "(blending with reflectivity < 1 or Fresnel)",
               f"{mirrored.shape[1]} channels")
    weight = reflectivity
    if fresnel is not None:
        cos_theta = -_dot(normal, incident)
        weight = weight * schlick_fresnel(cos_theta, float(fresnel))
    return weight * mirrored + (1 - weight) * base


# -- the dispatcher ---------------------------------------------------------------------------

def _check_surface(op: str, surface) -> int:
    if not isinstance(surface, SurfaceSample):
        V.fail(op, "surface", "a reliefops.ops.shading.SurfaceSample", type(surface).__name__,
               None, V.ReliefTypeError)
    albedo = V.check_image(op, "surface.albedo", surface.albedo)
    normal = V.check_image(op, "surface.normal", surface.normal, channels=3)
    position = V.check_image(op, "surface.position", surface.position, channels=3)
    mask = V.check_image(op, "surface.mask", surface.mask, channels=1, float_only=False)
    size = tuple(albedo.shape[-2:])
    for name, value in (("normal", normal), ("position", position), ("mask", mask)):
        if tuple(value.shape[-2:]) != size:
            V.fail(op, f"surface.{name}", f"of spatial size {size} like surface.albedo",
                   f"shape {tuple(value.shape)}")
    if mask.dtype != torch.bool:
        V.fail(op, "surface.mask", "a bool tensor", f"dtype {mask.dtype}", "use mask > 0.5",
               V.ReliefTypeError)
    sizes = {"albedo": albedo.shape[0], "normal": normal.shape[0],
             "position": position.shape[0], "mask": mask.shape[0]}
    return V.check_batch(op, sizes)


def _check_weight_tensor(op: str, arg: str, weight: torch.Tensor, albedo: torch.Tensor) -> None:
    """A tensor weight broadcasts to ``(B, 1, h, w)`` of ``albedo``, is float and finite."""
    V.check_tensor(op, arg, weight)
    target = (albedo.shape[0], 1, *albedo.shape[2:])
    try:
        shape = torch.broadcast_shapes(weight.shape, target)
    except RuntimeError:
        shape = None
    if shape != target:
        V.fail(op, arg, f"a float in [0, 1] or a tensor broadcasting to {target}",
               f"shape {tuple(weight.shape)}")
    V.check_float_image(op, arg, weight)
    V.check_finite(op, arg, weight)


def shade(shading: str, surface: SurfaceSample, *, lights=None, env=None,
          eye: str = "per_pixel", reflectivity=1.0, fresnel=None, ambient=0.0,
          specular=0.5, shininess: float = 32.0, shadows: bool = False,
          shadow_bias: float = 1e-3, env_filter: str = "mip", roughness: float = 0.0,
          env_lod_bias: float = 0.0) -> torch.Tensor:
    """Per-pixel shading of the relief's visible points (what :func:`reliefops.render` calls
    for ``shading != "color"``).

    Args:
        shading: ``"lambert"``, ``"phong"`` (Blinn-Phong) or ``"reflect"`` (cube-map
            reflection mapping).
        surface: the :class:`SurfaceSample` of every pixel.
        lights: a :class:`DirectionalLight` / :class:`PointLight` or a list of them;
            required by ``"lambert"`` and ``"phong"``, optional for ``"reflect"`` (then the
            non-reflected part is the Lambert-lit albedo instead of the plain albedo).
        env: :class:`reliefops.CubeMap`, required by ``"reflect"``.
        eye: ``"per_pixel"`` (incident direction from the camera centre to each visible
            point) or ``"constant"`` (the camera's viewing axis for the whole image, the
            seed's constant-eye mode).  Also sets the view vector of ``"phong"``.
        reflectivity: ``w`` in ``colour = w env(R) + (1 - w) shaded albedo`` (default 1: a
            mirror); a float in ``[0, 1]`` or a tensor broadcasting to ``(B, 1, h, w)``.
        fresnel: None or Schlick's ``F0``: ``w = reflectivity * (F0 + (1 - F0)(1 - cos)^5)``.
        ambient: ambient colour (float or RGB) of the lit shadings.
        specular, shininess: Blinn-Phong specular colour and exponent.
        shadows: self-shadowing of directional lights by the height field
            (:func:`self_shadow`); point lights are not shadowed.
        shadow_bias: see :func:`self_shadow`.
        env_filter: ``"mip"`` (default: each reflection lookup filtered over its pixel's
            footprint on the cube map's mip pyramid, no single-pixel speckles) or
            ``"point"`` (one bilinear lookup at the reflected direction).
        roughness: ``"reflect"`` only: 0 (default) a mirror; in ``(0, 1]`` the environment
            convolved with a Phong lobe of exponent ``2 / roughness^2 - 2`` (glossy).
        env_lod_bias: level-of-detail bias of the filtered lookup (``render`` with
            ``samples=S`` adds ``-log2(S) / 2``: each sample covers ``1 / S`` of the pixel).

    Returns:
        ``(B, C, h, w)``, 0 where ``surface.mask`` is False.

    Equations:
        ``lambert``: ``albedo (ambient + sum_l c_l max(0, N . L_l) vis_l)``;
        ``phong``: that plus ``specular sum_l c_l max(0, N . H_l)^shininess vis_l``,
        ``H_l = normalize(L_l - I)``; ``reflect``: ``R = I - 2 (N . I) N``,
        ``w env(R) + (1 - w) base``.
    """
    op = "shade"
    V.check_choice(op, "shading", shading, SHADINGS)
    V.check_choice(op, "eye", eye, EYE_MODES)
    batch = _check_surface(op, surface)
    if isinstance(shadows, torch.Tensor) or not isinstance(shadows, bool):
        V.fail(op, "shadows", "True or False", repr(shadows), kind=V.ReliefTypeError)
    light_list = _light_list(op, lights, batch)
    if shading in ("lambert", "phong") and not light_list:
        V.fail(op, "lights", f"at least one light for shading={shading!r}", repr(lights),
               "pass lights=ro.DirectionalLight(direction, color)")
    if shading == "reflect":
        if env is None:
            V.fail(op, "env", 'a reliefops.CubeMap for shading="reflect"', "None",
                   "pass env=ro.CubeMap(faces) or ro.CubeMap.from_latlong(image)")
        if not isinstance(env, CubeMap):
            V.fail(op, "env", "a reliefops.CubeMap", type(env).__name__,
                   "wrap faces with ro.CubeMap(faces)", V.ReliefTypeError)
        V.check_batch(op, {"surface": batch, "env": env.batch})
        V.check_unit_float(op, "reflectivity", reflectivity)
        if isinstance(reflectivity, torch.Tensor):
            _check_weight_tensor(op, "reflectivity", reflectivity, surface.albedo)
        if fresnel is not None:
            if isinstance(fresnel, torch.Tensor) and fresnel.numel() != 1:
                V.fail(op, "fresnel", "a float in [0, 1] (Schlick's F0) or None",
                       V._describe(fresnel), kind=V.ReliefTypeError)
            V.check_unit_float(op, "fresnel", float(fresnel))
    roughness, env_lod_bias = check_lookup_options(op, env_filter, roughness, env_lod_bias)
    if roughness and shading != "reflect":
        V.fail(op, "roughness", 'a shading="reflect" option (0 for the others)',
               repr(roughness), 'use shading="reflect" or drop roughness')

    albedo = surface.albedo
    dtype = albedo.dtype
    normal = _normalize(surface.normal.to(dtype))
    mask = surface.mask
    incident = incident_directions(surface, eye).to(dtype)

    visibility = None
    if shadows and light_list:
        visibility = []
        for light in light_list:
            if isinstance(light, DirectionalLight):
                visibility.append(self_shadow(surface.displacement, surface.frame,
                                              surface.coords, light.direction,
                                              bias=shadow_bias))
            else:
                visibility.append(None)

    if shading == "lambert":
        color = lambert(albedo, normal, light_list, position=surface.position,
                        ambient=ambient, visibility=visibility)
    elif shading == "phong":
        color = blinn_phong(albedo, normal, light_list, -incident, position=surface.position,
                            ambient=ambient, specular=specular, shininess=shininess,
                            visibility=visibility)
    else:
        base = None
        if light_list:
            base = lambert(albedo, normal, light_list, position=surface.position,
                           ambient=ambient, visibility=visibility)
        color = reflection_shading(albedo, normal, incident, env, reflectivity=reflectivity,
                                   fresnel=fresnel, base=base, env_filter=env_filter,
                                   roughness=roughness, env_lod_bias=env_lod_bias,
                                   valid=mask)
    # 0 where the mask is False: a product (torch.where is ~10x slower on CPU) whose 0 * inf
    # or 0 * NaN (from non-finite inputs at empty pixels) nan_to_num turns into 0.
    color = color * mask.to(color.dtype)
    return torch.nan_to_num(color, nan=0.0, posinf=math.inf, neginf=-math.inf)


# The options of shade() a caller passes through (render's **shading_options): its keyword
# arguments but the ones render sets itself.  From the signature, so the two cannot drift.
SHADING_OPTIONS = tuple(name for name, p in inspect.signature(shade).parameters.items()
                        if p.kind is inspect.Parameter.KEYWORD_ONLY
                        and name not in ("lights", "env", "eye"))


def check_lookup_options(op: str, env_filter, roughness, env_lod_bias
                         ) -> tuple[float, float]:
    """The environment lookup's options (:func:`environment_lookup`), checked for both
    reflection engines: returns ``(roughness, env_lod_bias)`` as floats.

    Raises:
        ReliefValueError / ReliefTypeError: an unknown ``env_filter``, a ``roughness``
            outside ``[0, 1]``, a bias that is not a finite number.
    """
    V.check_choice(op, "env_filter", env_filter, ENV_FILTERS)
    roughness = V.check_finite_float(op, "roughness", roughness)
    V.check_unit_float(op, "roughness", roughness)
    return roughness, V.check_finite_float(op, "env_lod_bias", env_lod_bias)


def check_shading_options(op: str, shading: str, options: dict) -> None:
    """Every name in ``options`` is an option of :func:`shade` (:data:`SHADING_OPTIONS`);
    none at all for ``shading="color"``.

    Raises:
        ReliefValueError: naming the unknown option(s) and the accepted ones.
    """
    if shading == "color" and options:
        V.fail(op, "shading_options", 'empty for shading="color"',
               ", ".join(sorted(options)), "choose a lit shading or drop them")
    unknown = sorted(name for name in options if name not in SHADING_OPTIONS)
    if unknown:
        V.fail(op, "shading_options", "options of the lit shadings: "
               + ", ".join(SHADING_OPTIONS), ", ".join(repr(n) for n in unknown),
               "check the spelling; lights, env and eye are render's own arguments")
