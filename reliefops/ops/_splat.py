"""Point splats with a z-test and hole filling (``method="splat"``).

One algorithm, two grids: :func:`splat_warp` splats the warped texel vertex grid into the
texture-space offset map of :func:`reliefops.ops.prewarp.offset_map` (depth key
``1 + k3 d``), and ``render`` splats it straight into the view (pixels as the grid, camera
``z`` as the key; :mod:`reliefops.ops._splat_cpu` is the compiled CPU twin of that call).

Every valid vertex covers the cells of its footprint; a z-test keeps the nearest vertex per
cell; walls are drawn as lines; one or two rings of propagation that prefers the *farther*
neighbour fill the cracks that remain (the background shows through a disocclusion, as a
relief warp expects), bounded by a morphological closing so the silhouette never grows; each
covered cell evaluates its winner's first-order model of the surface.

- **Footprints: each vertex's own cell.**  A vertex owns the part of the source plane half
  way to each grid neighbour it is *linked* to (:func:`_linked`: on the same surface, not
  across a wall); nothing towards an unlinked one, so coverage ends at the quad's border or
  a mask's edge exactly where the mesh's does.  A candidate cell is covered when the
  vertex's model maps it into that source cell (with ``_SOURCE_EPS`` of overlap towards
  linked neighbours, so neighbouring cells leave no crack).  The cells tested are the box
  of the source cell's image through the model, so the footprint follows the local
  magnification and orientation: a rotated or magnified grid is tiled, a background
  vertex never wins through a gap in a magnified foreground.
- **Linking.**  Two neighbours are linked when their gap is at most ``_LINE_MIN_GAP`` cells,
  or at most ``_SMOOTH_RATIO`` times the gaps beyond each of them along the same direction
  (a magnified surface spreads its vertices evenly; a wall is a jump against its
  neighbours), and never beyond ``_MAX_LINK_GAP``.  Unlinked neighbours are joined by a
  line of cells (the stretched wall the mesh draws).
- **Sub-cell reconstruction.**  A cell evaluates its winner's model
  ``a(p) = a_v + M_v (p - x_v)``, ``M_v`` (``A x 2``) the derivative of the attributes with
  respect to position, from the differences to the grid neighbours (one-sided on the
  smoother side at a wall, central on smooth surfaces): exact wherever the warp is locally
  affine (a flat texture gives the identity map, a constant displacement an exact scaling
  about the epipole) and first-order elsewhere; filled cells extrapolate their source.
- **One packed key.**  ``(bits(depth) << 32) | vertex_id`` makes the z-test one
  ``scatter_reduce(amin)``; hole filling propagates the same keys with a max.

Failure modes (measured in ``docs/methods.md``): cracks wider than the fill (walls seen very
obliquely, large disocclusions) stay empty; walls are lines one cell thick; beyond
``_MAX_LINK_GAP`` cells per texel (extreme magnification, a camera right at the surface) the
surface is a lattice of lines with holes: ``render`` refuses a camera inside the relief
volume for that reason, and close-ups belong to ``mesh``.
"""

from __future__ import annotations

import torch

__all__ = ["splat_warp"]

# A vertex at exactly half a cell from two cells covers both (float noise never opens a gap).
_RADIUS_EPS = 1e-3
# Neighbouring footprints overlap by this much in source coordinates (texels): two
# vertices' first-order models disagree slightly at the cell boundary between them, and a
# pixel there must fall in at least one of the two cells.
_SOURCE_EPS = 0.05
# Hole filling: propagation steps (each fills one ring of cells) and the closing that bounds
# it: holes up to 2 * _FILL_ITERATIONS cells across are filled, the silhouette never grows.
_FILL_ITERATIONS = 2
# Drawn straight into a view (render), footprints are each vertex's exact source cell mapped
# through its model, so only one-pixel cracks (and walls between lines) remain: one ring is
# enough, and a second closes concave nooks of silhouettes that the truth leaves empty
# (measured: the pillars' IoU falls from 0.977 to 0.971 at 40 texels, nothing gains).
VIEW_FILL_ITERATIONS = 1
# Two one-sided differences count as the same smooth surface (use their average) when the
# longer is at most this multiple of the shorter; otherwise the shorter (smoother) side wins.
_SMOOTH_RATIO = 2.0
# Positions whose local Jacobian determinant is below this (cells^2 per unit of the vertex
# grid) are treated as degenerate: their attributes are copied, not extrapolated.
_MIN_DET = 1e-8

# Grid neighbours farther apart than this (cells, per axis) straddle a wall: the segment
# between them is drawn as a line of cells (footprints cover shorter gaps).
_LINE_MIN_GAP = 2.0
# ... and neighbours farther apart than this are never on one surface (the footprints, and
# so the candidate cells per vertex, stay bounded: magnification up to 16 is drawn whole).
_MAX_LINK_GAP = 16.0
# In a view: neighbours farther apart than this multiple of the gap their source step makes
# at one displacement straddle a wall (the height step, not the source step, made the gap).
_WALL_RATIO = 3.0

_EMPTY = -1


def _as_int_key(key: torch.Tensor) -> torch.Tensor:
    """Order-preserving int64 image of positive float keys (their float32 IEEE bits)."""
    return key.to(torch.float32).clamp_min(1e-30).view(torch.int32).to(torch.int64)


def _neighbour_differences(values: torch.Tensor, valid: torch.Tensor, dim: int
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """One difference per vertex along ``dim`` of ``(B, C, Hv, Wv)`` values (channels 0-1 are
    the positions): central on a smooth surface, the shorter one-sided difference at a wall,
    the only one at a border; ``ok`` is False where the vertex has no valid neighbour."""
    def shift(x, step):
        # x[..., k + step] along dim, invalid beyond the grid
        n = x.shape[dim]
        if step > 0:
            body = x.narrow(dim, step, n - step)
            pad = torch.zeros_like(x.narrow(dim, 0, step))
            return torch.cat([body, pad], dim)
        body = x.narrow(dim, 0, n + step)
        pad = torch.zeros_like(x.narrow(dim, 0, -step))
        return torch.cat([pad, body], dim)

    forward = shift(values, 1) - values
    backward = values - shift(values, -1)
    ok_f = valid & shift(valid, 1)
    ok_b = valid & shift(valid, -1)
    len_f = forward[:, 0:2].abs().amax(1, keepdim=True)
    len_b = backward[:, 0:2].abs().amax(1, keepdim=True)
    both = ok_f & ok_b
    smooth = both & (torch.maximum(len_f, len_b) <= _SMOOTH_RATIO * torch.minimum(len_f, len_b))
    use_f = ok_f & (~ok_b | (len_f <= len_b))
    diff = torch.where(use_f, forward, backward)
    diff = torch.where(smooth, 0.5 * (forward + backward), diff)
    return diff, ok_f | ok_b


def _local_models(grid_positions, valid, attributes, links):
    """Per-vertex derivative ``M (B, A, 2, Hv, Wv)`` of the attributes w.r.t. position, and
    the footprint: the cells to test ``[x - low, x + high]`` per axis (``(B, 2, Hv, Wv)``
    each) and the vertex's cell in source coordinates, ``[a - a_low, a + a_high]`` for the
    first two attributes (``(B, 2, Hv, Wv)`` each), see :func:`splat_warp`."""
    stacked = torch.cat([grid_positions, attributes.to(grid_positions.dtype)], dim=1)
    d_row, ok_row = _neighbour_differences(stacked, valid, 3)  # along j (source u)
    d_col, ok_col = _neighbour_differences(stacked, valid, 2)  # along i (source v)
    # Jacobian of position w.r.t. the vertex grid: columns d_row[:2], d_col[:2].
    a, c = d_row[:, 0], d_row[:, 1]
    b, d = d_col[:, 0], d_col[:, 1]
    det = a * d - b * c
    usable = (ok_row & ok_col)[:, 0] & (det.abs() > _MIN_DET)
    inv_det = torch.where(usable, 1.0 / torch.where(usable, det, torch.ones_like(det)),
                          torch.zeros_like(det))
    # M = [da_row da_col] @ inv([[a, b], [c, d]]) = [da_row da_col] @ [[d, -b], [-c, a]] / det
    da_row, da_col = d_row[:, 2:], d_col[:, 2:]
    m_x = (da_row * d[:, None] - da_col * c[:, None]) * inv_det[:, None]
    m_y = (da_col * a[:, None] - da_row * b[:, None]) * inv_det[:, None]
    model = torch.stack([m_x, m_y], dim=2)  # (B, A, 2, Hv, Wv)
    # The vertex's cell in source coordinates: half way to each neighbour on the same
    # surface (nothing beyond the quad's border or a mask's edge).
    src_low, src_high = _footprints(attributes[:, :2].to(grid_positions.dtype), links)
    # The cells to test: the box of that cell's image through the local model, whose
    # inverse maps a source step to a position step (d(position)/d(u, v) = inv(M_uv), M_uv
    # the derivative of u, v w.r.t. position).  Where the model is unusable (M = 0), half way
    # to the neighbours in position.
    mux, muy = model[:, 0, 0], model[:, 0, 1]
    mvx, mvy = model[:, 1, 0], model[:, 1, 1]
    det_m = mux * mvy - muy * mvx
    usable = det_m != 0
    inv_m = torch.where(usable, 1.0 / torch.where(usable, det_m, torch.ones_like(det_m)),
                        torch.zeros_like(det_m))
    jac = torch.stack([torch.stack([mvy * inv_m, -muy * inv_m], 1),
                       torch.stack([-mvx * inv_m, mux * inv_m], 1)], 1)  # (B, 2, 2, Hv, Wv)
    lows, highs = [], []
    for su in (-src_low[:, 0], src_high[:, 0]):
        for sv in (-src_low[:, 1], src_high[:, 1]):
            corner = jac[:, :, 0] * su[:, None] + jac[:, :, 1] * sv[:, None]  # (B, 2, Hv, Wv)
            lows.append(corner)
            highs.append(corner)
    low = torch.stack(lows).amin(0).neg().clamp_min(0.0)
    high = torch.stack(highs).amax(0).clamp_min(0.0)
    pos_low, pos_high = _footprints(grid_positions, links)
    keep = usable[:, None]
    low = torch.where(keep, low, pos_low) + _RADIUS_EPS
    high = torch.where(keep, high, pos_high) + _RADIUS_EPS
    return model, (low, high), (src_low, src_high)


def _linked(grid_positions: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Whether each pair of grid neighbours along ``dim`` (``k``, ``k + 1``; ``(B, 1, ...)``
    with ``n - 1`` along ``dim``) lies on one surface, rather than across a wall.

    Their gap (max norm, in cells) must be at most ``_MAX_LINK_GAP``, and at most
    ``_LINE_MIN_GAP`` or at most ``_SMOOTH_RATIO`` times the gap on the far side of each end
    along the same direction (``k - 1 .. k`` and ``k + 1 .. k + 2``): a magnified surface
    spreads its vertices evenly, a wall is a jump against its neighbours.  Beyond the grid
    or an invalid vertex there is no far side, which does not object (but one far side must
    exist); invalid vertices link nothing."""
    n = grid_positions.shape[dim]
    gap = (grid_positions.narrow(dim, 1, n - 1) - grid_positions.narrow(dim, 0, n - 1)
           ).abs().amax(1, keepdim=True)
    both = valid.narrow(dim, 1, n - 1) & valid.narrow(dim, 0, n - 1)
    # NaN where a pair is not both valid: every comparison with it is then False
    gap = torch.where(both, gap, torch.full_like(gap, float("nan")))
    pad = torch.full_like(gap.narrow(dim, 0, 1), float("nan"))
    before = torch.cat([pad, gap.narrow(dim, 0, n - 2)], dim)  # the pair k - 1 .. k
    after = torch.cat([gap.narrow(dim, 1, n - 2), pad], dim)  # the pair k + 1 .. k + 2
    close = gap <= _LINE_MIN_GAP
    # a missing far side (the grid's end, an invalid vertex) does not object, but one must
    # be there to compare with
    no_before, no_after = torch.isnan(before), torch.isnan(after)
    even = ((no_before | (gap <= _SMOOTH_RATIO * before))
            & (no_after | (gap <= _SMOOTH_RATIO * after)) & ~(no_before & no_after))
    return both & (gap <= _MAX_LINK_GAP) & (close | even)


def _linked_by_tangents(grid_positions: torch.Tensor, valid: torch.Tensor,
                        sources: torch.Tensor, tangents: torch.Tensor, dim: int
                        ) -> torch.Tensor:
    """Whether each pair of grid neighbours along ``dim`` lies on one surface, judged against
    the magnification where they are (a view, whose projection is known): their gap (max
    norm, in cells) is at most ``_LINE_MIN_GAP``, or at most ``_SMOOTH_RATIO`` times the gap
    that their source step would have at one displacement (``|source step| * max(t_k,
    t_k+1)``, ``tangents`` the cells per unit of source ``u`` (channel 0) or ``v`` (1) at
    fixed displacement).  A wall is a pair whose height difference, not its source step,
    makes the gap; the test reads nothing beyond the pair, so the quad's half-texel border
    ring, a foreshortened neighbour or any magnification (no cap) cannot break a link.

    Args:
        grid_positions: ``(B, 2, Hv, Wv)``; valid: ``(B, 1, Hv, Wv)``; sources: ``(B, 2, Hv,
            Wv)`` source ``u, v``; tangents: ``(B, 2, Hv, Wv)``, non-negative.

    Returns:
        ``(B, 1, ...)`` bool with ``n - 1`` along ``dim``."""
    n = grid_positions.shape[dim]

    def pair(x):
        return x.narrow(dim, 1, n - 1), x.narrow(dim, 0, n - 1)

    (p1, p0), (s1, s0), (v1, v0) = pair(grid_positions), pair(sources), pair(valid)
    gap = (p1 - p0).abs().amax(1, keepdim=True)
    axis = 0 if dim == 3 else 1  # rows step source u, columns source v
    t1, t0 = pair(tangents[:, axis:axis + 1])
    flat = (s1[:, axis:axis + 1] - s0[:, axis:axis + 1]).abs() * torch.maximum(t0, t1)
    return v0 & v1 & ((gap <= _LINE_MIN_GAP) | (gap <= _WALL_RATIO * flat))


def _links(grid_positions: torch.Tensor, valid: torch.Tensor, sources: torch.Tensor | None = None,
           tangents: torch.Tensor | None = None) -> dict[int, torch.Tensor]:
    """Links along rows (dim 3) and columns (dim 2), where the grid has pairs: one
    evaluation shared by the footprints and the wall lines.  With ``tangents`` (a view:
    :func:`_linked_by_tangents`), else from the neighbouring gaps (:func:`_linked`)."""
    if tangents is None:
        return {dim: _linked(grid_positions, valid, dim) for dim in (3, 2)
                if grid_positions.shape[dim] >= 2}
    return {dim: _linked_by_tangents(grid_positions, valid, sources, tangents, dim)
            for dim in (3, 2) if grid_positions.shape[dim] >= 2}


def _footprints(values: torch.Tensor, links: dict[int, torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-vertex reach ``[v - low, v + high]`` of ``values`` ``(B, 2, Hv, Wv)`` (positions or
    source coordinates): half way to its farthest grid neighbour on each side, over the
    neighbours on the same surface (``links``, :func:`_links`; the others are joined by wall
    lines).
    A vertex on the quad's border or a mask's edge reaches nothing beyond it, so the
    coverage ends exactly where the mesh's does."""
    low = torch.zeros_like(values)
    high = torch.zeros_like(values)
    for dim, linked in links.items():
        n = values.shape[dim]
        for step in (1, -1):
            # Views of the neighbour (`nb`) and of the vertex itself (`me`) along `dim`; the
            # pair between them is `linked` at the smaller index of the two.
            nb_start, me_start = max(step, 0), max(-step, 0)
            delta = values.narrow(dim, nb_start, n - 1) - values.narrow(dim, me_start, n - 1)
            half = torch.where(linked, 0.5 * delta, torch.zeros_like(delta))
            lo, hi = low.narrow(dim, me_start, n - 1), high.narrow(dim, me_start, n - 1)
            lo.copy_(torch.maximum(lo, -half))
            hi.copy_(torch.maximum(hi, half))
    return low, high


def _wall_lines(grid_positions, ray_param, valid, size, links):
    """Cells along the segments between grid neighbours that land far apart (walls).

    Returns ``(cells, keys, pairs)``: flat cell indices (``B * Ho * Wo`` = outside), packed
    z-test keys whose ids are ``num_vertices + pair`` and the ``(P, 2)`` flat vertex ids of
    each long pair."""
    batch, _, hv, wv = grid_positions.shape
    ho, wo = size
    device = grid_positions.device
    ids = torch.arange(batch * hv * wv, device=device).reshape(batch, hv, wv)
    ok = valid[:, 0]
    pos = grid_positions
    ends = []
    for di, dj in ((0, 1), (1, 0)):  # row and column neighbours
        a = (slice(None), slice(0, hv - di), slice(0, wv - dj))
        b = (slice(None), slice(di, hv), slice(dj, wv))
        if (3 if dj else 2) not in links:
            continue
        gap = (pos[:, :, di:, dj:] - pos[:, :, :hv - di, :wv - dj]).abs().amax(1)
        linked = links[3 if dj else 2][:, 0]
        long = ok[a] & ok[b] & ~linked & torch.isfinite(gap)
        ends.append(torch.stack([ids[a][long], ids[b][long]], 1))
    if not ends:
        ends.append(torch.zeros(0, 2, dtype=torch.int64, device=device))
    pairs = torch.cat(ends)
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    if pairs.numel() == 0:
        return empty, empty, pairs.reshape(0, 2)
    pos_flat = pos.permute(0, 2, 3, 1).reshape(-1, 2)
    s_flat = ray_param.reshape(-1)
    xa, xb = pos_flat[pairs[:, 0]], pos_flat[pairs[:, 1]]
    # Cap the samples per wall: views this oblique are beyond what a splat should fill.
    steps = (xb - xa).abs().amax(1).clamp(max=max(ho, wo)).ceil().long() + 1
    pair = torch.repeat_interleave(torch.arange(pairs.shape[0], device=device), steps)
    start = torch.cumsum(steps, 0) - steps
    k = torch.arange(pair.numel(), device=device) - start[pair]
    t = (k.to(pos.dtype) / (steps[pair] - 1).to(pos.dtype))[:, None]
    pa, pb = xa[pair], xb[pair]
    point = torch.round(pa + t * (pb - pa))
    # Along its major axis a line never rounds past its own end points (a wall ends where
    # its vertices are); across it, the nearest cell row or column is drawn.
    major = ((pb - pa).abs().argmax(1, keepdim=True) == torch.arange(2, device=device))
    lo = torch.where(major, torch.ceil(torch.minimum(pa, pb) - _RADIUS_EPS), point)
    hi = torch.where(major, torch.floor(torch.maximum(pa, pb) + _RADIUS_EPS), point)
    point = torch.minimum(torch.maximum(point, lo), hi)
    inside = ((point[:, 0] >= 0) & (point[:, 0] <= wo - 1) & (point[:, 1] >= 0)
              & (point[:, 1] <= ho - 1))
    b_idx = pairs[pair, 0] // (hv * wv)
    cells = (b_idx * ho + point[:, 1].clamp(0, ho - 1).long()) * wo + point[:, 0].clamp(
        0, wo - 1).long()
    cells = torch.where(inside, cells, torch.full_like(cells, batch * ho * wo))
    sa, sb = s_flat[pairs[pair, 0]], s_flat[pairs[pair, 1]]
    depth = sa + t[:, 0].to(sa.dtype) * (sb - sa)
    keys = (_as_int_key(depth) << 32) | (batch * hv * wv + pair)
    return cells, keys, pairs


def _max3(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Max over each element and its two neighbours along ``dim`` (grid edges: the two)."""
    out = x.clone()
    n = x.shape[dim]
    out.narrow(dim, 1, n - 1).copy_(torch.maximum(out.narrow(dim, 1, n - 1),
                                                  x.narrow(dim, 0, n - 1)))
    out.narrow(dim, 0, n - 1).copy_(torch.maximum(out.narrow(dim, 0, n - 1),
                                                  x.narrow(dim, 1, n - 1)))
    return out


def _erode3(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Boolean 3-wide erosion along ``dim``; outside the grid counts as empty."""
    out = torch.zeros_like(x)
    n = x.shape[dim]
    if n >= 3:
        out.narrow(dim, 1, n - 2).copy_(x.narrow(dim, 0, n - 2) & x.narrow(dim, 1, n - 2)
                                        & x.narrow(dim, 2, n - 2))
    return out


def _fill_holes(best: torch.Tensor, iterations: int) -> torch.Tensor:
    """Propagate packed keys ``(B, Ho, Wo)`` (``-1`` = empty) into empty cells, the largest
    key (the farthest neighbour) of each 3x3 neighbourhood first, then keep only the closing
    of the original coverage: holes up to ``2 * iterations`` cells across are filled, the
    silhouette does not grow."""
    if iterations == 0:
        return best
    # Work on a grid padded by `iterations` empty cells: the closing is then that of the
    # unbounded plane, with no border effect (a hole next to the grid's edge is closed).
    k = iterations
    padded = torch.nn.functional.pad(best, (k, k, k, k), value=_EMPTY)
    covered = padded >= 0
    filled = padded
    for _ in range(iterations):  # a fixed, tiny number of whole-image steps
        grown = _max3(_max3(filled, 2), 1)
        filled = torch.where(filled >= 0, filled, grown)
    # Closing = erosion of the dilated coverage (the fill was exactly a 3x3 dilation).
    keep = filled >= 0
    for _ in range(iterations):
        keep = _erode3(_erode3(keep, 2), 1)
    out = torch.where(keep | covered, filled, torch.full_like(filled, _EMPTY))
    return out[:, k:-k, k:-k]


def splat_warp(grid_positions: torch.Tensor, ray_param: torch.Tensor, valid: torch.Tensor,
               attributes: torch.Tensor, size: tuple[int, int],
               fill_iterations: int = _FILL_ITERATIONS, tangents: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Splat a warped texel vertex grid into a grid of cells, nearest wins, holes filled.

    Each valid vertex ``v`` at ``x_v`` covers the cells ``c`` whose source coordinates by its
    model, ``a_v + M_v (c - x_v)`` (the first two attributes), fall in its source cell (half
    way to each linked grid neighbour, see the module docstring); per cell the vertex with
    the smallest ``ray_param`` wins; unlinked neighbours are joined by lines of cells; empty
    cells are then filled from their farthest (largest ``ray_param``) covered neighbour,
    ``fill_iterations`` rings deep, within the closing of the coverage.  A covered cell ``p``
    gets ``a_v + M_v (p - x_v)``, the winner's attributes extrapolated by its local
    derivative (a line's cells interpolate between its two ends), its source coordinates
    kept within the winner's source cell (a filled cell's extrapolation would leave it: one
    cell of a minified view is several texels) and its further attributes within the range
    the valid vertices hold (a first-order model overshoots at a curved top).

    Convention:
        Grid space: output cell ``(row y, col x)`` is the point ``(x, y)``, cell centres at
        integers, ``x`` first in ``grid_positions``.  Vertices form a grid (row ``i``,
        column ``j``) whose neighbours are neighbours on the surface
        (:func:`reliefops.ops.prewarp.texel_vertex_grid`).

    Empty (invalid) vertices are never drawn, and holes are filled only from covered cells
    (never across more than ``2 * fill_iterations`` cells), so empty regions stay empty.
    Extrapolation uses only valid neighbours; an isolated vertex copies its attributes.

    Args:
        grid_positions: ``(B, 2, Hv, Wv)`` warped vertex positions in grid space.
        ray_param: ``(B, 1, Hv, Wv)`` positive depth key of each vertex, smaller = nearer
            (``1 + k3 d`` in the pre-warp plane; camera ``z`` in a view).
        valid: ``(B, 1, Hv, Wv)`` bool.
        attributes: ``(B, A, Hv, Wv)`` attributes, the first two the source coordinates
            (source ``u``, ``v``, displacement).
        size: ``(Ho, Wo)`` of the output grid.
        fill_iterations: rings of hole filling (2 in texture space; ``render`` uses
            :data:`VIEW_FILL_ITERATIONS` in a view).
        tangents: ``(B, 2, Hv, Wv)`` cells per unit of source ``u`` and ``v`` at each vertex
            at fixed displacement (the local magnification, known in a view): neighbours are
            then linked by :func:`_linked_by_tangents`, with no cap on their gap.  None
            (texture space): by :func:`_linked`, from the neighbouring gaps.

    Returns:
        ``(values, mask)``: ``(B, A, Ho, Wo)`` (0 where empty) and ``(B, 1, Ho, Wo)`` bool.

    Example:
        >>> ys, xs = torch.meshgrid(torch.arange(4.), torch.arange(4.), indexing="ij")
        >>> pos = torch.stack([xs, ys])[None] * 1.5  # a uniform 1.5x magnification
        >>> vals, mask = splat_warp(pos, torch.ones(1, 1, 4, 4),
        ...     torch.ones(1, 1, 4, 4, dtype=torch.bool), pos / 1.5, (6, 6))
        >>> bool(mask[..., :5, :5].all()), float(vals[0, 0, 2, 3])  # cell x = 3 -> u = 2
        (True, 2.0)
    """
    batch, num_attr, hv, wv = attributes.shape
    ho, wo = size
    device = grid_positions.device
    values = attributes.new_zeros(batch, num_attr, ho, wo)
    mask = torch.zeros(batch, 1, ho, wo, dtype=torch.bool, device=device)
    if batch == 0 or hv == 0 or wv == 0 or ho == 0 or wo == 0:
        return values, mask
    valid = valid & torch.isfinite(grid_positions).all(1, keepdim=True)
    sources = attributes[:, :2].to(grid_positions.dtype)
    links = _links(grid_positions, valid, sources, tangents)
    model, (low, high), (src_low, src_high) = _local_models(grid_positions, valid, attributes,
                                                            links)
    # --- splat: footprint candidates of every vertex, one packed-key z-test ---------------
    # Each vertex's candidates are the cells of its footprint box within the grid, listed
    # once (memory: the boxes' total area, about the covered cells; any magnification).
    first = torch.ceil(grid_positions - low).clamp_min(0)  # (B, 2, Hv, Wv)
    size_xy = torch.tensor([wo - 1, ho - 1], dtype=grid_positions.dtype,
                           device=device)[None, :, None, None]
    last = torch.minimum(torch.floor(grid_positions + high), size_xy)
    extent = torch.where(valid, (last - first + 1).clamp_min(0),
                         torch.zeros_like(first))  # cells per axis, 0 if invalid
    # A candidate is covered when the vertex's model maps it into the vertex's cell in
    # source coordinates, with a little overlap towards linked neighbours (so neighbouring
    # cells leave no crack) and none past a free side (the quad's border stays exact).
    src_low = torch.where(src_low > 0, src_low + _SOURCE_EPS, src_low)
    src_high = torch.where(src_high > 0, src_high + _SOURCE_EPS, src_high)
    model_xy = model[:, :2].to(grid_positions.dtype)  # (B, 2, 2, Hv, Wv): u, v by x, y
    dump = batch * ho * wo
    vertex_id = torch.arange(batch * hv * wv, device=device).reshape(batch, hv, wv)
    key = (_as_int_key(ray_param[:, 0]) << 32) | vertex_id
    best = torch.full((dump + 1,), torch.iinfo(torch.int64).max, dtype=torch.int64,
                      device=device)
    per_x = extent[:, 0].reshape(-1).long()
    count = per_x * extent[:, 1].reshape(-1).long()
    vert = torch.repeat_interleave(torch.arange(count.numel(), device=device), count)
    k = torch.arange(vert.numel(), device=device) - (torch.cumsum(count, 0) - count)[vert]

    def per_vertex(x):  # (B, C, Hv, Wv) -> (B * Hv * Wv, C)
        return x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])

    start = per_vertex(first)[vert]
    cx = start[:, 0] + (k % per_x[vert]).to(start.dtype)
    cy = start[:, 1] + (k // per_x[vert]).to(start.dtype)
    pos_v = per_vertex(grid_positions)[vert]
    dx, dy = cx - pos_v[:, 0], cy - pos_v[:, 1]
    m_flat = model_xy.permute(0, 3, 4, 1, 2).reshape(-1, 2, 2)[vert]
    lo_flat, hi_flat = per_vertex(src_low)[vert], per_vertex(src_high)[vert]
    ok = torch.ones_like(dx, dtype=torch.bool)
    for a in range(2):
        step = m_flat[:, a, 0] * dx + m_flat[:, a, 1] * dy
        ok = ok & (step >= -lo_flat[:, a]) & (step <= hi_flat[:, a])
    cell = (vert // (hv * wv)) * (ho * wo) + cy.long() * wo + cx.long()
    best.scatter_reduce_(0, torch.where(ok, cell, torch.full_like(cell, dump)),
                         key.reshape(-1)[vert], reduce="amin", include_self=True)
    line_cell, line_key, pairs = _wall_lines(grid_positions, ray_param, valid, size, links)
    best.scatter_reduce_(0, line_cell, line_key, reduce="amin", include_self=True)
    best = best[:dump].reshape(batch, ho, wo)
    best = torch.where(best == torch.iinfo(torch.int64).max, torch.full_like(best, _EMPTY), best)
    # --- hole filling (farther neighbour first), bounded by a closing ----------------------
    best = _fill_holes(best, fill_iterations)
    # --- evaluate the winners' local models at the cell centres ---------------------------
    flat = best.reshape(-1)
    covered = (flat >= 0).nonzero()[:, 0]
    winner = flat[covered] & 0xFFFFFFFF
    b_idx, rest = covered // (ho * wo), covered % (ho * wo)
    p = torch.stack([rest % wo, rest // wo], 1).to(grid_positions.dtype)  # (n, 2) x, y
    pos_flat = grid_positions.permute(0, 2, 3, 1).reshape(-1, 2)
    attr_flat = attributes.permute(0, 2, 3, 1).reshape(-1, num_attr)
    num_vertices = batch * hv * wv
    on_line = winner >= num_vertices
    vert = torch.where(on_line, torch.zeros_like(winner), winner)
    delta = p - pos_flat[vert]  # (n, 2)
    model_flat = model.permute(0, 3, 4, 1, 2).reshape(-1, num_attr, 2)
    step = (model_flat[vert] @ delta[:, :, None])[..., 0]
    # within the winner's source cell (footprint cells already are; filled cells not)
    step_uv = torch.minimum(torch.maximum(step[:, :2], -per_vertex(src_low)[vert]),
                            per_vertex(src_high)[vert])
    step = torch.cat([step_uv, step[:, 2:]], 1)
    out = attr_flat[vert] + step.to(attributes.dtype)
    if pairs.numel():
        # Wall cells: linear interpolation between the pair's ends, at the projection of the
        # cell centre on the segment (the stretched wall the mesh would draw).
        line_ids = on_line.nonzero()[:, 0]
        va, vb = pairs[winner[line_ids] - num_vertices].unbind(1)
        xa, xb = pos_flat[va], pos_flat[vb]
        seg = xb - xa
        t = ((p[line_ids] - xa) * seg).sum(1) / (seg * seg).sum(1)
        t = t.clamp(0, 1).to(attributes.dtype)[:, None]
        out[line_ids] = attr_flat[va] + t * (attr_flat[vb] - attr_flat[va])
    if num_attr > 2:
        # within the range of the valid vertices' values (per batch item)
        extra = attributes[:, 2:].permute(1, 0, 2, 3).reshape(num_attr - 2, batch, -1)
        keep = valid[:, 0].reshape(1, batch, -1)
        big = torch.finfo(extra.dtype).max
        lowest = torch.where(keep, extra, torch.full_like(extra, big)).amin(2)  # (A - 2, B)
        highest = torch.where(keep, extra, torch.full_like(extra, -big)).amax(2)
        out[:, 2:] = torch.minimum(torch.maximum(out[:, 2:], lowest.T[b_idx]),
                                   highest.T[b_idx])
    values[b_idx, :, rest // wo, rest % wo] = out
    mask.view(batch, -1)[b_idx, rest] = True
    return values, mask
