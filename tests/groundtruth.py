"""An independent ground truth for relief rendering: a ray-marcher of the bilinear height field.

Written from the geometry in DESIGN.md alone; it imports nothing from :mod:`reliefops.ops`
(only the dataclasses of :mod:`reliefops.types`), so that a bug in the renderer cannot hide
in a shared helper.

Convention:
    * Frame coordinates ``(u, v, d)``: ``X(u, v, d) = origin + (u / W) u_axis + (v / H) v_axis
      + d height``; ``u`` (column, first) and ``v`` (row) in texels, ``d`` a fraction of
      ``height``.  Texel ``(row i, col j)`` has its centre at ``(j + 0.5, i + 0.5)``.
    * The surface is the bilinear, border-clamped height field ``d = D(u, v)`` over the quad
      ``[0, W] x [0, H]`` (``grid_sample(align_corners=False, padding_mode="border")``
      semantics), with no side walls: outside the quad there is nothing.
    * Camera: OpenCV pinhole, ``x_cam = R X + t``, pixel ``= K x_cam / z``, pixel centres at
      integer coordinates.  The ray of pixel ``(x, y)`` is ``X(s) = C + s R^T K^-1 (x, y, 1)``,
      so the ray parameter ``s`` *is* the camera depth ``z``.
    * A pixel sees the FIRST crossing of its ray from above the surface (``d > D``) to below
      it (``d <= D``) inside the quad.  Back-facing crossings (from below to above, e.g. a ray
      that entered the volume through the missing side wall under a plateau at the quad's
      edge) are not drawn; pixels whose ray was below the surface before its first front
      crossing are flagged in :attr:`Truth.below` so comparisons can tell them apart.
    * A viewer behind or in the base plane (``h <= 0`` in frame coordinates) sees nothing:
      a relief texture is only seen from its front side.  ``side="back"`` mirrors all of
      this for faces seen from below (``h < 0``, crossings from ``d < D`` to ``d >= D``).

Method: in frame coordinates the ray is affine in ``s``:
``(u, v, d)(s) = (u_e, v_e, h) + s (du, dv, dd)``.  Each ray is clipped to the box
``[0, W] x [0, H] x [0, 1]`` (slightly padded in ``d`` so that surfaces exactly at ``d = 0`` or
``d = 1`` are bracketed), sampled densely (at most ``step`` texels apart in ``(u, v)``), and
the first sign change of ``g(s) = d(s) - D(u(s), v(s))`` from ``> 0`` to ``<= 0`` is refined by
bisection.  Everything is float64 and vectorised over rays; rays are processed in chunks to
bound memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from reliefops.types import Camera, ReliefFrame, ReliefTexture

__all__ = ["Truth", "raymarch", "bilinear_height", "frame_matrix"]

# Padding of the slab in d: a surface lying exactly on d = 1 (or d = 0) must be bracketed by
# a sample strictly above it (or strictly below it).
_SLAB_PAD = 1e-7


@dataclass
class Truth:
    """What the ray-marcher sees at every pixel (all float64 except the bool masks).

    Attributes:
        mask: ``(B, 1, h, w)`` bool, True where the ray hits the surface from above.
        coords: ``(B, 2, h, w)`` source ``(u, v)`` in texels at the hit (u first), NaN where none.
        depth: ``(B, 1, h, w)`` camera z of the hit, ``+inf`` where none.
        color: ``(B, C, h, w)`` bilinear border-clamped colour at the hit, 0 where none.
        position: ``(B, 3, h, w)`` world position of the hit, NaN where none.
        normal: ``(B, 3, h, w)`` world unit normal of the bilinear surface at the hit, on the
            front side (along ``height``), 0 where none.
        displacement: ``(B, 1, h, w)`` ``D(u, v)`` at the hit, NaN where none.
        direction: ``(B, 3, h, w)`` unit world direction of every pixel's ray (eye to surface).
        below: ``(B, 1, h, w)`` bool, True where the ray was below the surface (inside the
            relief volume, having entered it through the missing side wall) before its first
            front crossing, or anywhere along it if it has none.
    """

    mask: torch.Tensor
    coords: torch.Tensor
    depth: torch.Tensor
    color: torch.Tensor
    position: torch.Tensor
    normal: torch.Tensor
    displacement: torch.Tensor
    direction: torch.Tensor
    below: torch.Tensor


def frame_matrix(frame: ReliefFrame, tex_size: tuple[int, int]) -> torch.Tensor:
    """``(B, 3, 3)`` float64 matrix ``M`` with columns ``u_axis / W, v_axis / H, height``, so that
    ``X = origin + M (u, v, d)``."""
    height, width = tex_size
    cols = (frame.u_axis.double() / width, frame.v_axis.double() / height,
            frame.height.double())
    return torch.stack(cols, dim=-1)


def bilinear_height(disp: torch.Tensor, rows: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
                    derivatives: bool = False):
    """The bilinear, border-clamped height ``D(u, v)`` of ``disp[rows]`` at ``(u, v)``.

    ``disp`` is ``(B, H, W)``; ``rows`` ``(R,)`` long picks the image each row of ``u, v``
    ``(R, n)`` reads (texel coordinates, u first, texel centres at ``j + 0.5``).  With
    ``derivatives``, also returns ``dD/du`` and ``dD/dv`` (zero in the clamped half-texel
    border, where the surface is flat).
    """
    _, height, width = disp.shape
    x = (u - 0.5).clamp(0.0, width - 1.0)
    y = (v - 0.5).clamp(0.0, height - 1.0)
    j0 = x.floor().clamp(0, max(width - 2, 0))
    i0 = y.floor().clamp(0, max(height - 2, 0))
    fx = x - j0
    fy = y - i0
    j0 = j0.long()
    i0 = i0.long()
    j1 = (j0 + 1).clamp(max=width - 1)
    i1 = (i0 + 1).clamp(max=height - 1)
    flat = disp.reshape(-1)
    base = (rows * (height * width))[:, None]
    h00 = flat[base + i0 * width + j0]
    h01 = flat[base + i0 * width + j1]
    h10 = flat[base + i1 * width + j0]
    h11 = flat[base + i1 * width + j1]
    top = h00 + fx * (h01 - h00)
    bottom = h10 + fx * (h11 - h10)
    value = top + fy * (bottom - top)
    if not derivatives:
        return value
    in_x = ((u - 0.5) > 0) & ((u - 0.5) < width - 1)
    in_y = ((v - 0.5) > 0) & ((v - 0.5) < height - 1)
    d_du = ((1 - fy) * (h01 - h00) + fy * (h11 - h10)) * in_x
    d_dv = (bottom - top) * in_y
    return value, d_du, d_dv


def _texel_valid(mask: torch.Tensor, rows: torch.Tensor, u: torch.Tensor,
                 v: torch.Tensor) -> torch.Tensor:
    """Whether the texel of ``mask[rows]`` (``(B, H, W)`` bool) containing ``(u, v)`` is valid."""
    _, height, width = mask.shape
    j = u.floor().clamp(0, width - 1).long()
    i = v.floor().clamp(0, height - 1).long()
    return mask.reshape(-1)[(rows * (height * width))[:, None] + i * width + j]


def _slab_interval(eye: torch.Tensor, delta: torch.Tensor, tex_size: tuple[int, int]):
    """Ray parameters ``[s_lo, s_hi]`` where ``(u, v, d)`` lies in the padded box, ``s > 0``.

    ``eye`` and ``delta`` are ``(R, 3)`` frame coordinates of the ray origin and direction.
    Returns ``s_lo, s_hi`` ``(R,)`` and ``valid`` (non-empty interval).
    """
    height, width = tex_size
    lower = eye.new_tensor([0.0, 0.0, -_SLAB_PAD])
    upper = eye.new_tensor([float(width), float(height), 1.0 + _SLAB_PAD])
    moving = delta != 0
    safe = torch.where(moving, delta, torch.ones_like(delta))
    t1 = (lower - eye) / safe
    t2 = (upper - eye) / safe
    inside = (eye >= lower) & (eye <= upper)
    # A coordinate that does not change along the ray bounds nothing if it is inside its range
    # and empties the interval otherwise.
    t_near = torch.where(moving, torch.minimum(t1, t2),
                         torch.where(inside, -math.inf, math.inf))
    t_far = torch.where(moving, torch.maximum(t1, t2),
                        torch.where(inside, math.inf, -math.inf))
    s_lo = t_near.amax(dim=-1).clamp_min(0.0)
    s_hi = t_far.amin(dim=-1)
    valid = s_hi > s_lo
    return s_lo, s_hi, valid


def _grid_line_params(origin, speed, lo, hi, offset, spacing):
    """Ray parameters ``(R, n)`` where the coordinate ``origin + s speed`` crosses the lines
    ``offset + k spacing`` inside ``[lo, hi]``, ascending in ``k`` order (padded with ``hi``)."""
    moving = speed != 0
    safe = torch.where(moving, speed, torch.ones_like(speed))
    at_lo = origin + lo * speed
    at_hi = origin + hi * speed
    first = torch.ceil((torch.minimum(at_lo, at_hi) - offset) / spacing)
    last = torch.floor((torch.maximum(at_lo, at_hi) - offset) / spacing)
    count = torch.where(moving, (last - first + 1).clamp_min(0), torch.zeros_like(first))
    n = int(count.max()) if count.numel() else 0
    k = torch.arange(n, dtype=torch.float64)[None]
    lines = offset + (first[:, None] + k) * spacing
    params = (lines - origin[:, None]) / safe[:, None]
    params = torch.where(k < count[:, None], params.clamp(lo[:, None], hi[:, None]),
                         hi[:, None])
    return params


def _segment_quadratics(e, dl, r, s_a, s_b, disp, sign):
    """``g(t) = c0 + c1 t + c2 t^2`` on each segment ``[s_a, s_b]`` (``t`` in ``[0, 1]``), exact
    when the segment lies in one bilinear cell (its ends on consecutive grid-line cuts).

    ``e, dl`` ``(R, 3)``, ``r`` ``(R,)``, ``s_a, s_b`` ``(R, n)``.  The cell comes from the
    segment's midpoint; within it the clamped texel coordinates are affine in ``t``, so the
    bilinear ``D`` is a quadratic, and ``g = sign (d - D)``.
    """
    _, height, width = disp.shape

    def at(s):
        u = e[:, 0:1] + s * dl[:, 0:1]
        v = e[:, 1:2] + s * dl[:, 1:2]
        d = e[:, 2:3] + s * dl[:, 2:3]
        return (u - 0.5).clamp(0.0, width - 1.0), (v - 0.5).clamp(0.0, height - 1.0), d

    x_a, y_a, d_a = at(s_a)
    x_b, y_b, d_b = at(s_b)
    j0 = (0.5 * (x_a + x_b)).floor().clamp(0, max(width - 2, 0))
    i0 = (0.5 * (y_a + y_b)).floor().clamp(0, max(height - 2, 0))
    fx_a, fy_a = x_a - j0, y_a - i0
    dfx, dfy = x_b - x_a, y_b - y_a
    j0, i0 = j0.long(), i0.long()
    j1 = (j0 + 1).clamp(max=width - 1)
    i1 = (i0 + 1).clamp(max=height - 1)
    flat = disp.reshape(-1)
    base = (r * (height * width))[:, None]
    h00 = flat[base + i0 * width + j0]
    p = flat[base + i0 * width + j1] - h00
    q = flat[base + i1 * width + j0] - h00
    cross = flat[base + i1 * width + j1] - h00 - p - q
    # D(t) = h00 + p fx + q fy + cross fx fy with fx = fx_a + t dfx, fy = fy_a + t dfy.
    c0 = d_a - (h00 + p * fx_a + q * fy_a + cross * fx_a * fy_a)
    c1 = (d_b - d_a) - (p * dfx + q * dfy + cross * (fx_a * dfy + fy_a * dfx))
    c2 = -cross * dfx * dfy
    return sign * c0, sign * c1, sign * c2


def _first_front_crossing(c0, c1, c2, usable):
    """Per segment: does ``g`` cross from ``> 0`` to ``<= 0``, and where is its minimum.

    Returns ``front`` (bool), ``t_min`` (the minimum's ``t``, where ``g <= 0`` on a front
    segment), ``g_min`` (the minimum) and ``g_a`` (the value at the start).
    """
    g_a, g_b = c0, c0 + c1 + c2
    t_vertex = torch.where(c2 > 0, -c1 / (2 * c2).clamp_min(1e-300), torch.full_like(c2, 2.0))
    interior = (t_vertex > 0) & (t_vertex < 1)
    g_vertex = c0 + c1 * t_vertex + c2 * t_vertex**2
    use_vertex = interior & (g_vertex < g_b)
    t_min = torch.where(use_vertex, t_vertex, torch.ones_like(c0))
    g_min = torch.where(use_vertex, g_vertex, g_b)
    front = usable & (g_a > 0) & (g_min <= 0)
    return front, t_min, g_min, g_a


def _march(eye, delta, rows, disp, mask, tex_size, iterations, max_elements, sign=1.0,
           block=8, group=4):
    """March ``R`` rays (ray ``r`` over ``disp[rows[r]]``); returns ``hit``, ``s``, ``below``
    ``(R,)``.

    Exact, in three steps:

    1. *Empty space.*  The quad is cut into ``block x block`` texel blocks holding the largest
       height the bilinear surface reaches over them (their texels and a one-texel rim).
       Along a ray, a block segment can only hold surface if the ray's lowest ``d`` there is
       at most that height; the other block segments are skipped.
    2. *Cells.*  Each candidate block segment is cut at the grid lines through the texel
       centres (``u = j + 0.5``, ``v = i + 0.5``; with a mask also at the texel edges):
       between two cuts the bilinear surface is one patch, so ``g(s) = d(s) - D(u(s), v(s))``
       is exactly a quadratic.  A piece holds a crossing from above to below iff ``g > 0`` at
       its start and the quadratic's minimum over it is ``<= 0``; between the start and that
       minimum the root is unique.  Candidate block segments are visited ``group`` at a time,
       front to back, and a ray stops at its first crossing.
    3. *Root.*  Bisection on that quadratic (``iterations`` halvings of the piece, which is
       under a texel long) refines it to round-off.

    No feature is too thin to be seen: there is no sampling step.
    """
    height, width = tex_size
    rays = eye.shape[0]
    hit = torch.zeros(rays, dtype=torch.bool)
    below = torch.zeros(rays, dtype=torch.bool)
    s_hit = torch.full((rays,), math.inf, dtype=torch.float64)
    s_lo, s_hi, valid = _slab_interval(eye, delta, tex_size)
    valid &= sign * eye[:, 2] > 0  # a viewer behind or in the base plane sees nothing
    index = valid.nonzero()[:, 0]
    if index.numel() == 0:
        return hit, s_hit, below
    offset, spacing = (0.0, 0.5) if mask is not None else (0.5, 1.0)

    # Block maxima of sign * D over texels [m k - 1, (m + 1) k] (the rim: bilinear cells
    # straddle block edges by half a texel), by a replicate-padded max pool.
    blocks_h, blocks_w = -(-height // block), -(-width // block)
    padded = F.pad((sign * disp)[:, None], (1, blocks_w * block - width + 1, 1,
                                            blocks_h * block - height + 1), mode="replicate")
    block_top = F.max_pool2d(padded, kernel_size=block + 2, stride=block)[:, 0]
    block_flat = block_top.reshape(-1)

    span = (s_hi - s_lo).clamp_min(0)
    coarse_cuts = ((span * delta[:, 0]).abs() + (span * delta[:, 1]).abs()) / block + 4
    start = 0
    while start < index.numel():
        probe = index[start:start + 4096]
        per_ray = 8 * float(coarse_cuts[probe].max()) + 8 * group * (block / spacing + 2)
        chunk = max(1, min(probe.numel(), int(max_elements // per_ray)))
        idx = index[start:start + chunk]
        start += chunk
        e, dl, r = eye[idx], delta[idx], rows[idx]
        lo, hi = s_lo[idx], s_hi[idx]

        # 1. Candidate block segments, front to back.
        knots = torch.cat([lo[:, None],
                           _grid_line_params(e[:, 0], dl[:, 0], lo, hi, 0.0, float(block)),
                           _grid_line_params(e[:, 1], dl[:, 1], lo, hi, 0.0, float(block)),
                           hi[:, None]], dim=1).sort(dim=1).values
        k_a, k_b = knots[:, :-1], knots[:, 1:]
        mid = 0.5 * (k_a + k_b)
        bu = ((e[:, 0:1] + mid * dl[:, 0:1]) / block).floor().clamp(0, blocks_w - 1).long()
        bv = ((e[:, 1:2] + mid * dl[:, 1:2]) / block).floor().clamp(0, blocks_h - 1).long()
        top = block_flat[(r * (blocks_h * blocks_w))[:, None] + bv * blocks_w + bu]
        d_low = torch.minimum(sign * (e[:, 2:3] + k_a * dl[:, 2:3]),
                              sign * (e[:, 2:3] + k_b * dl[:, 2:3]))
        candidate = (d_low <= top) & (k_b > k_a)
        count = candidate.sum(dim=1)
        # Candidates first, in ray order (a stable sort on "not a candidate").
        order = torch.sort((~candidate).to(torch.int8), dim=1, stable=True).indices
        cand_a, cand_b = k_a.gather(1, order), k_b.gather(1, order)

        # 2. Visit the candidates `group` at a time; rays leave at their first crossing.
        active = (count > 0).nonzero()[:, 0]
        first_seg = torch.zeros(idx.numel(), dtype=torch.long)
        found_a = torch.zeros(idx.numel(), dtype=torch.float64)
        found_b = torch.zeros(idx.numel(), dtype=torch.float64)
        found_t = torch.zeros(idx.numel(), dtype=torch.float64)
        found_c = torch.zeros(idx.numel(), 3, dtype=torch.float64)
        was_below = torch.zeros(idx.numel(), dtype=torch.bool)
        found = torch.zeros(idx.numel(), dtype=torch.bool)
        while active.numel():
            take = torch.arange(group)[None] + first_seg[active, None]  # (A, G)
            in_range = take < count[active, None]
            take = take.clamp(max=cand_a.shape[1] - 1)
            g_lo = cand_a[active].gather(1, take)
            g_hi = torch.where(in_range, cand_b[active].gather(1, take), g_lo)
            a_n = active.numel()
            flat_lo, flat_hi = g_lo.reshape(-1), g_hi.reshape(-1)
            rep = torch.arange(a_n).repeat_interleave(group)
            ea, dla = e[active][rep], dl[active][rep]
            fine = torch.cat([flat_lo[:, None],
                              _grid_line_params(ea[:, 0], dla[:, 0], flat_lo, flat_hi, offset,
                                                spacing),
                              _grid_line_params(ea[:, 1], dla[:, 1], flat_lo, flat_hi, offset,
                                                spacing),
                              flat_hi[:, None]], dim=1).sort(dim=1).values
            f_a, f_b = fine[:, :-1], fine[:, 1:]
            ra = r[active][rep]
            c0, c1, c2 = _segment_quadratics(ea, dla, ra, f_a, f_b, disp, sign)
            usable = torch.ones_like(c0, dtype=torch.bool)
            if mask is not None:
                # No surface over empty texels; the cuts include texel edges, so each piece
                # lies in one texel.
                fm = 0.5 * (f_a + f_b)
                usable = _texel_valid(mask, ra, ea[:, 0:1] + fm * dla[:, 0:1],
                                      ea[:, 1:2] + fm * dla[:, 1:2])
            front, t_min, g_min, g_a = _first_front_crossing(c0, c1, c2, usable)
            pieces = f_a.shape[1]
            front = front.reshape(a_n, group * pieces)
            has = front.any(dim=1)
            first = torch.where(has, front.to(torch.int8).argmax(dim=1), group * pieces)
            starts_below = (usable & (g_a < 0)).reshape(a_n, group * pieces)
            before = torch.arange(group * pieces)[None] < first[:, None]
            ever_below = (usable & (g_min < 0)).reshape(a_n, group * pieces).any(dim=1)
            was_below[active] |= torch.where(has, (starts_below & before).any(dim=1),
                                             ever_below)
            rows_hit = has.nonzero()[:, 0]
            if rows_hit.numel():
                k = first[rows_hit]
                fa = f_a.reshape(a_n, -1)[rows_hit, k]
                fb = f_b.reshape(a_n, -1)[rows_hit, k]
                where = active[rows_hit]
                found_a[where] = fa
                found_b[where] = fb
                found_t[where] = t_min.reshape(a_n, -1)[rows_hit, k]
                found_c[where] = torch.stack([c.reshape(a_n, -1)[rows_hit, k]
                                              for c in (c0, c1, c2)], dim=-1)
                found[where] = True
            first_seg[active] += group
            active = active[~has & (first_seg[active] < count[active])]
        below[idx] = was_below

        # 3. Bisection on the piece's quadratic (g itself there) keeps g(lo) > 0 >= g(hi)
        # between its start and its minimum, where the root is unique.
        hits = found.nonzero()[:, 0]
        if hits.numel() == 0:
            continue
        c0, c1, c2 = found_c[hits].unbind(-1)
        t_lo = torch.zeros_like(c0)
        t_hi = found_t[hits]
        for _ in range(iterations):
            t_mid = 0.5 * (t_lo + t_hi)
            above = c0 + t_mid * (c1 + t_mid * c2) > 0
            t_lo = torch.where(above, t_mid, t_lo)
            t_hi = torch.where(above, t_hi, t_mid)
        fa, fb = found_a[hits], found_b[hits]
        hit[idx[hits]] = True
        s_hit[idx[hits]] = fa + (fb - fa) * (0.5 * (t_lo + t_hi))
    return hit, s_hit, below


def raymarch(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, iterations: int = 50,
             max_elements: int = 1 << 21, side: str = "front", threads: int | None = 1) -> Truth:
    """Ray-trace the relief texture ``tex`` placed by ``frame`` as seen by ``cam``.

    Args:
        tex: the relief texture (colour ``(Bt, C, H, W)``, displacement ``(Bt, 1, H, W)``,
            optional mask: the surface exists over valid texels only, the texel containing
            ``(u, v)`` deciding).
        frame: its frame (batch ``Bf`` or 1).
        cam: the camera (batch ``Bc`` or 1); batches of 1 broadcast.
        iterations: bisection steps refining each crossing.
        max_elements: the most samples held at once (memory bound).
        side: ``"front"`` (the viewer on the side ``height`` points to, ``h > 0``) or
            ``"back"`` (the viewer on the other side, ``h < 0``, seeing the surface from
            below: "above" and "below" swap, and normals point away from ``height``).
        threads: torch intra-op threads while marching (restored after; ``None`` keeps the
            current setting).  One thread is the default: the work is many mid-sized ops,
            and on a shared, loaded machine extra threads only spin (4-5x slower measured).

    Returns:
        :class:`Truth` of batch ``B = max(Bt, Bf, Bc)``, float64.

    Example:
        >>> import torch
        >>> from reliefops.types import Camera, ReliefFrame, ReliefTexture
        >>> tex = ReliefTexture(torch.rand(1, 3, 8, 8), torch.zeros(1, 1, 8, 8))
        >>> frame = ReliefFrame.from_quad([0., 0, 0], (1., 1.))
        >>> K = torch.tensor([[20., 0, 7.5], [0, 20., 7.5], [0, 0, 1]])
        >>> cam = Camera.look_at([0., 0, -3], [0., 0, 0], [0., -1, 0], K, size=(16, 16))
        >>> truth = raymarch(tex, frame, cam)
        >>> float(truth.depth[0, 0, 8, 8])
        3.0
    """
    if side not in ("front", "back"):
        raise ValueError(f"raymarch: `side` must be 'front' or 'back', but got {side!r}")
    if threads is None:
        return _raymarch(tex, frame, cam, iterations, max_elements, side)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _raymarch(tex, frame, cam, iterations, max_elements, side)
    finally:
        torch.set_num_threads(before)


def _raymarch(tex, frame, cam, iterations, max_elements, side) -> Truth:
    sign = 1.0 if side == "front" else -1.0
    tex_size = tex.size
    height, width = tex_size
    batch = max(tex.batch, frame.batch, cam.batch)
    frame = frame.expand(batch)
    cam = cam.expand(batch)
    K, R, t = cam.K.double(), cam.R.double(), cam.t.double()
    h_img, w_img = cam.size

    # Rays: pixel centres at integer coordinates, world direction R^T K^-1 (x, y, 1).
    ys, xs = torch.meshgrid(torch.arange(h_img, dtype=torch.float64),
                            torch.arange(w_img, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).reshape(-1, 3)  # (P, 3)
    cam_dir = torch.einsum("bij,pj->bpi", torch.linalg.inv(K), pix)  # z component is 1
    world_dir = torch.einsum("bji,bpj->bpi", R, cam_dir)  # R^T
    center = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # (B, 3)

    M = frame_matrix(frame, tex_size)
    origin = frame.origin.double()
    eye = torch.linalg.solve(M, (center - origin)[..., None])[..., 0]  # (B, 3) = (u_e, v_e, h)
    delta = torch.linalg.solve(M[:, None], world_dir[..., None])[..., 0]  # (B, P, 3)

    pixels = pix.shape[0]
    disp = tex.displacement.double()[:, 0].expand(batch, height, width).contiguous()
    mask = None
    if tex.mask is not None:
        mask = tex.mask[:, 0].expand(batch, height, width).contiguous()
    ray_batch = torch.arange(batch).repeat_interleave(pixels)
    hit, s, below = _march(eye[:, None].expand(batch, pixels, 3).reshape(-1, 3),
                           delta.reshape(-1, 3), ray_batch, disp, mask, tex_size,
                           iterations, max_elements, sign)

    hit = hit.reshape(batch, pixels)
    s = s.reshape(batch, pixels)
    s_safe = torch.where(hit, s, torch.zeros_like(s))
    uvd = eye[:, None] + s_safe[..., None] * delta  # (B, P, 3)
    u, v = uvd[..., 0], uvd[..., 1]
    surf, d_du, d_dv = bilinear_height(disp, torch.arange(batch), u, v, derivatives=True)
    position = center[:, None] + s_safe[..., None] * world_dir  # (B, P, 3)
    depth = torch.einsum("bij,bpj->bpi", R, position)[..., 2] + t[:, None, 2]

    # Normal of X(u, v, D(u, v)): (a + D_u f) x (b + D_v f), turned to the front side.
    a, b, f = M[..., 0], M[..., 1], M[..., 2]
    tangent_u = a[:, None] + d_du[..., None] * f[:, None]
    tangent_v = b[:, None] + d_dv[..., None] * f[:, None]
    normal = torch.cross(tangent_u, tangent_v, dim=-1)
    facing = sign * torch.sign((normal * f[:, None]).sum(-1, keepdim=True))
    normal = normal * facing / normal.norm(dim=-1, keepdim=True)

    grid = torch.stack([2 * u / width - 1, 2 * v / height - 1], dim=-1)
    color_tex = tex.color.double().expand(batch, -1, -1, -1)
    color = F.grid_sample(color_tex, grid.reshape(batch, h_img, w_img, 2), mode="bilinear",
                          padding_mode="border", align_corners=False)

    def image(x, fill):  # (B, P, k) -> (B, k, h, w) with `fill` where there is no hit
        x = torch.where(hit[..., None], x, torch.full_like(x, fill))
        return x.permute(0, 2, 1).reshape(batch, -1, h_img, w_img)

    hit_img = hit.reshape(batch, 1, h_img, w_img)
    direction = world_dir / world_dir.norm(dim=-1, keepdim=True)
    return Truth(
        mask=hit_img,
        coords=image(torch.stack([u, v], dim=-1), math.nan),
        depth=image(depth[..., None], math.inf),
        color=torch.where(hit_img, color, torch.zeros_like(color)),
        position=image(position, math.nan),
        normal=image(normal, 0.0),
        displacement=image(surf[..., None], math.nan),
        direction=direction.permute(0, 2, 1).reshape(batch, 3, h_img, w_img),
        below=below.reshape(batch, 1, h_img, w_img),
    )


def supersampled(tex: ReliefTexture, frame: ReliefFrame, cam: Camera, n: int = 8
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The box-filtered truth of one view: :func:`raymarch` at ``n x n`` ordered sub-pixel
    positions of every pixel (``((j + 1/2) / n - 1/2, (i + 1/2) / n - 1/2)`` from its
    centre), averaged.

    Args:
        cam: one camera (batch 1).

    Returns:
        ``(color (1, C, h, w), coverage (1, 1, h, w))``: the mean colour over the pixel's
        area with 0 where the relief is not seen (premultiplied by the coverage), and the
        fraction of the area that sees relief.  Float64.
    """
    offsets = torch.tensor([((j + 0.5) / n - 0.5, (i + 0.5) / n - 0.5)
                            for i in range(n) for j in range(n)], dtype=torch.float64)
    K = cam.K.double()[:1].expand(n * n, 3, 3).clone()
    K[:, 0, 2] -= offsets[:, 0]  # the camera sees sub-pixel (x + ox) at its pixel x
    K[:, 1, 2] -= offsets[:, 1]
    views = Camera(K, cam.R.double()[:1].expand(n * n, 3, 3), cam.t.double()[:1].expand(n * n, 3),
                   cam.size)
    truth = raymarch(tex.to(torch.float64), frame.to(torch.float64), views)
    return truth.color.mean(0, keepdim=True), truth.mask.double().mean(0, keepdim=True)


def reflection_supersampled(tex: ReliefTexture, frame: ReliefFrame, cam: Camera,
                            environment, n: int = 8, roughness_lobe=None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """The box-filtered truth of a mirror reflection: :func:`raymarch` at ``n x n`` ordered
    sub-pixel positions of every pixel; at each hit the shading normal (``tex.normal``, a
    tangent-frame normal map, bilinear and border-clamped at the hit, turned into the world
    by the unit frame axes, ``normalize(x T + y B + z N)``), the mirror direction
    ``R = I - 2 (N . I) N`` of the ray direction ``I``, and ``environment(R)``; averaged.

    Args:
        environment: the analytic environment, a function of unit directions ``(P, 3)``
            float64 -> colours ``(P, C)``.
        roughness_lobe: optional ``(K, 3)`` unit directions and ``(K,)`` weights
            ``(directions, weights)`` about ``+z``: each sub-sample's colour is then the
            weighted sum of ``environment`` over the lobe turned to ``R`` (a glossy truth).

    Returns:
        ``(color (1, C, h, w), coverage (1, 1, h, w))`` as :func:`supersampled`.  Float64.
    """
    if tex.normal is None:
        raise ValueError("reflection_supersampled: `tex` needs a normal map, but got None")
    offsets = torch.tensor([((j + 0.5) / n - 0.5, (i + 0.5) / n - 0.5)
                            for i in range(n) for j in range(n)], dtype=torch.float64)
    K = cam.K.double()[:1].expand(n * n, 3, 3).clone()
    K[:, 0, 2] -= offsets[:, 0]
    K[:, 1, 2] -= offsets[:, 1]
    views = Camera(K, cam.R.double()[:1].expand(n * n, 3, 3), cam.t.double()[:1].expand(n * n, 3),
                   cam.size)
    tex64, frame64 = tex.to(torch.float64), frame.to(torch.float64)
    truth = raymarch(tex64, frame64, views)
    height, width = tex.size
    coords = torch.nan_to_num(truth.coords)                               # (V, 2, h, w)
    grid = torch.stack([2 * coords[:, 0] / width - 1, 2 * coords[:, 1] / height - 1], -1)
    normal_tangent = F.grid_sample(tex64.normal.expand(n * n, -1, -1, -1), grid,
                                   mode="bilinear", padding_mode="border", align_corners=False)
    axes = [getattr(frame64, name)[0] for name in ("u_axis", "v_axis", "height")]
    axes = [a / a.norm() for a in axes]
    normal = sum(normal_tangent[:, k:k + 1] * axes[k].view(1, 3, 1, 1) for k in range(3))
    normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-300)
    incident = truth.direction
    R = incident - 2 * (normal * incident).sum(1, keepdim=True) * normal  # (V, 3, h, w)
    R = R / R.norm(dim=1, keepdim=True).clamp_min(1e-300)
    points = R.permute(0, 2, 3, 1).reshape(-1, 3)
    if roughness_lobe is None:
        colours = environment(points)
    else:
        lobe, weights = roughness_lobe
        colours = _lobe_average(environment, points, lobe, weights)
    colours = colours.reshape(n * n, *R.shape[2:], -1).permute(0, 3, 1, 2)
    colours = torch.where(truth.mask, colours, torch.zeros_like(colours))
    return colours.mean(0, keepdim=True), truth.mask.double().mean(0, keepdim=True)


def _lobe_average(environment, directions: torch.Tensor, lobe: torch.Tensor,
                  weights: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """``sum_k w_k environment(M(d) l_k)`` for every unit direction ``d`` ``(P, 3)``, ``M(d)``
    a rotation taking ``+z`` to ``d`` (any one: the lobe is symmetric about its axis)."""
    out = []
    for start in range(0, directions.shape[0], chunk):
        d = directions[start:start + chunk]
        helper = torch.where(d[:, 2:3].abs() < 0.9, torch.tensor([[0.0, 0, 1]]),
                             torch.tensor([[1.0, 0, 0]])).to(d)
        x = torch.linalg.cross(helper, d)
        x = x / x.norm(dim=1, keepdim=True)
        y = torch.linalg.cross(d, x)
        frame = torch.stack([x, y, d], dim=2)                              # (p, 3, 3)
        turned = torch.einsum("pij,kj->pki", frame, lobe)                  # (p, K, 3)
        values = environment(turned.reshape(-1, 3)).reshape(d.shape[0], lobe.shape[0], -1)
        out.append((values * weights.view(1, -1, 1)).sum(1))
    return torch.cat(out)


def phong_lobe(exponent: float, count: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadrature of the normalised Phong lobe ``cos^n`` about ``+z`` on the hemisphere:
    ``count`` Fibonacci-spiral directions of equal solid angle over the cap where
    ``cos^n > 1e-8`` (the whole hemisphere for small ``n``) and their weights
    ``cos^n / sum cos^n`` (directions ``(K, 3)``, weights ``(K,)``, float64)."""
    z_min = 0.0 if exponent <= 0 else max(0.0, math.exp(math.log(1e-8) / exponent))
    k = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1 - (1 - z_min) * k / count        # uniform in cos over the cap: equal areas
    phi = k * math.pi * (3 - math.sqrt(5))
    r = torch.sqrt(1 - z * z)
    lobe = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)
    weights = z ** exponent
    return lobe, weights / weights.sum()
