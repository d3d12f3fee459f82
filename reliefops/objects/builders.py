"""Making a :class:`~reliefops.objects.box.ReliefObject`: the six faces by orthographic depth
rendering of an implicit surface (:func:`object_from_sdf`, ray casting) or of a triangle mesh
(:func:`object_from_mesh`, :func:`reliefops.ops.raster.rasterize_triangles`).

The faces follow the box layout of :mod:`reliefops.objects.box` (displacement inward from
the face, as a fraction of the box's full extent along the face's axis).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from reliefops import _validation as V
from reliefops import budget as _budget
from reliefops.objects.box import _AXIS_OF_FACE, ReliefObject, face_axes, face_directions
from reliefops.ops.raster import rasterize_triangles
from reliefops.types import ReliefTexture, _as_tensor

__all__ = [
    "object_from_sdf",
    "object_from_mesh",
]


def _box_tensors(op: str, center, half_extents, rotation, dtype) -> tuple[torch.Tensor, ...]:
    center = V.check_vec3(op, "center", _as_tensor(center, dtype))
    half = V.check_vec3(op, "half_extents", _as_tensor(half_extents, dtype))
    if rotation is None:
        rotation = torch.eye(3, dtype=center.dtype, device=center.device)
    rotation = V.check_mat3(op, "rotation", _as_tensor(rotation, dtype))
    for name, x in (("center", center), ("half_extents", half), ("rotation", rotation)):
        if x.shape[0] != 1:
            V.fail(op, name, "a single box ((3,) or (1, 3); (3, 3) for rotation)",
                   f"shape {tuple(x.shape)}", "build one object per call")
    if bool((half <= 0).any()):
        V.fail(op, "half_extents", "positive in every component", half.tolist())
    return center[0].to(dtype), half[0].to(dtype), rotation[0].to(dtype)


def _face_size(op: str, resolution) -> tuple[int, int]:
    if isinstance(resolution, int) and not isinstance(resolution, bool):
        resolution = (resolution, resolution)
    size = V.check_size(op, "resolution", resolution)
    # six faces of float64 rays, samples and attributes per texel
    _budget.check_memory(op, 6.0 * size[0] * size[1] * _budget.OBJECT_TEXEL_BYTES,
                         f"six faces of {size[0]}x{size[1]} texels")
    return size


def _face_rays(center, half, rotation, size) -> tuple[torch.Tensor, ...]:
    """World start points ``(6, H, W, 3)`` on the faces, inward unit directions ``(6, 3)`` and
    ray lengths ``(6,)`` (the box's full extent along each face's axis)."""
    h, w = size
    dtype, device = center.dtype, center.device
    s = (torch.arange(w, dtype=dtype, device=device) + 0.5) / w
    t = (torch.arange(h, dtype=dtype, device=device) + 0.5) / h
    dirs = face_directions(s[None, :], t[:, None])  # (6, 3, H, W)
    local = dirs.permute(0, 2, 3, 1) * half  # (6, H, W, 3)
    start = local @ rotation.T + center
    M, _, _ = face_axes(dtype, device)
    inward = -(M @ rotation.T)  # (6, 3)
    length = 2 * half[torch.tensor(_AXIS_OF_FACE, device=device)]
    return start, inward, length


def _call_field(op: str, name: str, fn: Callable, points: torch.Tensor, channels: int | None,
                ) -> torch.Tensor:
    """Evaluate a user callable on ``(N, 3)`` points and check its ``(N,)``/``(N, C)`` output."""
    out = fn(points)
    if not isinstance(out, torch.Tensor):
        out = torch.as_tensor(out)
    n = points.shape[0]
    if channels == 0:  # a scalar field
        if out.shape not in ((n,), (n, 1)):
            V.fail(op, name, f"a callable returning shape ({n},) for points of shape ({n}, 3)",
                   f"shape {tuple(out.shape)}")
        return out.reshape(n).to(points.dtype)
    if out.ndim != 2 or out.shape[0] != n:
        V.fail(op, name, f"a callable returning shape ({n}, C) for points of shape ({n}, 3)",
               f"shape {tuple(out.shape)}")
    return out.to(points.dtype)


def _sdf_first_hit(op: str, sdf: Callable, start: torch.Tensor, inward: torch.Tensor,
                   length: torch.Tensor, steps: int, bisections: int,
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth fraction of the first ``sdf <= 0`` along every face ray, and whether it hit.

    Dense sampling at ``steps + 1`` evenly spaced depths brackets the first crossing (any
    implicit function works, Lipschitz or not), then ``bisections`` halvings refine it.
    """
    faces, h, w, _ = start.shape
    origins = start.reshape(faces, h * w, 3)
    direction = (inward * length[:, None])[:, None, :]  # full-extent ray per face
    fractions = torch.linspace(0, 1, steps + 1, dtype=start.dtype, device=start.device)
    first = torch.full((faces * h * w,), steps + 1, dtype=torch.long, device=start.device)
    flat_origins = origins.reshape(-1, 3)
    flat_dirs = direction.expand(faces, h * w, 3).reshape(-1, 3)
    active = torch.arange(first.numel(), device=start.device)
    for lo in range(0, steps + 1, 8):
        # Only the rays whose crossing is not found yet are evaluated, a block of 8 depths
        # at a time (vectorised over rays and depths).
        if active.numel() == 0:
            break
        frac = fractions[lo:lo + 8]
        pts = (flat_origins[active, None, :]
               + frac[None, :, None] * flat_dirs[active, None, :])
        values = _call_field(op, "sdf", sdf, pts.reshape(-1, 3), 0).reshape(active.numel(), -1)
        inside = values <= 0
        has = inside.any(dim=-1)
        first[active[has]] = torch.argmax(inside[has].to(torch.uint8), dim=-1) + lo
        active = active[~has]
    first = first.reshape(faces, h * w)
    hit = first <= steps
    hi = fractions[first.clamp(max=steps)]
    lo_frac = fractions[(first - 1).clamp(min=0, max=steps)]
    lo_frac = torch.where(first == 0, hi, lo_frac)  # inside at the face itself: depth 0
    for _ in range(bisections):
        mid = 0.5 * (lo_frac + hi)
        pts = origins + mid[..., None] * direction
        inside = _call_field(op, "sdf", sdf, pts.reshape(-1, 3), 0).reshape(faces, h * w) <= 0
        hi = torch.where(inside, mid, hi)
        lo_frac = torch.where(inside, lo_frac, mid)
    depth = torch.where(hit, hi, torch.ones_like(hi))
    return depth.reshape(faces, h, w), hit.reshape(faces, h, w)


def _texel_spacing(half: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    """World size of a texel along ``u`` and along ``v`` for each face, ``(6,)`` each."""
    _, S, T = face_axes(half.dtype, half.device)
    h, w = size
    return (2 * (half * S).norm(dim=-1) / w, 2 * (half * T).norm(dim=-1) / h)


def _gradient(op: str, sdf: Callable, points: torch.Tensor, eps: float) -> torch.Tensor:
    """Central-difference gradient ``(N, 3)`` of the implicit function at ``points (N, 3)``."""
    steps = torch.eye(3, dtype=points.dtype, device=points.device) * eps
    probes = torch.cat([points + steps[a] for a in range(3)] + [points - steps[a]
                                                                   for a in range(3)])
    values = _call_field(op, "sdf", sdf, probes, 0).reshape(6, -1)
    return ((values[:3] - values[3:]) / (2 * eps)).T


def _distance(op: str, sdf: Callable, points: torch.Tensor, eps: float) -> torch.Tensor:
    """First-order distance estimate ``f / |grad f|`` (signed, negative inside) at ``(N, 3)``:
    exact for a true SDF, and a distance in world units for any smooth implicit function."""
    value = _call_field(op, "sdf", sdf, points, 0)
    grad = _gradient(op, sdf, points, eps).norm(dim=-1)
    return value / grad.clamp_min(1e-12)


def _extend_rim(op: str, sdf: Callable, start: torch.Tensor, direction: torch.Tensor,
                depth: torch.Tensor, hit: torch.Tensor, tolerance: torch.Tensor, steps: int,
                eps: float, slack: float = 0.002) -> tuple[torch.Tensor, torch.Tensor]:
    """Add the empty texels next to the silhouette whose ray grazes the surface.

    The renderer only draws cells whose four corners exist, so a face's surface stops at its
    last hit texel: up to one texel inside the true silhouette (as seen along the face's
    axis). An empty texel beside a hit whose ray passes within ``tolerance`` (half a texel)
    of the surface is given the depth of its closest approach (the first point of the ray
    within ``slack * tolerance`` of the closest distance), so its vertex lies within half a
    texel of the surface and the face's
    surface ends within half a texel of the true silhouette on either side instead of up to
    a whole texel inside it.
    """
    pad = torch.nn.functional.pad(hit[:, None].float(), (1, 1, 1, 1))[:, 0] > 0
    near = pad[:, :-2, 1:-1] | pad[:, 2:, 1:-1] | pad[:, 1:-1, :-2] | pad[:, 1:-1, 2:]
    cand = (~hit & near).nonzero(as_tuple=True)
    if cand[0].numel() == 0:
        return depth, hit
    origins = start[cand]  # (N, 3)
    dirs = direction[cand[0]]  # (N, 3): the full-extent ray of each texel's face
    tol = tolerance[cand[0]]
    fractions = torch.linspace(0, 1, steps + 1, dtype=start.dtype, device=start.device)
    pts = origins[:, None, :] + fractions[None, :, None] * dirs[:, None, :]
    dist = _distance(op, sdf, pts.reshape(-1, 3), eps).reshape(-1, steps + 1)
    # Near the closest approach, but the first such point along the ray: on a sphere that is
    # just before the tangent point; on a flat side wall (where the closest approach could be
    # anywhere along the wall) it is the wall's near edge.
    closest = dist.amin(dim=-1)
    grazing = closest <= tol
    level = closest + slack * tol
    near = dist <= level[:, None]
    first = torch.argmax(near.to(torch.uint8), dim=-1)
    hi = fractions[first]
    lo = fractions[(first - 1).clamp_min(0)]
    lo = torch.where(first == 0, hi, lo)
    for _ in range(30):  # bisect distance = level between the last far and first near sample
        mid = 0.5 * (lo + hi)
        ok = _distance(op, sdf, origins + mid[:, None] * dirs, eps) <= level
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    frac = hi
    depth = depth.clone()
    hit = hit.clone()
    index = tuple(c[grazing] for c in cand)
    depth[index] = frac[grazing]
    hit[index] = True
    return depth, hit


def _ray_hits(op: str, sdf: Callable, origins: torch.Tensor, dirs: torch.Tensor,
              fractions: torch.Tensor, block: int = 16) -> torch.Tensor:
    """Whether each ray ``origins + f dirs`` (``(N, 3)`` each, ``f`` the dense ``fractions``)
    has a sample with ``sdf <= 0``; a block of depths at a time, over the rays not yet found
    to hit (as :func:`_sdf_first_hit`)."""
    out = torch.zeros(origins.shape[0], dtype=torch.bool, device=origins.device)
    active = torch.arange(origins.shape[0], device=origins.device)
    for lo in range(0, fractions.numel(), block):
        if active.numel() == 0:
            break
        frac = fractions[lo:lo + block]
        pts = origins[active, None, :] + frac[None, :, None] * dirs[active, None, :]
        values = _call_field(op, "sdf", sdf, pts.reshape(-1, 3), 0).reshape(active.numel(), -1)
        has = (values <= 0).any(dim=-1)
        out[active[has]] = True
        active = active[~has]
    return out


def _surface_depth(op: str, sdf: Callable, origins: torch.Tensor, dirs: torch.Tensor,
                   tol: torch.Tensor, steps: int, eps: float, slack: float = 1e-4
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth fraction along rays ``(N, 3)`` where a rim vertex goes: the first point within
    ``slack * tol`` of the ray's closest approach to the surface (for a ray that meets the
    surface, of the surface itself: its first hit), and that closest distance
    (:func:`_extend_rim`'s rule, for rays anywhere, with the closest approach refined
    between the dense samples by a ternary search, so that a ray grazing a smooth surface
    gets its tangent point rather than a point up to half a sample before it)."""
    fractions = torch.linspace(0, 1, steps + 1, dtype=origins.dtype, device=origins.device)
    pts = origins[:, None, :] + fractions[None, :, None] * dirs[:, None, :]
    dist = _distance(op, sdf, pts.reshape(-1, 3), eps).reshape(-1, steps + 1)
    closest, at = dist.amin(dim=-1), dist.argmin(dim=-1)
    a = fractions[(at - 1).clamp_min(0)]
    b = fractions[(at + 1).clamp_max(steps)]
    for _ in range(40):
        m1, m2 = a + (b - a) / 3, b - (b - a) / 3
        f1 = _distance(op, sdf, origins + m1[:, None] * dirs, eps)
        f2 = _distance(op, sdf, origins + m2[:, None] * dirs, eps)
        b = torch.where(f1 < f2, m2, b)
        a = torch.where(f1 < f2, a, m1)
    best = 0.5 * (a + b)
    refined = _distance(op, sdf, origins + best[:, None] * dirs, eps)
    closest = torch.minimum(closest, refined)
    level = closest.clamp_min(0) + slack * tol
    near = dist <= level[:, None]
    # No dense sample that near (a ray grazing the surface between two samples): the
    # refined closest point is, and the crossing lies between the sample before it and it.
    sampled = near.any(dim=-1)
    first = torch.where(sampled, torch.argmax(near.to(torch.uint8), dim=-1), at)
    hi = torch.where(sampled, fractions[first], best)
    lo = fractions[(first - 1).clamp_min(0)]
    lo = torch.where(sampled & (first == 0), hi, lo)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        ok = _distance(op, sdf, origins + mid[:, None] * dirs, eps) <= level
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    return hi, closest


def _subtexel_rim(op: str, sdf: Callable, start: torch.Tensor, direction: torch.Tensor,
                  steps_uv: tuple[torch.Tensor, torch.Tensor], depth: torch.Tensor,
                  hit: torch.Tensor, tolerance: torch.Tensor, steps: int, eps: float,
                  bisections: int = 12) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rim vertices on the silhouette, between texel centres.

    Every empty texel with a hit 4-neighbour becomes a rim vertex: along the grid line to
    each hit neighbour the silhouette (where the face's inward ray first meets the surface)
    is found by bisection; the vertex moves there (``offset``, texels, ``(6, 2, H, W)``, u
    first), or, with crossings along both ``u`` and ``v``, to the foot of the perpendicular
    on the line through the two crossings (the local silhouette). Its depth is the surface's
    (or the ray's closest approach's) at that position (:func:`_surface_depth`). A texel
    between hits on both sides of one axis keeps no offset along it and is kept only when
    its ray passes within ``tolerance`` of the surface (as :func:`_extend_rim`).

    Returns ``(depth, hit, offset)``.
    """
    faces, h, w = hit.shape
    dtype, device = start.dtype, start.device
    offset = torch.zeros(faces, 2, h, w, dtype=dtype, device=device)
    pad = torch.nn.functional.pad(hit[:, None].float(), (1, 1, 1, 1))[:, 0] > 0
    # neighbour hit along +u, -u, +v, -v
    nb = {(0, 1): pad[:, 1:-1, 2:], (0, -1): pad[:, 1:-1, :-2],
          (1, 1): pad[:, 2:, 1:-1], (1, -1): pad[:, :-2, 1:-1]}
    cand = ~hit & (nb[(0, 1)] | nb[(0, -1)] | nb[(1, 1)] | nb[(1, -1)])
    idx = cand.nonzero(as_tuple=True)
    if idx[0].numel() == 0:
        return depth, hit, offset
    n = idx[0].numel()
    origins = start[idx]  # (N, 3)
    dirs = direction[idx[0]]
    fractions = torch.linspace(0, 1, steps + 1, dtype=dtype, device=device)
    cross = torch.zeros(n, 2, dtype=dtype, device=device)  # signed crossing per axis
    has = torch.zeros(n, 2, dtype=torch.bool, device=device)
    pinched = torch.zeros(n, 2, dtype=torch.bool, device=device)
    for axis in (0, 1):
        plus, minus = nb[(axis, 1)][idx], nb[(axis, -1)][idx]
        pinched[:, axis] = plus & minus
        one = plus ^ minus
        sel = one.nonzero()[:, 0]
        if sel.numel() == 0:
            continue
        sign = torch.where(plus[sel], 1.0, -1.0).to(dtype)
        step = steps_uv[axis][idx[0][sel]] * sign[:, None]  # world step toward the hit
        o, d = origins[sel], dirs[sel]
        lo = torch.zeros(sel.numel(), dtype=dtype, device=device)  # a miss
        hi = torch.ones_like(lo)  # a hit
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            inside = _ray_hits(op, sdf, o + mid[:, None] * step, d, fractions)
            hi = torch.where(inside, mid, hi)
            lo = torch.where(inside, lo, mid)
        cross[sel, axis] = sign * lo  # the last miss: the vertex stays on the outside
        has[sel, axis] = True
    a, b = cross[:, 0], cross[:, 1]
    both = has[:, 0] & has[:, 1]
    norm = (a * a + b * b).clamp_min(1e-300)
    foot_u = torch.where(both, a * b * b / norm, a)
    foot_v = torch.where(both, a * a * b / norm, b)
    place = (origins + foot_u[:, None] * steps_uv[0][idx[0]]
             + foot_v[:, None] * steps_uv[1][idx[0]])
    tol = tolerance[idx[0]]
    frac, closest = _surface_depth(op, sdf, place, dirs, tol, steps, eps)
    keep = has.any(1) | (closest <= tol)
    sel = tuple(c[keep] for c in idx)
    depth = depth.clone()
    hit = hit.clone()
    depth[sel] = frac[keep]
    hit[sel] = True
    offset[sel[0], 0, sel[1], sel[2]] = foot_u[keep]
    offset[sel[0], 1, sel[1], sel[2]] = foot_v[keep]
    return depth, hit, offset


def _cut_gaps(op: str, sdf: Callable, points: torch.Tensor, depth: torch.Tensor,
              hit: torch.Tensor, tolerance: torch.Tensor, eps: float) -> torch.Tensor:
    """Mask the farther texel of neighbours whose connecting segment leaves the surface.

    A relief texture is a height field: the renderer joins neighbouring texels into one
    surface, which at a depth discontinuity (one part of the object hiding another along the
    face's axis) would be a wall through empty space, drawn over whatever lies behind it
    from oblique views. Where the segment between two neighbours' surface points runs more
    than ``tolerance`` outside the surface (distance estimate at 1/4, 1/2 or 3/4 of it), the
    pair is a gap, and the farther texel is masked (other faces see that part of the object).
    A steep but continuous surface (a sphere's rim) is kept: its chords run inside.
    """
    keep = hit.clone()
    for dim in (1, 2):  # neighbours along rows (v), then along columns (u)
        n = points.shape[dim] - 1
        p = points.narrow(dim, 0, n)
        q = points.narrow(dim, 1, n)
        both = hit.narrow(dim, 0, n) & hit.narrow(dim, 1, n)
        probes = torch.stack([p + frac * (q - p) for frac in (0.25, 0.5, 0.75)])
        sel = both.nonzero(as_tuple=True)
        worst = torch.full(both.shape, -math.inf, dtype=points.dtype, device=points.device)
        if sel[0].numel():
            dist = _distance(op, sdf, probes[(slice(None),) + sel].reshape(-1, 3), eps)
            worst[sel] = dist.reshape(3, -1).amax(0)
        gap = both & (worst > tolerance[dim - 1][:, None, None])
        d_p, d_q = depth.narrow(dim, 0, n), depth.narrow(dim, 1, n)
        far_is_q = d_q > d_p
        cut_p = torch.zeros_like(keep)
        cut_q = torch.zeros_like(keep)
        cut_p.narrow(dim, 0, n).copy_(gap & ~far_is_q)
        cut_q.narrow(dim, 1, n).copy_(gap & far_is_q)
        keep = keep & ~cut_p & ~cut_q
    return keep


def _tangent_normals(normal_world: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """World unit normals ``(6, H, W, 3)`` -> each face's tangent frame ``(6, 3, H, W)``."""
    M, S, T = face_axes(rotation.dtype, rotation.device)
    basis = torch.stack([S, T, -M], dim=1) @ rotation.T  # (6, 3 axes, 3 world): u, v, height dirs
    return torch.einsum("fhwc,fac->fahw", normal_world, basis)


def _faces_from_layers(depth, keep, color, normal, dtype, offset=None) -> list[ReliefTexture]:
    disp = torch.where(keep, depth, torch.ones_like(depth)).clamp(0, 1)[:, None]
    mask = keep[:, None]
    color = torch.where(mask, color, torch.zeros_like(color))
    if offset is not None:
        offset = torch.where(mask, offset, torch.zeros_like(offset)).clamp(-1, 1)
    faces = []
    for k in range(6):
        n = None if normal is None else torch.where(mask[k], normal[k],
                                                    torch.zeros_like(normal[k]))[None].to(dtype)
        o = None if offset is None else offset[k][None].to(dtype)
        faces.append(ReliefTexture(color[k][None].to(dtype), disp[k][None].to(dtype), n,
                                   mask[k][None], o))
    return faces


def object_from_sdf(sdf: Callable[[torch.Tensor], torch.Tensor], center, half_extents,
                    rotation=None, resolution: int | tuple[int, int] = 64,
                    color_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
                    normals: bool = False, steps: int | None = None, bisections: int = 30,
                    cut_gaps: bool = True, extend_rim: bool | str = "subtexel",
                    dtype: torch.dtype = torch.float32) -> ReliefObject:
    """Build a :class:`ReliefObject` from an implicit surface by orthographic depth rendering.

    Every texel of every face casts a ray inward along the face's axis (from the face to the
    opposite face); the displacement is the fraction of the way to the first point where
    ``sdf <= 0``, found by dense sampling (``steps + 1`` depths) and refined by
    ``bisections`` halvings. Rays that miss are empty (mask False, displacement 1, colour 0).
    Evaluation is in float64 and vectorised over all texels of all faces.

    Convention:
        ``sdf(points)`` takes world points ``(N, 3)`` (float64 tensor) and returns ``(N,)``,
        negative inside; it need not be a true distance: any smooth implicit function works
        (``cut_gaps`` and ``extend_rim`` measure distances as ``f / |grad f|``).
        ``color_fn(points) -> (N, C)`` gives the colour of world surface points (default:
        white, ``C = 3``). The object is the part of the surface inside the box: a surface
        that leaves the box is clipped by it (displacement 0 where it covers the face).

    Args:
        sdf: the implicit function.
        center, half_extents: ``(3,)`` box centre and half sizes (world units).
        rotation: ``(3, 3)`` box rotation (identity by default).
        resolution: texels per face side, int or ``(H, W)`` (all six faces share it).
        color_fn: optional colour of world points.
        normals: also store normal maps from the sdf's central-difference gradient.
        steps: dense samples per ray (default ``2 * max(H, W)``, half a texel apart for a
            cube); features thinner than ``1 / steps`` of the box may be missed.
        bisections: refinement halvings after the bracket.
        cut_gaps: mask the farther texel at depth discontinuities (a neighbour segment that
            leaves the surface by more than half a texel), so the renderer draws no walls
            through empty space.
        extend_rim: ``"subtexel"`` (default): every empty texel beside a hit becomes a rim
            vertex on the silhouette (found by bisection along the texel grid lines to its
            hit neighbours), carried as a lateral vertex offset (``ReliefTexture.offset``)
            that ``method="mesh"`` draws, so each face ends on its silhouette between texel
            centres. ``True``: the texels whose ray grazes the surface within half a texel
            are added at their centres, at the depth of closest approach (the face ends
            within half a texel of the silhouette on either side, no offsets). ``False``:
            the face ends at its last hit texel (up to a texel inside).
        dtype: dtype of the textures and box.

    Returns:
        A :class:`ReliefObject` of batch 1.

    Raises:
        ReliefValueError: bad box or resolution, an sdf returning the wrong shape, or a
            surface that no face ray meets (nothing inside the box).

    Example:
        >>> obj = object_from_sdf(lambda p: p.norm(dim=-1) - 0.8, [0., 0, 0], [1., 1, 1],
        ...                       resolution=16)
        >>> round(float(obj.faces[0].displacement[0, 0, 8, 8]), 2)  # (1 - 0.8) / 2, near centre
        0.1
    """
    op = "object_from_sdf"
    if not callable(sdf):
        V.fail(op, "sdf", "a callable mapping (N, 3) points to (N,) values", V._describe(sdf),
               kind=V.ReliefTypeError)
    center, half, rot = _box_tensors(op, center, half_extents, rotation, torch.float64)
    size = _face_size(op, resolution)
    steps = 2 * max(size) if steps is None else int(steps)
    if steps < 1:
        V.fail(op, "steps", "a positive int", repr(steps))
    start, inward, length = _face_rays(center, half, rot, size)
    depth, hit = _sdf_first_hit(op, sdf, start, inward, length, steps, bisections)
    if not bool(hit.any()):
        V.fail(op, "sdf", "a surface inside the box (no face ray meets sdf <= 0)",
               f"no hit in the box center={center.tolist()}, half_extents={half.tolist()}",
               "check the box encloses the object and the sign convention (negative inside)")
    direction = inward * length[:, None]  # (6, 3) full-extent inward rays
    spacing_u, spacing_v = _texel_spacing(half, size)
    eps = 1e-4 * float(half.min())
    if extend_rim not in (True, False, "subtexel"):
        V.fail(op, "extend_rim", '"subtexel", True or False', repr(extend_rim))
    offset = None
    if extend_rim == "subtexel":
        _, S, T = face_axes(torch.float64)
        step_u = (2 * half * S / size[1]) @ rot.T  # (6, 3) world step of one texel along u
        step_v = (2 * half * T / size[0]) @ rot.T
        depth, hit, offset = _subtexel_rim(op, sdf, start, direction, (step_u, step_v), depth,
                                           hit, 0.5 * torch.minimum(spacing_u, spacing_v),
                                           steps, eps)
        start = (start + offset[:, 0, :, :, None] * step_u[:, None, None, :]
                 + offset[:, 1, :, :, None] * step_v[:, None, None, :])
    elif extend_rim:
        depth, hit = _extend_rim(op, sdf, start, direction, depth, hit,
                                 0.5 * torch.minimum(spacing_u, spacing_v), steps, eps)
    points = start + depth[..., None] * direction[:, None, None, :]
    keep = hit
    if cut_gaps:
        keep = _cut_gaps(op, sdf, points, depth, hit, (1.0 * spacing_v, 1.0 * spacing_u), eps)
    flat = points.reshape(-1, 3)
    if color_fn is None:
        color = torch.ones(6, 3, *size, dtype=torch.float64)
    else:
        values = _call_field(op, "color_fn", color_fn, flat, None)
        color = values.reshape(6, *size, -1).permute(0, 3, 1, 2)
    normal = None
    if normals:
        grad = _gradient(op, sdf, flat, eps)
        grad = grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        normal = _tangent_normals(grad.reshape(6, *size, 3), rot)
    faces = _faces_from_layers(depth, keep, color, normal, dtype, offset)
    return ReliefObject(center.to(dtype), half.to(dtype), rot.to(dtype), faces)


def object_from_mesh(vertices, faces_idx, vertex_colors=None, center=None, half_extents=None,
                     rotation=None, resolution: int | tuple[int, int] = 64,
                     color_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
                     normals: bool = False, padding: float = 0.02, max_slope: float | None = 16.0,
                     dtype: torch.dtype = torch.float32) -> ReliefObject:
    """Build a :class:`ReliefObject` from a triangle mesh by orthographic rasterisation.

    Each face of the box is an orthographic depth camera looking inward; the package's
    vectorised z-buffer rasteriser (:func:`reliefops.ops.raster.rasterize_triangles`, torch)
    finds the nearest triangle at every texel centre and interpolates its vertex attributes
    barycentrically (exact for an orthographic view). Texels no triangle covers are empty; a
    texel centre on an edge two triangles share is covered by both, so closed meshes leave no
    cracks.

    Convention:
        ``vertices`` ``(V, 3)`` world positions, ``faces_idx`` ``(F, 3)`` integer vertex
        indices (any winding: both sides are rasterised, the nearer wins). Colour: from
        ``vertex_colors`` ``(V, C)`` interpolated, else ``color_fn(points (N, 3)) -> (N, C)``
        of the world surface point, else white. The default box is the mesh's axis-aligned
        bounding box grown by ``padding`` (fraction of its largest side) on every side.

    Args:
        vertices, faces_idx: the mesh (NumPy arrays or tensors).
        vertex_colors: optional ``(V, C)`` per-vertex colours.
        center, half_extents, rotation: the box (default: padded bounding box, identity).
        resolution: texels per face side, int or ``(H, W)``.
        color_fn: optional colour of world points (used when ``vertex_colors`` is None).
        normals: also store normal maps (area-weighted vertex normals, interpolated,
            oriented to face the face's viewer).
        padding: bounding-box growth of the default box.
        max_slope: mask the farther texel of neighbours whose depth jump exceeds
            ``max_slope`` times their spacing (about 86 degrees for 16), so the renderer draws
            no walls through empty space at depth discontinuities; None keeps every texel.
        dtype: dtype of the textures and box.

    Returns:
        A :class:`ReliefObject` of batch 1.

    Example:
        >>> v = torch.tensor([[-1., -1, 0], [1, -1, 0], [0, 1, 0]])
        >>> obj = object_from_mesh(v, torch.tensor([[0, 1, 2]]), resolution=8,
        ...                        half_extents=[1., 1, 1], center=[0., 0, 0])
        >>> int(obj.faces[4].mask.sum()) > 0   # seen from +Z
        True
    """
    op = "object_from_mesh"
    verts = torch.as_tensor(vertices)
    tris = torch.as_tensor(faces_idx)
    if verts.ndim != 2 or verts.shape[-1] != 3 or verts.shape[0] < 3:
        V.fail(op, "vertices", "of shape (V, 3) with V >= 3", f"shape {tuple(verts.shape)}")
    if tris.ndim != 2 or tris.shape[-1] != 3 or tris.shape[0] < 1:
        V.fail(op, "faces_idx", "of shape (F, 3) with F >= 1", f"shape {tuple(tris.shape)}")
    if tris.is_floating_point() or tris.dtype == torch.bool:
        V.fail(op, "faces_idx", "an integer array", f"dtype {tris.dtype}",
               "use faces.astype(int)", V.ReliefTypeError)
    tris = tris.long()
    if int(tris.min()) < 0 or int(tris.max()) >= verts.shape[0]:
        V.fail(op, "faces_idx", f"indices in [0, {verts.shape[0] - 1}]",
               f"range [{int(tris.min())}, {int(tris.max())}]")
    verts = verts.to(torch.float64)
    V.check_finite(op, "vertices", verts)
    if center is None or half_extents is None:
        lo, hi = verts.amin(0), verts.amax(0)
        grow = padding * float((hi - lo).max())
        center = (lo + hi) / 2 if center is None else center
        half_extents = (hi - lo) / 2 + grow if half_extents is None else half_extents
    center, half, rot = _box_tensors(op, center, half_extents, rotation, torch.float64)
    size = _face_size(op, resolution)
    h, w = size
    local = (verts - center) @ rot / half  # box-local, scaled to [-1, 1]^3
    M, S, T = face_axes(torch.float64)
    a = local @ S.T  # (V, 6)
    b = local @ T.T
    dep = (1 - local @ M.T) / 2  # inward depth fraction, 0 on the face
    # Texel (i, j)'s centre (j + 0.5, i + 0.5) is the rasteriser's sample (x, y) = (j, i).
    grid = torch.stack([(a + 1) / 2 * w - 0.5, (b + 1) / 2 * h - 0.5], dim=-1)  # (V, 6, 2)
    ntri = tris.shape[0]
    # face k's copy of triangle f is triangle k F + f
    tri_xy = grid[tris].permute(2, 0, 1, 3).reshape(6 * ntri, 3, 2)
    tri_depth = dep[tris].permute(2, 0, 1).reshape(6 * ntri, 3)
    layer = torch.arange(6, device=verts.device).repeat_interleave(ntri)
    # The rasteriser's nearness is positive, larger = nearer: 2 - depth is so for all that
    # lies less than a box extent beyond the box (anything farther ties at its floor, and a
    # texel it wins is empty anyway, depth > 1). Orientation 0: both sides are drawn, only
    # degenerate (edge-on) triangles are skipped.
    texel, tri_win, bary_win = rasterize_triangles(tri_xy[..., 0], tri_xy[..., 1], 2 - tri_depth,
                                                   size, image=layer, images=6)
    zbuf = torch.full((6 * h * w,), math.inf, dtype=torch.float64, device=verts.device)
    zbuf[texel] = (bary_win * tri_depth[tri_win]).sum(-1)
    tri_buf = torch.full((6 * h * w,), -1, dtype=torch.long, device=verts.device)
    tri_buf[texel] = tri_win % ntri
    bary = torch.zeros(6 * h * w, 3, dtype=torch.float64, device=verts.device)
    bary[texel] = bary_win
    zbuf, tri_buf, bary = zbuf.reshape(6, h, w), tri_buf.reshape(6, h, w), bary.reshape(6, h, w, 3)
    hit = (tri_buf >= 0) & (zbuf >= 0) & (zbuf <= 1)
    depth = torch.where(hit, zbuf, torch.ones_like(zbuf))
    safe_tri = tri_buf.clamp_min(0)
    corner = tris[safe_tri]  # (6, H, W, 3) vertex ids
    points = (bary[..., None] * verts[corner]).sum(-2)
    if vertex_colors is not None:
        vc = torch.as_tensor(vertex_colors).to(torch.float64)
        if vc.ndim != 2 or vc.shape[0] != verts.shape[0]:
            V.fail(op, "vertex_colors", f"of shape ({verts.shape[0]}, C)",
                   f"shape {tuple(vc.shape)}")
        color = (bary[..., None] * vc[corner]).sum(-2).permute(0, 3, 1, 2)
    elif color_fn is not None:
        values = _call_field(op, "color_fn", color_fn, points.reshape(-1, 3), None)
        color = values.reshape(6, h, w, -1).permute(0, 3, 1, 2)
    else:
        color = torch.ones(6, 3, h, w, dtype=torch.float64)
    keep = hit
    if max_slope is not None:
        # Depth jumps in world units against the texel spacing of the face.
        axis = torch.tensor(_AXIS_OF_FACE)
        full = (2 * half[axis])[:, None, None]
        world_depth = depth * full
        for dim, spacing in ((1, 2 * half / h), (2, 2 * half / w)):
            sp = torch.stack([spacing[(ax + 1) % 3].minimum(spacing[(ax + 2) % 3])
                              for ax in _AXIS_OF_FACE])[:, None, None]
            n = depth.shape[dim] - 1
            zp, zq = world_depth.narrow(dim, 0, n), world_depth.narrow(dim, 1, n)
            both = hit.narrow(dim, 0, n) & hit.narrow(dim, 1, n)
            gap = both & ((zq - zp).abs() > max_slope * sp)
            cut = torch.zeros_like(keep)
            cut.narrow(dim, 0, n).logical_or_(gap & (zp > zq))
            cut.narrow(dim, 1, n).logical_or_(gap & (zq > zp))
            keep = keep & ~cut
    normal = None
    if normals:
        p0, p1, p2 = (verts[tris[:, k]] for k in range(3))
        face_n = torch.cross(p1 - p0, p2 - p0, dim=-1)  # area-weighted
        vert_n = torch.zeros_like(verts).index_add_(0, tris.reshape(-1),
                                                    face_n.repeat_interleave(3, dim=0))
        n = (bary[..., None] * vert_n[corner]).sum(-2)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        tangent = _tangent_normals(n, rot)
        # Orient toward the face's viewer (tangent z along the inward height must be <= 0).
        normal = torch.where(tangent[:, 2:3] > 0, -tangent, tangent)
    if not bool(keep.any()):
        V.fail(op, "vertices", "a mesh with triangles inside the box",
               "no texel covered", "check center/half_extents")
    faces = _faces_from_layers(depth, keep, color, normal, dtype)
    return ReliefObject(center.to(dtype), half.to(dtype), rot.to(dtype), faces)
