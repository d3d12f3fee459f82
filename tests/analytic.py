"""Analytic ray-traced truth for relief objects: spheres, unions of spheres, superellipsoids,
planes.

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
           "psnr", "iou", "compare", "depth_edges"]


@dataclass
class Hit:
    """``depth (B, 1, h, w)`` camera z (+inf on a miss), ``points (B, 3, h, w)`` (NaN on a
    miss), ``mask (B, 1, h, w)`` bool."""

    depth: torch.Tensor
    points: torch.Tensor
    mask: torch.Tensor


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
    return Hit(s, points, mask)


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
