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
"""

from __future__ import annotations

import torch

from reliefops import _validation as V
from reliefops.types import Camera, RenderResult

__all__ = ["SAMPLES", "sample_offsets", "subpixel_cameras", "resolve"]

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
    nearest = torch.zeros_like(mask[:, 0], dtype=torch.int64)  # (B, 1, h, w)
    for s in reversed(order):
        nearest = torch.where(mask[:, s], s, nearest)
    nearest = nearest[:, None]  # (B, 1, 1, h, w)
    any_drawn = mask.any(1)
    coords = _gather_samples(split(result.coords), nearest)
    coords = torch.where(any_drawn, coords, float("nan"))
    normal = None if result.normal is None else _gather_samples(split(result.normal), nearest)
    face = None if result.face is None else _gather_samples(split(result.face), nearest)
    return RenderResult(color=color.mean(1), depth=split(result.depth).amin(1), mask=any_drawn,
                        coords=coords, normal=normal, face=face, coverage=coverage)
