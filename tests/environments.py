"""Analytic environments and mirrors for the reflection tests and benchmarks/quality.py.

Environments are functions of unit directions ``(P, 3)`` float64 -> colours ``(P, 3)``;
:func:`cube_of` samples one into a :class:`reliefops.CubeMap` through its texel centres.
"""

from __future__ import annotations

import math

import torch

import reliefops as ro
from reliefops.ops import cubemap as cm
from tests.scenes import psnr

__all__ = ["checker_environment", "star_environment", "cube_of", "bumpy_mirror",
           "mirror_sphere", "openimageio_comparison"]

F64 = torch.float64


def checker_environment(directions: torch.Tensor) -> torch.Tensor:
    """A high-contrast, smooth-edged checker in longitude and latitude ``(P, 3) -> (P, 3)``:
    ten cells per half turn."""
    d = directions / directions.norm(dim=-1, keepdim=True)
    longitude = torch.atan2(d[:, 0], d[:, 2])
    latitude = torch.asin(d[:, 1].clamp(-1, 1))
    value = 0.5 + 0.45 * torch.tanh(4 * torch.sin(10 * longitude) * torch.sin(10 * latitude))
    return torch.stack([value, 0.2 + 0.6 * value, 1 - 0.9 * value], dim=1)


_STARS = 200


def star_environment(directions: torch.Tensor) -> torch.Tensor:
    """A dim sky with 200 small bright stars (Gaussian spots of 1.2 degrees on a Fibonacci
    sphere) ``(P, 3) -> (P, 3)``: what a curved mirror turns into single-pixel speckles when
    each pixel looks up one direction."""
    d = directions / directions.norm(dim=-1, keepdim=True)
    k = torch.arange(_STARS, dtype=F64) + 0.5
    z = 1 - 2 * k / _STARS
    phi = k * math.pi * (3 - math.sqrt(5))
    r = torch.sqrt(1 - z * z)
    centres = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)
    width = 1 - math.cos(math.radians(1.2))
    spots = torch.cat([torch.exp((chunk @ centres.T - 1) / width).sum(1)
                       for chunk in d.split(65536)]).clamp(0, 1)
    value = 0.25 + 0.15 * d[:, 1] + 0.75 * spots
    return torch.stack([value, value, 0.9 * value + 0.1], dim=1)


def cube_of(environment, size: int) -> ro.CubeMap:
    directions = cm.face_directions(size, dtype=F64)               # (6, 3, S, S)
    points = directions.permute(0, 2, 3, 1).reshape(-1, 3)
    colours = environment(points).reshape(6, size, size, -1).permute(0, 3, 1, 2)
    return ro.CubeMap(colours[None].contiguous())


def bumpy_mirror(size: int = 48):
    """Smooth Gaussian bumps with their exact normal map (tangent frame)."""
    coords = (torch.arange(size, dtype=F64) + 0.5) / size
    y, x = torch.meshgrid(coords, coords, indexing="ij")
    height_scale = 0.25
    displacement = torch.zeros_like(x)
    d_dx = torch.zeros_like(x)
    d_dy = torch.zeros_like(x)
    for cx, cy, sigma, amp in [(0.3, 0.35, 0.12, 0.9), (0.7, 0.3, 0.08, 0.7),
                               (0.55, 0.7, 0.15, 0.8), (0.2, 0.8, 0.07, 0.5)]:
        g = amp * torch.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
        displacement = displacement + g
        d_dx = d_dx - g * (x - cx) / sigma ** 2
        d_dy = d_dy - g * (y - cy) / sigma ** 2
    # X = x u + y v + d h with unit u, v and |h| = height_scale: n ~ (-s d_x, -s d_y, 1)
    normal = torch.stack([-height_scale * d_dx, -height_scale * d_dy, torch.ones_like(x)])
    normal = normal / normal.norm(dim=0, keepdim=True)
    color = torch.full((1, 3, size, size), 0.5, dtype=F64)
    tex = ro.ReliefTexture(color, displacement.clamp(0, 1)[None, None], normal=normal[None])
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F64), (1.0, 1.0),
                                     height_scale=height_scale)
    return tex, frame


def mirror_sphere(size: int, n: int, focal: float):
    """Mirror directions ``(n * n, 3, size, size)`` and hits ``(n * n, 1, size, size)`` of
    a unit mirror sphere at the origin seen from ``(0, 0, -3)`` along ``+z``, at the ``n x n``
    ordered sub-pixel positions of every pixel (analytic: ray-sphere intersection)."""
    centre = (size - 1) / 2
    ys, xs = torch.meshgrid(torch.arange(size, dtype=F64), torch.arange(size, dtype=F64),
                            indexing="ij")
    eye = torch.tensor([0.0, 0.0, -3.0], dtype=F64)
    directions, hits = [], []
    for i in range(n):
        for j in range(n):
            ox, oy = (j + 0.5) / n - 0.5, (i + 0.5) / n - 0.5
            d = torch.stack([(xs + ox - centre) / focal, (ys + oy - centre) / focal,
                             torch.ones_like(xs)], dim=-1)
            d = d / d.norm(dim=-1, keepdim=True)
            b = (d * eye).sum(-1)
            disc = b * b - ((eye * eye).sum() - 1)
            along = -b - torch.sqrt(disc.clamp_min(0))
            normal = eye + along[..., None] * d
            mirrored = d - 2 * (normal * d).sum(-1, keepdim=True) * normal
            directions.append(mirrored.permute(2, 0, 1))
            hits.append((disc > 0)[None])
    return torch.stack(directions), torch.stack(hits)


def openimageio_comparison(folder, oiio) -> dict[str, float]:
    """OpenImageIO's ``TextureSystem.environment`` against the filtered cube-map lookup on a
    mirror sphere in the analytic checker: PSNR (dB) of each against the 8 x 8 box-filtered
    truth, over the pixels whose whole area sees the sphere.

    The lat-long map (128 x 256, float32) is mip-mapped by ``make_texture`` into
    ``folder``; both lookups get the same R, dR/dx and dR/dy (:func:`reliefops.ops.cubemap.
    direction_derivatives`).  Returns ``{"filtered", "oiio", "point", "filtered_vs_oiio"}``.
    """
    height = 128
    s = ((torch.arange(2 * height, dtype=F64) + 0.5) / (2 * height))[None].expand(height, -1)
    t = ((torch.arange(height, dtype=F64) + 0.5) / height)[:, None].expand(-1, 2 * height)
    directions = cm.latlong_to_direction(s.reshape(1, -1), t.reshape(1, -1))  # (1, 3, P)
    latlong = checker_environment(directions[0].T).T.reshape(1, 3, height, 2 * height)
    latlong = latlong.float().double()  # what the float32 file holds
    path = str(folder / "env.exr")
    pixels = latlong[0].permute(1, 2, 0).float().numpy()
    if not oiio.ImageBufAlgo.make_texture(oiio.MakeTxEnvLatl, oiio.ImageBuf(pixels), path,
                                          oiio.ImageSpec()):
        raise RuntimeError(f"make_texture failed: {oiio.geterror()}")
    size, focal = 64, 80.0
    sub, sub_hits = mirror_sphere(size, 8, focal)
    values = checker_environment(sub.permute(0, 2, 3, 1).reshape(-1, 3))
    truth = (values.reshape(64, size, size, 3).permute(0, 3, 1, 2) * sub_hits).mean(
        0, keepdim=True)
    centre, hit = mirror_sphere(size, 1, focal)
    inside = sub_hits.all(0, keepdim=True) & hit
    cube = ro.CubeMap.from_latlong(latlong, 64)
    ours = cm.sample_cubemap_filtered(cube.faces, centre, hit)
    point = cm.sample_cubemap(cube.faces, centre)
    dRdx, dRdy = cm.direction_derivatives(centre, hit)
    system = oiio.TextureSystem()
    options = oiio.TextureOpt()
    options.interpmode = oiio.InterpMode.Bilinear
    theirs = torch.zeros_like(ours)
    for row, col in torch.nonzero(inside[0, 0]).tolist():
        theirs[0, :, row, col] = torch.tensor(system.environment(
            path, options, centre[0, :, row, col].tolist(), dRdx[0, :, row, col].tolist(),
            dRdy[0, :, row, col].tolist(), 3), dtype=F64)
    figures = {name: float(psnr(image, truth, inside)[0])
               for name, image in (("filtered", ours), ("oiio", theirs), ("point", point))}
    figures["filtered_vs_oiio"] = float(psnr(ours, theirs, inside)[0])
    return figures
