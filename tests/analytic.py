"""Analytic ray-traced truth for relief objects: spheres, unions of spheres, superellipsoids,
planes, a torus and boxes with boxes cut out of them, and which surface points a box's six
faces hold.

Written from the camera convention alone (imports only :class:`reliefops.types.Camera`), so a
bug in the object code cannot hide in a shared helper. Everything is float64.

Convention:
    OpenCV pinhole camera: the ray of pixel ``(x, y)`` (pixel centres at integers) is
    ``X(s) = C + s R^T K^-1 (x, y, 1)``, so the ray parameter ``s`` *is* the camera depth z.
    A hit is the smallest ``s > 0`` on the surface; misses have depth ``+inf``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from reliefops.types import Camera

__all__ = ["Hit", "pixel_rays", "trace_spheres", "trace_superellipsoid", "trace_plane",
           "sphere_sdf", "spheres_sdf", "superellipsoid_fn", "rotation_matrix", "ring_cameras",
           "psnr", "iou", "compare", "depth_edges", "rays_spheres", "rays_torus",
           "rays_box_minus_boxes", "trace_rays", "held_by_faces", "torus_fn",
           "box_minus_boxes_sdf", "nonconvex_shapes", "held_metrics", "rim_band"]


@dataclass
class Hit:
    """``depth (B, 1, h, w)`` camera z (+inf on a miss), ``points (B, 3, h, w)`` (NaN on a
    miss), ``mask (B, 1, h, w)`` bool."""

    depth: torch.Tensor
    points: torch.Tensor
    mask: torch.Tensor
    eye: torch.Tensor | None = None


def pixel_rays(cam: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera centres ``(B, 3)`` and per-pixel rays at unit depth ``(B, 3, h, w)``."""
    cam = cam.expand(cam.batch).to(torch.float64)
    h, w = cam.size
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                            torch.arange(w, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)])  # (3, h, w)
    cam_dirs = torch.linalg.solve(cam.K, pix.reshape(3, -1)[None].expand(cam.batch, -1, -1))
    world = cam.R.transpose(-1, -2) @ cam_dirs
    center = -(cam.R.transpose(-1, -2) @ cam.t[..., None])[..., 0]
    return center, world.reshape(cam.batch, 3, h, w)


def _finish(center, rays, s) -> Hit:
    mask = torch.isfinite(s)
    points = center[:, :, None, None] + s * rays
    points = torch.where(mask, points, torch.full_like(points, float("nan")))
    return Hit(s, points, mask, center)


def trace_spheres(cam: Camera, centers, radii) -> Hit:
    """The union of spheres ``centers (N, 3)``, ``radii (N,)``: nearest positive root."""
    centers = torch.as_tensor(centers, dtype=torch.float64).reshape(-1, 3)
    radii = torch.as_tensor(radii, dtype=torch.float64).reshape(-1)
    center, rays = pixel_rays(cam)
    best = torch.full((rays.shape[0], 1, *rays.shape[-2:]), float("inf"), dtype=torch.float64)
    for c, r in zip(centers, radii, strict=True):  # a handful of spheres
        oc = (center - c)[:, :, None, None]
        a = (rays * rays).sum(1, keepdim=True)
        b = 2 * (oc * rays).sum(1, keepdim=True)
        cc = (oc * oc).sum(1, keepdim=True) - r * r
        disc = b * b - 4 * a * cc
        root = torch.sqrt(disc.clamp_min(0))
        s0 = (-b - root) / (2 * a)
        s1 = (-b + root) / (2 * a)
        s = torch.where(s0 > 0, s0, s1)
        s = torch.where((disc >= 0) & (s > 0), s, torch.full_like(s, float("inf")))
        best = torch.minimum(best, s)
    return _finish(center, rays, best)


def trace_plane(cam: Camera, point, normal) -> Hit:
    """The infinite plane through ``point`` with ``normal``."""
    point = torch.as_tensor(point, dtype=torch.float64)
    normal = torch.as_tensor(normal, dtype=torch.float64)
    center, rays = pixel_rays(cam)
    denom = (rays * normal[None, :, None, None]).sum(1, keepdim=True)
    num = ((point - center) * normal).sum(-1)[:, None, None, None]
    s = num / torch.where(denom != 0, denom, torch.ones_like(denom))
    s = torch.where((denom != 0) & (s > 0), s, torch.full_like(s, float("inf")))
    return _finish(center, rays, s)


def superellipsoid_fn(center, radii, exponent, rotation=None):
    """Inside-outside function ``sum |x_i / r_i|^p - 1`` (negative inside) of a superellipsoid,
    in a frame ``X = center + rotation @ x``; works on ``(N, 3)`` points."""
    center = torch.as_tensor(center, dtype=torch.float64)
    radii = torch.as_tensor(radii, dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64) if rotation is None else torch.as_tensor(
        rotation, dtype=torch.float64)

    def fn(points: torch.Tensor) -> torch.Tensor:
        local = (points.to(torch.float64) - center) @ rot
        return (local.abs() / radii).pow(exponent).sum(-1) - 1

    return fn


def trace_superellipsoid(cam: Camera, center, radii, exponent, rotation=None,
                         iterations: int = 80) -> Hit:
    """First root of the superellipsoid's function along each ray, to float64 precision.

    For ``exponent >= 1`` the function ``g(s) = F(C + s r)`` is convex in the ray parameter
    (a sum of convex powers of affine functions), so a golden-section search finds its
    minimum ``s*`` on the bounding-sphere chord; the ray hits iff ``g(s*) <= 0``, and then
    ``g`` decreases monotonically from the chord's entry to ``s*``, so bisection on that
    bracket finds the first root.
    """
    if exponent < 1:
        raise ValueError("trace_superellipsoid needs exponent >= 1 (a convex shape)")
    fn = superellipsoid_fn(center, radii, exponent, rotation)
    center_t = torch.as_tensor(center, dtype=torch.float64)
    bound = float(torch.as_tensor(radii, dtype=torch.float64).norm()) * 1.001
    eye, rays = pixel_rays(cam)
    b, _, h, w = rays.shape
    dirs = rays.permute(0, 2, 3, 1).reshape(b, h * w, 3)
    origin = eye[:, None, :]
    oc = origin - center_t
    qa = (dirs * dirs).sum(-1)
    qb = 2 * (oc * dirs).sum(-1)
    qc = (oc * oc).sum(-1) - bound**2
    disc = qb * qb - 4 * qa * qc
    root = torch.sqrt(disc.clamp_min(0))
    s_in = ((-qb - root) / (2 * qa)).clamp_min(0)
    s_out = ((-qb + root) / (2 * qa)).clamp_min(0)

    def g(s):
        return fn((origin + s[..., None] * dirs).reshape(-1, 3)).reshape(s.shape)

    lo, hi = s_in.clone(), s_out.clone()
    for _ in range(iterations):
        m1 = lo + 0.381966 * (hi - lo)
        m2 = lo + 0.618034 * (hi - lo)
        left = g(m1) < g(m2)
        hi = torch.where(left, m2, hi)
        lo = torch.where(left, lo, m1)
    s_min = 0.5 * (lo + hi)
    live = (disc > 0) & (s_out > 0) & (g(s_min) <= 0)
    lo, hi = s_in.clone(), s_min
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        ins = g(mid) <= 0
        hi = torch.where(ins, mid, hi)
        lo = torch.where(ins, lo, mid)
    depth = torch.where(live, hi, torch.full_like(hi, float("inf"))).reshape(b, 1, h, w)
    return _finish(eye, rays, depth)


def sphere_sdf(center, radius):
    center = torch.as_tensor(center, dtype=torch.float64)
    return lambda p: (p.to(torch.float64) - center).norm(dim=-1) - radius


def spheres_sdf(centers, radii):
    centers = torch.as_tensor(centers, dtype=torch.float64).reshape(-1, 3)
    radii = torch.as_tensor(radii, dtype=torch.float64).reshape(-1)
    return lambda p: ((p.to(torch.float64)[:, None, :] - centers).norm(dim=-1) - radii).amin(-1)


def rotation_matrix(axis, angle) -> torch.Tensor:
    """Rodrigues rotation ``(3, 3)`` float64 about ``axis`` by ``angle`` radians."""
    import math

    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    x, y, z = axis.tolist()
    skew = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)
    return (torch.eye(3, dtype=torch.float64) + math.sin(angle) * skew
            + (1 - math.cos(angle)) * skew @ skew)


def ring_cameras(target, distance, size, focal, elevations=(-50.0, 0.0, 35.0, 80.0),
                 azimuths: int = 4, dtype=torch.float32) -> Camera:
    """Batched cameras looking at ``target`` from all around: every elevation (degrees) x
    ``azimuths`` evenly spaced azimuths (offset per ring so views do not repeat)."""
    import math

    eyes = []
    for i, el in enumerate(elevations):
        for j in range(azimuths):
            az = 2 * math.pi * (j + 0.37 * i + 0.11) / azimuths
            e = math.radians(el)
            eyes.append([distance * math.cos(e) * math.cos(az), distance * math.sin(e),
                         distance * math.cos(e) * math.sin(az)])
    target = torch.as_tensor(target, dtype=torch.float64)
    eyes = torch.tensor(eyes, dtype=torch.float64) + target
    h, w = size
    K = torch.tensor([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]],
                     dtype=torch.float64)
    # An up vector never parallel to the view: world y, tilted a little toward x.
    up = torch.tensor([0.2, 1.0, 0.1], dtype=torch.float64)
    cam = Camera.look_at(eyes, target.expand(len(eyes), 3), up.expand(len(eyes), 3), K, size)
    return cam.to(dtype)


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-item PSNR (peak 1) over ``mask`` ``(B, 1, h, w)``; ``(B,)``."""
    sq = ((a.double() - b.double()) ** 2).mean(1, keepdim=True)
    mse = (sq * mask).sum((1, 2, 3)) / mask.sum((1, 2, 3)).clamp_min(1)
    return 10 * torch.log10(1 / mse.clamp_min(1e-12))


def iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-item intersection over union of two bool masks; ``(B,)``."""
    inter = (a & b).sum((1, 2, 3)).double()
    union = (a | b).sum((1, 2, 3)).double()
    return inter / union.clamp_min(1)


def depth_edges(truth: Hit, jump: float = 0.02) -> torch.Tensor:
    """``(B, 1, h, w)`` bool: truth pixels on a silhouette or an occlusion boundary (a
    4-neighbour that misses, or whose depth differs by more than ``jump``, relative)."""
    d = truth.depth
    pad = torch.nn.functional.pad(d, (1, 1, 1, 1), value=float("inf"))
    edge = torch.zeros_like(truth.mask)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[:, :, dy:dy + d.shape[2], dx:dx + d.shape[3]]
        edge |= ~torch.isfinite(nb) | ((nb - d).abs() > jump * d)
    return edge & truth.mask


def compare(out, truth: Hit, truth_color: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Silhouette IoU, relative depth error statistics and colour PSNR per view.

    Depth is compared over pixels both cover: ``depth_within`` is the fraction within 0.5 %
    of the truth, ``depth_within_interior`` the same away from the truth's silhouettes and
    occlusion boundaries (:func:`depth_edges`, where a pixel straddles two surfaces),
    ``depth_median`` the median relative error.
    """
    both = out.mask & truth.mask
    interior = both & ~depth_edges(truth)
    rel = ((out.depth.double() - truth.depth) / truth.depth).abs()
    rel = torch.where(both, rel, torch.full_like(rel, float("nan")))
    ok = rel <= 0.005

    def fraction(sel):
        return (ok & sel).sum((1, 2, 3)).double() / sel.sum((1, 2, 3)).clamp_min(1)

    result = {"iou": iou(out.mask, truth.mask), "depth_within": fraction(both),
              "depth_within_interior": fraction(interior),
              "depth_median": rel.flatten(1).nanmedian(dim=1).values}
    if truth_color is not None:
        result["psnr"] = psnr(out.color, truth_color, both)
    return result


# -- arbitrary rays: origins (..., 3), unit-free directions (..., 3) -> first t > 0 ----------

def rays_spheres(origins: torch.Tensor, dirs: torch.Tensor, centers, radii) -> torch.Tensor:
    """First ``t > 0`` where ``origins + t dirs`` meets the union of spheres (``+inf`` on a
    miss); a ray starting inside a sphere meets it where it leaves."""
    centers = torch.as_tensor(centers, dtype=torch.float64).reshape(-1, 3)
    radii = torch.as_tensor(radii, dtype=torch.float64).reshape(-1)
    best = torch.full(origins.shape[:-1], float("inf"), dtype=torch.float64)
    a = (dirs * dirs).sum(-1)
    for c, r in zip(centers, radii, strict=True):
        oc = origins - c
        b = 2 * (oc * dirs).sum(-1)
        cc = (oc * oc).sum(-1) - r * r
        disc = b * b - 4 * a * cc
        root = torch.sqrt(disc.clamp_min(0))
        s0, s1 = (-b - root) / (2 * a), (-b + root) / (2 * a)
        s = torch.where(s0 > 0, s0, s1)
        best = torch.minimum(best, torch.where((disc >= 0) & (s > 0), s,
                                               torch.full_like(s, float("inf"))))
    return best


def rays_torus(origins: torch.Tensor, dirs: torch.Tensor, center, rotation, major: float,
               minor: float) -> torch.Tensor:
    """First ``t > 0`` on the torus ``(|x|^2 + R^2 - r^2)^2 = 4 R^2 (x_0^2 + x_2^2)`` (axis
    along local y, ``X = center + rotation @ x``): the quartic in ``t`` solved as the
    eigenvalues of its companion matrix, the smallest real positive root polished by Newton
    steps in float64 (``+inf`` on a miss)."""
    center = torch.as_tensor(center, dtype=torch.float64)
    rot = torch.as_tensor(rotation, dtype=torch.float64)
    norm = dirs.norm(dim=-1, keepdim=True)
    o = (origins - center) @ rot  # local
    d = (dirs / norm) @ rot
    R2, r2 = major * major, minor * minor
    b = (o * d).sum(-1)
    k = (o * o).sum(-1) + R2 - r2
    dxz = d[..., 0] ** 2 + d[..., 2] ** 2
    oxz = o[..., 0] * d[..., 0] + o[..., 2] * d[..., 2]
    c3 = 4 * b
    c2 = 4 * b * b + 2 * k - 4 * R2 * dxz
    c1 = 4 * b * k - 8 * R2 * oxz
    c0 = k * k - 4 * R2 * (o[..., 0] ** 2 + o[..., 2] ** 2)
    flat = [x.reshape(-1) for x in (c3, c2, c1, c0)]
    n = flat[0].numel()
    comp = torch.zeros(n, 4, 4, dtype=torch.float64)
    comp[:, 0, :] = -torch.stack(flat, dim=-1)
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
    roots = torch.linalg.eigvals(comp)  # (n, 4) complex
    t = roots.real.clone()

    def poly(x):
        return (((x + flat[0][:, None]) * x + flat[1][:, None]) * x + flat[2][:, None]) * x \
            + flat[3][:, None]

    def dpoly(x):
        return ((4 * x + 3 * flat[0][:, None]) * x + 2 * flat[1][:, None]) * x \
            + flat[2][:, None]

    for _ in range(4):  # Newton polish: the eigenvalues are accurate to ~1e-8 relative
        step = poly(t) / torch.where(dpoly(t).abs() > 1e-300, dpoly(t), torch.ones_like(t))
        t = t - torch.where(step.abs() < 1e-3 * (1 + t.abs()), step, torch.zeros_like(step))
    scale = 1 + t.abs()
    # Real roots: a small imaginary part (a double root at a grazing ray splits into a pair)
    # and a residual of the quartic near zero after polishing.
    real = (roots.imag.abs() < 1e-5 * scale) & (poly(t).abs() < 1e-9 * scale ** 4 * (1 + R2))
    t = torch.where(real & (t > 1e-12), t, torch.full_like(t, float("inf"))).amin(-1)
    return (t.reshape(origins.shape[:-1]) / norm[..., 0])


def _slab(origins, dirs, lo, hi):
    """Entry and exit parameters of rays through the box ``[lo, hi]`` (``tnear > tfar`` on a
    miss)."""
    with torch.no_grad():
        safe = torch.where(dirs == 0, torch.full_like(dirs, 1e-300), dirs)
        t1, t2 = (lo - origins) / safe, (hi - origins) / safe
    return torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)


def rays_box_minus_boxes(origins: torch.Tensor, dirs: torch.Tensor, solid, holes=(),
                         rotation=None) -> torch.Tensor:
    """First ``t > 0`` on the solid ``box \\ (hole_1 u hole_2 ...)`` (constructive solid
    geometry of boxes ``(center, half)`` in a frame ``X = rotation @ x``): the ray's interval
    through the solid box minus each hole's interval, kept as a set of intervals; the hit is
    the smallest interval start ``> 0`` (0 where the ray starts inside the solid)."""
    rot = torch.eye(3, dtype=torch.float64) if rotation is None else torch.as_tensor(
        rotation, dtype=torch.float64)
    o, d = origins @ rot, dirs @ rot

    def bounds(box):
        c, h = (torch.as_tensor(x, dtype=torch.float64) for x in box)
        return c - h, c + h

    lo, hi = _slab(o, d, *bounds(solid))
    pieces = [(lo, hi)]
    for hole in holes:
        h0, h1 = _slab(o, d, *bounds(hole))
        hit = h0 <= h1
        new = []
        for a, b in pieces:  # [a, b] minus [h0, h1] is [a, min(b, h0)] and [max(a, h1), b]
            new.append((a, torch.where(hit, torch.minimum(b, h0), b)))
            new.append((torch.where(hit, torch.maximum(a, h1), b), b))
        pieces = new
    best = torch.full(origins.shape[:-1], float("inf"), dtype=torch.float64)
    for a, b in pieces:
        live = (a < b) & (b > 0)
        best = torch.minimum(best, torch.where(live, a.clamp_min(0),
                                               torch.full_like(a, float("inf"))))
    return best


def trace_rays(cam: Camera, ray_fn) -> Hit:
    """Camera depth of the first hit of ``ray_fn(origins, dirs) -> t`` for every pixel (the
    ray at unit depth, so ``t`` is camera z)."""
    center, rays = pixel_rays(cam)
    dirs = rays.permute(0, 2, 3, 1)
    origins = center[:, None, None, :].expand_as(dirs)
    t = ray_fn(origins.reshape(-1, 3), dirs.reshape(-1, 3)).reshape(dirs.shape[:-1])
    return _finish(center, rays, t[:, None])


def held_by_faces(hit: Hit, ray_fn, center, half_extents, rotation=None,
                  offset: float = 1e-7) -> torch.Tensor:
    """``(B, 6, h, w)`` bool: whether face ``k`` (+X, -X, +Y, -Y, +Z, -Z) of the box holds
    the true surface point of each pixel: the face's inward orthographic ray reaches it
    before anything else, i.e. the ray from the point outward along the face's axis (started
    ``offset`` off the surface toward the camera) leaves the box without meeting the object.
    A point facing away from a face is not held by it (its outward ray re-enters the solid
    at once)."""
    center = torch.as_tensor(center, dtype=torch.float64)
    half = torch.as_tensor(half_extents, dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64) if rotation is None else torch.as_tensor(
        rotation, dtype=torch.float64)
    b, _, h, w = hit.points.shape
    on = hit.mask.permute(0, 2, 3, 1).reshape(-1)
    pts = hit.points.permute(0, 2, 3, 1).reshape(-1, 3)[on]
    # Start just off the surface toward the camera (outside the solid, also beside a wall
    # parallel to the face's axis, which the face then holds edge-on).
    eye = center_of(hit)
    back = eye.reshape(b, 1, 1, 3).expand(b, h, w, 3).reshape(-1, 3)[on] - pts
    start = pts + offset * back / back.norm(dim=-1, keepdim=True)
    local = (start - center) @ rot
    held = torch.zeros(b * h * w, 6, dtype=torch.bool)
    for k, (axis, sign) in enumerate((a, s) for a in range(3) for s in (1.0, -1.0)):
        direction = torch.zeros(3, dtype=torch.float64)
        direction[axis] = sign
        world_dir = (rot @ direction).expand_as(start)
        t = ray_fn(start, world_dir)
        held[on, k] = t > half[axis] - sign * local[:, axis]
    return held.reshape(b, h, w, 6).permute(0, 3, 1, 2) & hit.mask


def center_of(hit: Hit) -> torch.Tensor:
    """The camera centres ``(B, 3)`` of a :class:`Hit` (stored by :func:`_finish`)."""
    return hit.eye


def torus_fn(center, rotation, major: float, minor: float):
    """Exact signed distance of the torus of :func:`rays_torus`, on ``(N, 3)`` points."""
    center = torch.as_tensor(center, dtype=torch.float64)
    rot = torch.as_tensor(rotation, dtype=torch.float64)

    def fn(points: torch.Tensor) -> torch.Tensor:
        x = (points.to(torch.float64) - center) @ rot
        ring = torch.sqrt(x[:, 0] ** 2 + x[:, 2] ** 2) - major
        return torch.sqrt(ring ** 2 + x[:, 1] ** 2) - minor

    return fn


def box_minus_boxes_sdf(solid, holes=(), rotation=None):
    """Signed distance bound ``max(box, -hole_1, -hole_2, ...)`` of
    :func:`rays_box_minus_boxes`' solid, on ``(N, 3)`` points."""
    rot = torch.eye(3, dtype=torch.float64) if rotation is None else torch.as_tensor(
        rotation, dtype=torch.float64)

    def box(p, c, h):
        q = (p - torch.as_tensor(c, dtype=torch.float64)).abs() - torch.as_tensor(
            h, dtype=torch.float64)
        return q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)

    def fn(points: torch.Tensor) -> torch.Tensor:
        p = points.to(torch.float64) @ rot
        value = box(p, *solid)
        for hole in holes:
            value = torch.maximum(value, -box(p, *hole))
        return value

    return fn


def nonconvex_shapes() -> dict[str, dict]:
    """Test shapes with concavities, each ``dict(sdf, rays, box, target)``: ``sdf`` for
    ``object_from_sdf``, ``rays(origins, dirs) -> t`` its exact ray intersection, ``box`` the
    object's box (``center``, ``half_extents``, ``rotation``), ``target`` where cameras look.

    - ``two_spheres``: two overlapping spheres of different radii (a crease between them, and
      from the side each hides part of the other);
    - ``two_spheres_tilted``: the same in a box turned against the line of their centres;
    - ``torus``: a tilted torus (an inner wall seen through the hole, held only by the
      faces across the axis);
    - ``slot_block``: a block with a slot cut across its top (walls that no face sees head-on);
    - ``window_box``: a box with windows recessed into three faces (sharp edges where the
      faces meet; the object's box is the solid itself).
    """
    two_c, two_r = [[-0.35, 0.0, 0.0], [0.35, 0.1, 0.0]], [0.55, 0.5]
    torus_rot = rotation_matrix([1.0, 0.0, 0.3], 0.5)
    major, minor = 0.6, 0.22
    slot = (([0.0, 0.0, 0.0], [0.7, 0.4, 0.45]), [([0.05, 0.4, 0.0], [0.15, 0.22, 0.5])])
    windows = (([0.0, 0.0, 0.0], [0.5, 0.4, 0.45]),
               [([0.1, 0.0, 0.45], [0.2, 0.15, 0.12]), ([0.5, 0.1, 0.0], [0.1, 0.15, 0.2]),
                ([0.0, -0.4, 0.1], [0.2, 0.08, 0.15])])
    eye = torch.eye(3, dtype=torch.float64)
    # The two spheres again in a box turned against the line of their centres, so that from
    # some faces one sphere hides part of the other at an oblique angle.
    tilt = rotation_matrix([1.0, 2.0, 0.5], 0.6)
    local = torch.tensor(two_c, dtype=torch.float64) @ tilt
    radius = torch.tensor(two_r, dtype=torch.float64)[:, None]
    lo, hi = (local - radius).amin(0), (local + radius).amax(0)
    tilt_center = (tilt @ ((lo + hi) / 2)).tolist()
    tilt_half = ((hi - lo) / 2 + 0.02).tolist()
    return {
        "two_spheres": dict(
            sdf=spheres_sdf(two_c, two_r),
            rays=lambda o, d: rays_spheres(o, d, two_c, two_r),
            box=dict(center=[0.0, 0.05, 0.0], half_extents=[0.92, 0.62, 0.57], rotation=eye),
            target=[0.0, 0.05, 0.0]),
        "two_spheres_tilted": dict(
            sdf=spheres_sdf(two_c, two_r),
            rays=lambda o, d: rays_spheres(o, d, two_c, two_r),
            box=dict(center=tilt_center, half_extents=tilt_half, rotation=tilt),
            target=tilt_center),
        "torus": dict(
            sdf=torus_fn([0.0, 0.0, 0.0], torus_rot, major, minor),
            rays=lambda o, d: rays_torus(o, d, [0.0, 0.0, 0.0], torus_rot, major, minor),
            box=dict(center=[0.0, 0.0, 0.0], half_extents=[0.85, 0.245, 0.85],
                     rotation=torus_rot),
            target=[0.0, 0.0, 0.0]),
        "slot_block": dict(
            sdf=box_minus_boxes_sdf(*slot),
            rays=lambda o, d: rays_box_minus_boxes(o, d, *slot),
            box=dict(center=[0.0, 0.0, 0.0], half_extents=[0.72, 0.42, 0.47], rotation=eye),
            target=[0.0, 0.0, 0.0]),
        "window_box": dict(
            sdf=box_minus_boxes_sdf(*windows),
            rays=lambda o, d: rays_box_minus_boxes(o, d, *windows),
            box=dict(center=[0.0, 0.0, 0.0], half_extents=[0.5, 0.4, 0.45], rotation=eye),
            target=[0.0, 0.0, 0.0]),
    }


def held_metrics(out, truth: Hit, held: torch.Tensor, truth_color: torch.Tensor,
                 exclude: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Fidelity judged on the pixels whose true surface some face holds.

    ``held`` ``(B, 6, h, w)`` from :func:`held_by_faces`. Pixels whose true surface no face
    holds are left out of both masks (what a box of six height fields cannot represent);
    ``iou`` is the silhouette IoU over the rest, ``psnr`` the colour PSNR over held pixels
    both cover, ``wrong`` the number of held pixels whose colour is off by more than 0.1
    (max over channels) or that the render leaves empty. ``exclude`` ``(B, 1, h, w)``
    (optional, e.g. :func:`rim_band`) leaves further pixels out of the IoU.
    """
    held_any = held.any(dim=1, keepdim=True)
    judged = ~(truth.mask & ~held_any)
    if exclude is not None:
        judged = judged & ~exclude
    both = out.mask & held_any
    err = (out.color.double() - truth_color).abs().amax(1, keepdim=True)
    wrong = held_any & (~out.mask | (err > 0.1))
    return {"iou": iou(out.mask & judged, held_any & judged),
            "psnr": psnr(out.color, truth_color, both),
            "wrong": wrong.sum((1, 2, 3)), "held": held_any.sum((1, 2, 3))}


def rim_band(cam: Camera, ray_fn, center, half_extents, rotation=None, texel: float = 0.0,
             samples: int = 8) -> torch.Tensor:
    """``(B, 1, h, w)`` bool: the pixels whose held coverage (:func:`held_by_faces`, any
    face) changes when the pixel's sample point moves by half a texel on the screen.

    A face's rim is quantised to its texel grid: its last vertex lies anywhere within half
    a texel of the true silhouette, so whether a pixel centre that close to the silhouette
    is covered is not determined by the representation. The half texel (``texel``, world
    units) is projected at the distance of the box's centre from each camera; ``samples``
    offsets evenly around a circle of that radius are traced.
    """
    import math

    cam = cam.expand(cam.batch).to(torch.float64)
    eye = -(cam.R.transpose(-1, -2) @ cam.t[..., None])[..., 0]
    dist = (eye - torch.as_tensor(center, dtype=torch.float64)).norm(dim=-1)  # (B,)
    radius = 0.5 * texel * cam.K[:, 0, 0] / dist  # (B,) pixels

    def held_any(K):
        shifted = Camera(K, cam.R, cam.t, cam.size)
        hit = trace_rays(shifted, ray_fn)
        return held_by_faces(hit, ray_fn, center, half_extents, rotation).any(1, keepdim=True)

    base = held_any(cam.K)
    band = torch.zeros_like(base)
    for k in range(samples):
        angle = 2 * math.pi * k / samples
        K = cam.K.clone()
        # Sampling pixel (x + dx, y + dy) is sampling pixel (x, y) with the principal point
        # moved by (-dx, -dy).
        K[:, 0, 2] -= radius * math.cos(angle)
        K[:, 1, 2] -= radius * math.sin(angle)
        band |= held_any(K) != base
    return band
