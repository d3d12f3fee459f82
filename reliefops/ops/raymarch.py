"""Per-pixel ray / height-field search: ``method="raymarch"``, the modern successor.

Relief mapping as fragment shaders later did it (Policarpo, Oliveira and Comba 2005): no
pre-warp at all; every pixel marches its own ray through the relief volume, a linear search
for the first step that ends below the surface followed by a binary search for the crossing.
It needs no offset map and handles every viewpoint the height field allows (a camera inside
the relief volume included), at a cost proportional to pixels x steps.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops.engines import raymarch_cpu
from reliefops.ops.fetch import pixel_rays
from reliefops.ops.prewarp import _plane_basis, frame_coordinates, viewer_in_front, viewer_sign
from reliefops.types import Camera, ReliefFrame, ReliefTexture

__all__ = ["raymarch_surface", "march_setup"]

# Rays per chunk: bounds the (steps x rays) working set of the linear search.
_CHUNK_SAMPLES = 1 << 22
_SLAB_EPS = 1e-4


def _height_at(disp: torch.Tensor, valid: torch.Tensor | None, u: torch.Tensor, v: torch.Tensor,
               batch_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear, border-clamped displacement at texel coordinates (any shape per item), and
    whether a surface exists there (inside the quad and, with a mask, its nearest texel is
    not empty)."""
    height, width = disp.shape[-2:]
    # grid_sample per batch item: positions of shape (B, N) -> (B, 1, N, 2)
    grid = torch.stack([u * (2.0 / width) - 1.0, v * (2.0 / height) - 1.0], dim=-1)[:, None]
    d = F.grid_sample(disp[batch_index], grid, mode="bilinear", padding_mode="border",
                      align_corners=False)[:, 0, 0]
    inside = (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    if valid is not None:
        texel_u = u.floor().clamp(0, width - 1).long()
        texel_v = v.floor().clamp(0, height - 1).long()
        flat = valid[batch_index].flatten(1)
        inside = inside & torch.gather(flat, 1, (texel_v * width + texel_u).flatten(1)).reshape(
            u.shape)
    return d, inside


def _implicit_hit(t_hit, hit, point, disp, batch_index, sign, span, steps):
    """The hit parameters ``t_hit`` with the gradient of the implicit function theorem.

    At a crossing ``g(t) = sign (p_z(t) - d(p_u(t), p_v(t))) = 0``, so ``dt = -dg / g'(t)``:
    one Newton step ``t - (g - g.detach()) / g'`` keeps the value and gives the exact
    first-order gradient w.r.t. the displacement and the ray (camera).  ``g'`` comes from a
    central difference along the ray (a tenth of a search step), detached; where it is
    near zero (a grazing ray) the step is skipped.
    """
    t_hit = t_hit.detach()
    g = sign * (point(t_hit)[:, 2] - _height_at(disp, None, point(t_hit)[:, 0],
                                                 point(t_hit)[:, 1], batch_index)[0])
    with torch.no_grad():
        eps = (span / steps * 0.1).clamp_min(1e-12)
        ahead, behind = point(t_hit + eps), point(t_hit - eps)
        g_ahead = sign * (ahead[:, 2] - _height_at(disp, None, ahead[:, 0], ahead[:, 1],
                                                   batch_index)[0])
        g_behind = sign * (behind[:, 2] - _height_at(disp, None, behind[:, 0], behind[:, 1],
                                                     batch_index)[0])
        slope = (g_ahead - g_behind) / (2 * eps)
        usable = hit & (slope.abs() > 1e-9)
        slope = torch.where(usable, slope, torch.ones_like(slope))
    correction = torch.where(usable, (g - g.detach()) / slope, torch.zeros_like(g))
    return t_hit - correction


def march_setup(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, side: str,
                steps_per_texel: float, for_kernel: bool = False) -> dict:
    """The rays of :func:`raymarch_surface` in the frame's coordinates and the segment of each
    inside the relief's box; shared by the torch search and the compiled one
    (:mod:`reliefops.engines.raymarch_cpu`) so both search exactly the same samples.

    Returns:
        dict: ``eye`` ``(B, 3)`` and ``delta`` ``(B, 3, N)`` (``p(t) = eye + t delta``, ``t``
        the camera depth, ``N = h w``), ``t_enter``, ``t_exit``, ``live`` ``(B, N)``,
        ``fractions`` ``(S + 1,)`` (the linear search's samples along each segment),
        ``steps`` ``S``, ``sign`` (+1 front, -1 back) and ``batch``; in ``tex``'s dtype.
        With ``for_kernel=True`` neither the rays nor their segments are formed
        (``delta``, ``t_enter``, ``t_exit``, ``live`` absent): ``ray_matrix`` ``(B, 3, 3)``
        float64 (``delta = ray_matrix (x, y, 1)`` at pixel ``(x, y)``) and ``in_front``
        ``(B,)`` (the cameras that see the relief's side) are given instead, for the
        compiled engine to form and clip them
        (:func:`reliefops.engines.raymarch_cpu.pixel_deltas`, :func:`clip_to_box`'s
        arithmetic compiled in :func:`reliefops.engines.raymarch_cpu.clip_to_box`).
    """
    op = "render"
    sign = viewer_sign(side)
    if not (steps_per_texel > 0):
        V.fail(op, "steps_per_texel", "> 0", repr(steps_per_texel))
    batch = V.check_batch(op, {"tex": tex.batch, "frame": frame.batch, "cam": cam.batch})
    dtype, device = tex.dtype, tex.device
    height, width = tex.size
    # A fixed number of steps from the texture's size alone (a segment inside the quad
    # advances at most max(W, H) texels along its dominant axis), so every ray is searched
    # the same way whatever else is in the batch: batched == looped.
    steps = max(8, math.ceil(steps_per_texel * max(height, width)))
    if for_kernel and all(x.device.type == "cpu" for x in (
            tex.displacement, frame.origin, frame.u_axis, frame.v_axis, frame.height, cam.K,
            cam.R, cam.t)):
        # The compiled engine's set-up: the same solve and inverses in float64, compiled,
        # from the frame and camera in the texture's dtype (as a dozen small torch ops
        # right after a render it took a tenth of the 256x256 ray-march).
        eye, ray_matrix, in_front = _kernel_setup(frame, cam, tex.size, dtype, batch, sign)
        return {"eye": eye, "fractions": _fractions(steps, dtype), "steps": steps,
                "sign": sign, "batch": batch, "in_front": in_front, "ray_matrix": ray_matrix}
    frame = frame.expand(batch).to(dtype=dtype, device=device)
    cam = cam.expand(batch).to(dtype=dtype, device=device)
    out_h, out_w = cam.size
    # Rays in the frame's own coordinates (u, v in texels, d in fractions of `height`):
    # p(t) = eye + t * delta, t = camera depth.
    # (In float64, then rounded: a batched float32 einsum rounds differently from a single
    # one, and the search would amplify that into batched != looped.)
    eye = frame_coordinates(frame.to(torch.float64), cam.center.double(),
                            tex.size).to(dtype)
    basis_inv = torch.linalg.inv(_plane_basis(frame, tex.size).double())
    in_front = viewer_in_front(eye[:, 2], sign)

    fractions = torch.linspace(0, 1, steps + 1, dtype=dtype, device=device)
    rays = {"eye": eye, "fractions": fractions, "steps": steps, "sign": sign,
            "batch": batch, "in_front": in_front}
    if for_kernel:
        # pixel_rays' matrix R^T K^-1, in float64 as there, after the frame's inverse basis
        cam64 = cam.to(torch.float64)
        rays["ray_matrix"] = basis_inv @ (cam64.R.transpose(-1, -2)
                                          @ torch.linalg.inv(cam64.K))
        return rays
    delta = torch.einsum("bij,bjhw->bihw", basis_inv,
                         pixel_rays(cam.to(torch.float64), torch.float64, device))
    rays["delta"] = delta = delta.flatten(2).to(dtype)  # (B, 3, N)
    rays["t_enter"], rays["t_exit"], rays["live"] = clip_to_box(eye, delta, tex.size, in_front)
    return rays


def _kernel_setup(frame: ReliefFrame, cam: Camera, size: tuple[int, int], dtype,
                  batch: int, sign: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`march_setup`'s ``eye`` ``(B, 3)`` (in ``dtype``), ``ray_matrix`` and
    ``in_front`` for CPU tensors, by the compiled
    :func:`reliefops.engines.raymarch_cpu.view_setup` on the frame's and camera's values in
    ``dtype`` (as the torch set-up casts them): the torch set-up's arithmetic
    (:func:`reliefops.ops.prewarp.frame_coordinates`'s solve, the inverses, the products) to
    a few ulps; ``in_front`` decided on the eye as rounded to ``dtype``, as there."""
    as_dtype = _NUMPY_DTYPES.get(dtype)
    if as_dtype is None:
        as_dtype = torch.empty((), dtype=dtype).numpy().dtype
    arrays = [x.detach().numpy().astype(as_dtype, copy=False)
              for x in (frame.origin, frame.u_axis, frame.v_axis, frame.height, cam.R, cam.t,
                        cam.K)]
    eye, matrix = raymarch_cpu.view_setup(*arrays, size, batch)
    eye = eye.astype(as_dtype)
    return (torch.from_numpy(eye), torch.from_numpy(matrix),
            torch.from_numpy(viewer_in_front(eye[:, 2], sign)))


_NUMPY_DTYPES = {torch.float32: np.dtype(np.float32), torch.float64: np.dtype(np.float64)}


# The linear search's fractions of the compiled engine's set-up, by (steps, dtype): the
# values torch.linspace gives (read only).
_FRACTIONS: dict = {}


def _fractions(steps: int, dtype) -> torch.Tensor:
    """``torch.linspace(0, 1, steps + 1, dtype=dtype)`` (CPU), kept between calls."""
    key = (steps, dtype)
    kept = _FRACTIONS.get(key)
    if kept is None:
        if len(_FRACTIONS) > 16:
            _FRACTIONS.clear()
        kept = _FRACTIONS[key] = torch.linspace(0, 1, steps + 1, dtype=dtype)
    return kept


def clip_to_box(eye: torch.Tensor, delta: torch.Tensor, size: tuple[int, int],
                in_front: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The segment of each ray ``eye + t delta`` in front of the camera and inside the
    relief's box: the quad ``[0, W] x [0, H]`` in ``u, v`` and the slab ``0 <= d <= 1``,
    taken a hair (``_SLAB_EPS``) thicker so the first sample is strictly on the viewer's
    side even where the relief touches ``d = 0`` or ``1`` (slab clipping per axis).

    Args:
        eye: ``(B, 3)``; delta: ``(B, 3, N)``; size: ``(H, W)``; in_front: ``(B,)`` bool,
            the cameras that see the relief's side (the others see nothing).

    Returns:
        ``t_enter``, ``t_exit`` ``(B, N)`` and ``live`` ``(B, N)`` (a non-empty segment,
        camera in front), in ``delta``'s dtype.

    Example:
        >>> eye = torch.tensor([[2.0, 2.0, 3.0]])  # above a 4x4 quad, 3 heights up
        >>> delta = torch.tensor([[[0.0], [0.0], [-1.0]]])  # straight down
        >>> t_enter, t_exit, live = clip_to_box(eye, delta, (4, 4), torch.tensor([True]))
        >>> [round(float(t), 4) for t in (t_enter[0, 0], t_exit[0, 0])], bool(live[0, 0])
        ([1.9999, 3.0001], True)
    """
    height, width = size
    e = eye[:, :, None]
    t_enter = torch.zeros_like(delta[:, 0])
    t_exit = torch.full_like(delta[:, 0], 1e30)
    for axis, (low, high) in enumerate(((0.0, width), (0.0, height),
                                        (-_SLAB_EPS, 1 + _SLAB_EPS))):
        da = delta[:, axis]
        flat = da.abs() <= 1e-12  # parallel to the slab: all of it or none of it
        safe_a = torch.where(flat, torch.full_like(da, 1e-12), da)
        t0, t1 = (low - e[:, axis]) / safe_a, (high - e[:, axis]) / safe_a
        inside = (e[:, axis] >= low) & (e[:, axis] <= high)
        lo = torch.where(flat, torch.where(inside, torch.full_like(da, -1e30),
                                           torch.full_like(da, 1e30)), torch.minimum(t0, t1))
        hi = torch.where(flat, torch.full_like(da, 1e30), torch.maximum(t0, t1))
        t_enter, t_exit = torch.maximum(t_enter, lo), torch.minimum(t_exit, hi)
    # Like every method, a relief is seen from its own side only: a camera behind or in
    # the base plane (h <= 0 for side="front") sees nothing.
    live = (t_exit > t_enter) & in_front[:, None]
    return t_enter, t_exit, live


def raymarch_surface(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, side: str = "front",
                     steps_per_texel: float = 2.0, refinements: int = 24
                     ) -> dict[str, torch.Tensor]:
    """The first surface point along every pixel's ray, by linear + binary search.

    Convention:
        The relief is the bilinear, border-clamped height field of ``tex.displacement`` over
        the quad ``[0, W] x [0, H]`` (texel centres at half integers), with no side walls.
        A ray hits where it first crosses from the viewer's side of the surface to the other
        (from above to below for ``side="front"``; from below to above for ``"back"``) over
        a texel that holds surface.  A ray that enters the relief's box through a side below
        the surface, or passes under the surface of an empty texel, hits nothing there: it
        can only hit where it later comes through the surface from the viewer's side.
        Pixel rays are ``R^T K^-1 (x, y, 1)`` (OpenCV, pixel centres at integers), so the ray
        parameter at the hit is the camera depth.

    The linear search takes ``ceil(steps_per_texel * max(H, W))`` steps over each ray's
    segment inside the slab ``0 <= d <= 1`` and the quad (so at least ``steps_per_texel``
    per texel crossed); features thinner than a step can be missed, as in any relief-mapping
    shader; ``refinements`` bisection steps then place the crossing.  A camera behind or in
    the base plane (``h <= 0`` for ``side="front"``) sees nothing, as with every method.

    Args:
        tex: batch ``B`` or 1 (``mask`` respected: empty texels hold no surface).
        frame: batch ``B`` or 1.
        cam: batch ``B`` or 1.
        side: ``"front"`` or ``"back"``.
        steps_per_texel: linear-search density.
        refinements: bisection steps.

    Returns:
        dict with ``coords`` ``(B, 2, h, w)`` (source ``(u, v)``, 0 where empty), ``mask``
        ``(B, 1, h, w)``, ``depth`` ``(B, 1, h, w)`` (+inf where empty) and ``displacement``
        ``(B, 1, h, w)`` (0 where empty).
    """
    rays = march_setup(tex, frame, cam, side, steps_per_texel)
    sign, batch, steps = rays["sign"], rays["batch"], rays["steps"]
    dtype, device = tex.dtype, tex.device
    out_h, out_w = cam.size
    delta, eye, t_enter, t_exit, live = (rays[k] for k in ("delta", "eye", "t_enter",
                                                             "t_exit", "live"))
    n_rays = out_h * out_w
    coords = torch.zeros(batch, 2, n_rays, dtype=dtype, device=device)
    depth = torch.full((batch, 1, out_h * out_w), float("inf"), dtype=dtype, device=device)
    disp_seen = torch.zeros(batch, 1, out_h * out_w, dtype=dtype, device=device)
    mask = torch.zeros(batch, 1, out_h * out_w, dtype=torch.bool, device=device)
    disp = V.broadcast_batch(tex.displacement, batch)
    valid = None if tex.mask is None else V.broadcast_batch(tex.mask, batch)[:, 0]
    all_items = torch.arange(batch, device=device)
    # The search is discrete: its result follows the displacement and the camera only
    # through one implicit step (_implicit_hit), taken when a gradient is asked for.
    differentiable = torch.is_grad_enabled() and any(
        x.requires_grad for x in (disp, eye, delta))
    chunk = max(1, _CHUNK_SAMPLES // max(1, batch * (steps + 1)))
    for start in range(0, n_rays if batch else 0, chunk):  # bounded memory, not a per-pixel loop
        sl = slice(start, min(n_rays, start + chunk))
        t0, t1, ok = t_enter[:, sl], t_exit[:, sl], live[:, sl]
        dl, el = delta[:, :, sl], eye

        def point(t, el=el, dl=dl):
            return el[:, :, None] + t[:, None] * dl  # (B, 3, ...)

        fractions = rays["fractions"]
        ts = t0[..., None] + (t1 - t0)[..., None] * fractions  # (B, n, S+1)
        p = el[:, :, None, None] + ts[:, None] * dl[..., None]
        surf, _ = _height_at(disp, None, p[:, 0].flatten(1), p[:, 1].flatten(1), all_items)
        # > 0 on the viewer's side of the surface.  The border-clamped height is continuous
        # over the whole segment (and beyond a mask's edge), so a ray that enters the box
        # through a side, or passes an empty texel, below the surface stays below: there are
        # no side walls, and it hits only where it later comes down through the surface.
        gap = sign * (p[:, 2] - surf.reshape(ts.shape))
        crossing = (gap[..., :-1] > 0) & (gap[..., 1:] <= 0) & ok[..., None]
        if valid is not None:  # a crossing next to an empty texel may still lie on a valid one
            _, exists = _height_at(disp, valid, p[:, 0].flatten(1), p[:, 1].flatten(1),
                                   all_items)
            exists = exists.reshape(ts.shape)
            crossing &= exists[..., :-1] | exists[..., 1:]
        hit = torch.zeros_like(ok)
        hi = t0
        pending = crossing.any(-1)
        # The first crossing of each ray, refined; with a mask, a crossing that lands on an
        # empty texel is no surface, and the ray goes on to its next one.  Each round
        # settles or discards one crossing per ray, so the loop ends.
        while bool(pending.any()):
            first = crossing.to(torch.int8).argmax(-1)
            lo_k = torch.gather(ts, -1, first[..., None])[..., 0]
            hi_k = torch.gather(ts, -1, (first + 1)[..., None])[..., 0]
            for _ in range(refinements):
                mid = 0.5 * (lo_k + hi_k)
                pm = point(mid)
                sm, _ = _height_at(disp, None, pm[:, 0], pm[:, 1], all_items)
                below = sign * (pm[:, 2] - sm) <= 0
                hi_k = torch.where(below, mid, hi_k)
                lo_k = torch.where(below, lo_k, mid)
            found = pending
            if valid is not None:
                pk = point(hi_k)
                _, on_surface = _height_at(disp, valid, pk[:, 0], pk[:, 1], all_items)
                found = pending & on_surface
            hi = torch.where(found, hi_k, hi)
            hit |= found
            crossing.scatter_(-1, first[..., None], False)
            pending = pending & ~found & crossing.any(-1)
        if differentiable:
            hi = _implicit_hit(hi, hit, point, disp, all_items, sign, t1 - t0, steps)
        ph = point(hi)
        sh, _ = _height_at(disp, None, ph[:, 0], ph[:, 1], all_items)
        coords[:, :, sl] = torch.where(hit[:, None], ph[:, :2], torch.zeros_like(ph[:, :2]))
        depth[:, 0, sl] = torch.where(hit, hi, torch.full_like(hi, float("inf")))
        disp_seen[:, 0, sl] = torch.where(hit, sh.clamp(0, 1), torch.zeros_like(sh))
        mask[:, 0, sl] = hit
    def image(x):
        return x.reshape(batch, x.shape[1], out_h, out_w)

    return {"coords": image(coords), "mask": image(mask), "depth": image(depth),
            "displacement": image(disp_seen)}
