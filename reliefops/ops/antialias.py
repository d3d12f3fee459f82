"""Antialiasing by supersampling: sub-pixel sample patterns and the resolve of their renders.

Convention:
    A pixel ``(row y, col x)`` covers ``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]`` (OpenCV
    pixel centres at integers).  Sample ``s`` of a pattern sits at ``(x + ox_s, y + oy_s)``,
    ``(ox, oy)`` in pixels, ``x`` first.  A camera sees that sample at its own pixel
    ``(x, y)`` once its principal point moves by ``(-ox, -oy)``: ``cx' = cx - ox``,
    ``cy' = cy - oy``, so every sample of every pixel is drawn by one more view in the batch
    (item ``b * S + s``).

Patterns (fixed, so renders are deterministic):

- ``S = 1``: the pixel centre.
- ``S = 4``: the rotated grid (RGSS) ``(1/8, 3/8)``, ``(3/8, -1/8)``, ``(-1/8, -3/8)``,
  ``(-3/8, 1/8)``: four distinct x and four distinct y offsets, so near-horizontal and
  near-vertical edges get four coverage levels.
- ``S = 16``: the Hammersley set ``x = (k + 1/2) / 16 - 1/2``, ``y = r(k) + 1/32 - 1/2``
  (``r`` the base-2 radical inverse of ``k`` on 4 bits, ``k`` in ``0..15``): sixteen
  distinct x and y offsets, one sample in every elementary interval of area 1/16 (a
  (0, 4, 2)-net).  An ordered 4 x 4 grid gives edges near the axes only four coverage
  levels, and a sheared lattice (the rotated grid extended to 16) fails edges along its
  own lattice directions: on the test scenes' silhouettes (tests/test_antialias.py) the
  coverage is within 0.1 of the truth on 98.9 % of edge pixels with this set, 98.3 % with
  the lattice, 96.2 % with Direct3D's 16x MSAA pattern.

The resolve (:func:`resolve`):

- ``color``: the mean over the samples, 0 for those that saw nothing, so it is premultiplied
  by the coverage (the coverage-weighted mean of the colours seen, times the coverage), as
  ``composite`` expects;
- ``coverage`` (``RenderResult.alpha``): the fraction of the samples that drew relief;
- ``mask``: any sample drew relief;
- ``depth``: the nearest sample's camera depth (``+inf`` where none drew);
- ``coords``, ``normal``, ``face``: of the drawn sample nearest the pixel centre (ties in the
  pattern's order), so they stay a texel the pixel really sees.

Edge gradients (:func:`edge_gradients`, docs/gradients.md): a sample's visibility is a step
function of the geometry, so the resolve alone gives the coverage no gradient.  Where a
geometric input asks for one, ``render`` adds to ``color`` and ``coverage`` a term whose value
is exactly zero and whose gradient is the motion of the silhouettes and occlusion boundaries
between neighbouring samples (nvdiffrast's analytic antialiasing, Laine et al. 2020, as a
gradient only): the forward value stays the resolve's, bit for bit.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops.types import Camera, ReliefFrame, ReliefTexture, RenderResult

__all__ = ["SAMPLES", "sample_offsets", "subpixel_cameras", "resolve", "edge_gradients",
           "surface_pixels", "project_surface_points"]

# Two neighbouring samples that both see relief are on one continuous surface when their
# source texels are at most this far apart (per axis, texels); farther, an occlusion boundary
# lies between them (the offset-map fetch's rule, reliefops.ops.fetch._CONTINUITY_TEXELS).
CONTINUITY_TEXELS = 2.5

SAMPLES = (1, 4, 16)


def sample_offsets(samples: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """The ``(S, 2)`` sub-pixel offsets ``(ox, oy)`` of the ``S``-sample pattern, in pixels
    from the pixel centre, ``x`` first (see the module docstring).

    Example:
        >>> sample_offsets(4)
        tensor([[ 0.1250,  0.3750],
                [ 0.3750, -0.1250],
                [-0.1250, -0.3750],
                [-0.3750,  0.1250]], dtype=torch.float64)
    """
    V.check_choice("render", "samples", samples, SAMPLES)
    if samples == 1:
        points = [(0.0, 0.0)]
    elif samples == 4:
        points = [(0.125, 0.375), (0.375, -0.125), (-0.125, -0.375), (-0.375, 0.125)]
    else:
        points = [((k + 0.5) / 16 - 0.5, int(f"{k:04b}"[::-1], 2) / 16 + 1 / 32 - 0.5)
                  for k in range(16)]
    return torch.tensor(points, dtype=dtype, device=device)


def subpixel_cameras(cam: Camera, batch: int, samples: int) -> Camera:
    """``cam`` (batch ``batch`` or 1) as ``batch * samples`` cameras, item ``b * S + s``
    seeing sample ``s`` of every pixel at that pixel (principal point moved by minus the
    offset)."""
    cam = cam.expand(batch)
    # item b * S + s: a batch of one broadcasts, a larger one repeats each camera S times
    views = cam.expand(samples) if batch == 1 else cam.repeat_interleave(samples)
    offsets = sample_offsets(samples, cam.K.dtype, cam.K.device).repeat(batch, 1)  # (B*S, 2)
    return views.with_principal_offset(offsets)


def _gather_samples(value: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``value`` ``(B, S, C, h, w)`` at sample ``index`` ``(B, 1, 1, h, w)`` -> ``(B, C, h,
    w)``."""
    return value.gather(1, index.expand(-1, -1, value.shape[2], -1, -1))[:, 0]


def resolve(result: RenderResult, batch: int, samples: int) -> RenderResult:
    """One pixel from the ``samples`` sub-pixel renders of every view: ``result`` has batch
    ``batch * samples`` (item ``b * S + s``), the output batch ``batch`` (see the module
    docstring for what each field becomes)."""
    if samples == 1:
        return result

    def split(x):
        return None if x is None else x.reshape(batch, samples, *x.shape[1:])

    mask = split(result.mask)
    color = split(result.color)
    dtype = color.dtype
    coverage = mask.sum(1, dtype=dtype) / samples
    offsets = sample_offsets(samples, torch.float64)
    # The drawn sample nearest the centre: walk the samples from the farthest to the nearest
    # (ties: the pattern's order), each drawn one replacing the choice (S passes over the
    # image; an argmin over the sample dimension of an integer key costs ~10x more).
    order = torch.argsort((offsets * offsets).sum(1), stable=True).tolist()
    # (int8 while walking: an eighth of int64's memory traffic; gather wants int64 after)
    nearest = torch.zeros_like(mask[:, 0], dtype=torch.int8)  # (B, 1, h, w)
    for s in reversed(order):
        nearest = torch.where(mask[:, s], s, nearest)
    nearest = nearest.long()[:, None]  # (B, 1, 1, h, w)
    any_drawn = coverage > 0
    coords = _gather_samples(split(result.coords), nearest)
    coords = torch.where(any_drawn, coords, float("nan"))
    normal = None if result.normal is None else _gather_samples(split(result.normal), nearest)
    face = None if result.face is None else _gather_samples(split(result.face), nearest)
    return RenderResult(color=color.mean(1), depth=split(result.depth).amin(1), mask=any_drawn,
                        coords=coords, normal=normal, face=face, coverage=coverage)


def project_surface_points(points: torch.Tensor, drawn: torch.Tensor, cam: Camera
                           ) -> torch.Tensor:
    """``(N, 2, h, w)`` pixels ``(x, y)`` of world points ``(N, 3, h, w)`` seen by ``cam``
    (batch ``N`` or 1); empty samples (``drawn`` False) get a finite placeholder."""
    cam = cam.expand(points.shape[0]).to(dtype=points.dtype)
    homogeneous = torch.einsum("bij,bjhw->bihw", cam.K @ cam.R, points) + (
        cam.K @ cam.t[..., None])[:, :, :, None]
    z = homogeneous[:, 2:3]
    # A drawn sample's point is in front of the camera; the guard keeps empty samples' (and
    # their zero gradients') arithmetic finite.
    safe_z = torch.where(drawn & (z > 0), z, torch.ones_like(z))
    return homogeneous[:, :2] / safe_z


def surface_pixels(result: RenderResult, tex: ReliefTexture, frame: ReliefFrame,
                   cam: Camera) -> torch.Tensor:
    """``(N, 2, h, w)`` pixel ``(x, y)`` of the surface point each sample of ``render``'s
    ``result`` sees, as a function of the geometry with that point held fixed on the relief:
    source ``(u, v)`` detached, its displacement the bilinear (border-clamped) height of
    ``tex`` there.  Its value is the pixel itself; its gradient is the screen-space velocity
    of the surface point (and so of the silhouette edge through it: an edge of the relief is
    made of surface points).  Empty samples get a finite placeholder, unused downstream."""
    drawn = result.mask
    dtype = result.color.dtype
    coords = torch.where(drawn, result.coords, torch.zeros_like(result.coords)).detach()
    height, width = tex.size
    batch = coords.shape[0]
    grid = torch.stack([coords[:, 0] * (2.0 / width) - 1.0,
                        coords[:, 1] * (2.0 / height) - 1.0], dim=-1)
    d = F.grid_sample(V.broadcast_batch(tex.displacement.to(dtype), batch), grid,
                      mode="bilinear", padding_mode="border", align_corners=False)
    frame = frame.expand(batch).to(dtype=dtype)

    def column(vector):  # (N, 3) -> (N, 3, 1, 1)
        return vector[:, :, None, None]

    points = (column(frame.origin) + coords[:, 0:1] / width * column(frame.u_axis)
              + coords[:, 1:2] / height * column(frame.v_axis) + d * column(frame.height))
    return project_surface_points(points, drawn, cam)


def _inner_neighbours(motion, mask, coords, axis: int):
    """Each sample's neighbour's ``motion`` before and after it along ``axis``, where that
    neighbour sees the same continuous surface (else the sample's own motion, no
    extrapolation)."""
    n = motion.shape[axis]
    neighbours = []
    for step in (-1, 1):
        # the neighbour at offset `step`, the image's edge replicated (its own sample)
        index = (torch.arange(n, device=motion.device) + step).clamp(0, n - 1)

        def at(x, index=index):
            return x.index_select(axis, index)

        same = at(mask) & mask & ((at(coords) - coords).abs().amax(1, keepdim=True)
                                  <= CONTINUITY_TEXELS)
        neighbours.append(torch.where(same, at(motion), motion))
    return neighbours


def _edge_terms(color, mask, depth, coords, motion, mixed, axis: int):
    """The zero-valued edge terms of the neighbour pairs along ``axis`` (-1: horizontal, x;
    -2: vertical, y) of ``(N, C, h, w)`` sample images: ``(color term, coverage term)`` on
    the pixel of each pair the edge lies in (``mixed`` ``(N, 1, h, w)``: the pixels whose
    samples straddle a boundary)."""
    n = color.shape[axis]

    def first(x):
        return x.narrow(axis, 0, n - 1)

    def second(x):
        return x.narrow(axis, 1, n - 1)

    drawn_a, drawn_b = first(mask), second(mask)
    jump = (first(coords) - second(coords)).abs().amax(1, keepdim=True) > CONTINUITY_TEXELS
    silhouette = drawn_a != drawn_b
    boundary = silhouette | (drawn_a & drawn_b & jump)
    # The nearer sample's surface owns the edge (an empty sample is at +inf); the edge moves
    # with that surface's points.  Front first in the pair: the edge lies after it along the
    # axis, so the front grows by the edge's motion; front second: by minus it.
    front_first = first(depth) < second(depth)
    sign = torch.where(front_first, 1.0, -1.0).to(color.dtype)
    # The edge lies between the samples, on average half way: the front's motion there, by
    # linear extrapolation from the front sample and its neighbour on the far side from the
    # edge (where that one sees the same surface).  The front sample's own motion, always
    # nearer the front's inside, would bias an expanding or shrinking silhouette inwards.
    inner = _inner_neighbours(motion, mask, coords, axis)
    velocity = torch.where(front_first, 1.5 * first(motion) - 0.5 * first(inner[0]),
                           1.5 * second(motion) - 0.5 * second(inner[1])) * sign
    front_color = torch.where(front_first, first(color), second(color))
    back_color = torch.where(front_first, second(color), first(color))
    zero = torch.zeros((), dtype=color.dtype, device=color.device)
    color_term = torch.where(boundary, (front_color - back_color).detach() * velocity, zero)
    coverage_term = torch.where(silhouette, velocity, zero)

    # The edge lies in the pixel of the pair that its samples show straddling a boundary
    # (``mixed``); where both or neither do, half to each.
    mixed_a, mixed_b = first(mixed), second(mixed)
    share = torch.where(mixed_a == mixed_b, 0.5, torch.where(mixed_a, 1.0, 0.0)).to(color.dtype)
    after, before = ([0, 1, 0, 0], [1, 0, 0, 0]) if axis == -1 else ([0, 0, 0, 1], [0, 0, 1, 0])

    def split(term):
        return F.pad(term * share, after) + F.pad(term * (1 - share), before)

    return split(color_term), split(coverage_term)


def edge_gradients(result: RenderResult, pixels: torch.Tensor, batch: int, samples: int,
                   continuity: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-valued ``(color, coverage)`` terms ``(B, C, h, w)``, ``(B, 1, h, w)`` whose
    gradient is that of the box-filtered colour and coverage through the motion of the
    silhouettes and occlusion boundaries (nvdiffrast's analytic antialiasing, Laine et al.
    2020, section 4, reduced to its gradient).

    Every sub-pixel sample image (one of ``result``'s ``B * S`` items, item ``b * S + s``)
    is a point-sampled image with one sample per pixel.  Between two neighbouring samples
    ``a, b`` one pixel apart along ``x`` (likewise ``y``) that straddle a silhouette (one
    drawn, one empty) or an occlusion boundary (both drawn, source texels more than
    :data:`CONTINUITY_TEXELS` apart), the edge belongs to the nearer sample's surface ``f``
    and moves with it; with ``x_f`` the pixel of the surface point ``f`` sees (``pixels``,
    :func:`surface_pixels`), the front's share of the segment grows by ``dx_f`` per unit of
    the geometry (``-dx_f`` where the front is the second of the pair), ``x_f``
    extrapolated along the front surface from its sample half a pixel on, to the pair's
    midpoint (where the edge lies on average).  Summed over rows (a row is one pixel high),
    ``sum sg dx_f`` is ``oint v_x n_x dl``; the ``y`` pairs give ``oint v_y n_y dl``:
    together the change of the front's area, with no edge normal needed.  So

    ``color += (1 / S) sum_pairs (c_f - c_b) sg dx_f`` and
    ``coverage += (1 / S) sum_silhouettes sg dx_f``

    with ``dx_f = x_f - detach(x_f)`` (value 0), ``c_f, c_b`` the two samples' colours
    (detached) and ``sg`` the sign above, on the pixel of the pair whose samples straddle the
    boundary (half on each where both or neither do).  Pairs need both samples in the image:
    an edge inside the outermost row or column of pixels gets only the part of its gradient
    that its pairs with samples inside the image see.

    Args:
        result: the ``B * S`` sub-pixel renders (before :func:`resolve`).
        pixels: ``(B * S, 2, h, w)`` the pixel of the surface point each sample sees, held
            fixed on the surface (:func:`surface_pixels` for ``render``'s results); its value
            is not used, only its gradient.
        batch: ``B``.
        samples: ``S``.
        continuity: ``(B * S, K, h, w)`` what two neighbouring drawn samples are compared by
            (more than :data:`CONTINUITY_TEXELS` apart in any channel: an occlusion
            boundary), in texels; default ``result.coords`` (one texture's source texels).

    Returns:
        ``(color_term, coverage_term)``: add them to the resolve's ``color`` and ``coverage``.
    """
    motion = pixels - pixels.detach()  # value 0: only its gradient is used
    color, mask, depth = result.color, result.mask, result.depth
    coords = result.coords if continuity is None else continuity
    coords = torch.nan_to_num(coords, nan=0.0).detach()
    # The pixels whose samples straddle a boundary: some drawn and some not, or drawn samples
    # whose source texels are farther apart than one continuous surface's.
    drawn = mask.reshape(batch, samples, 1, *mask.shape[2:])
    seen = coords.reshape(batch, samples, *coords.shape[1:])
    spread = (torch.where(drawn, seen, -torch.inf).amax(1)
              - torch.where(drawn, seen, torch.inf).amin(1))
    partial = drawn.any(1) & ~drawn.all(1)
    mixed = partial | (drawn.any(1) & (spread.amax(1, keepdim=True) > CONTINUITY_TEXELS))
    mixed = mixed.repeat_interleave(samples, 0)
    color_x, coverage_x = _edge_terms(color, mask, depth, coords, motion[:, 0:1], mixed, -1)
    color_y, coverage_y = _edge_terms(color, mask, depth, coords, motion[:, 1:2], mixed, -2)

    def mean(term):
        return term.reshape(batch, samples, *term.shape[1:]).mean(1)

    return mean(color_x + color_y), mean(coverage_x + coverage_y)
