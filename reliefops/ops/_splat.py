"""Point splats with a z-test and hole filling (``method="splat"``).

One algorithm, two grids: :func:`splat_warp` splats the warped texel vertex grid into the
texture-space offset map of :func:`reliefops.ops.prewarp.offset_map` (depth key
``1 + k3 d``), and ``render`` splats it straight into the view (pixels as the grid, camera
``z`` as the key; :mod:`reliefops.engines.splat_cpu` is the compiled CPU twin of that call).

Every valid vertex covers the cells of its footprint; a z-test keeps the nearest vertex per
cell; walls are drawn as the mesh's triangles; one or two rings of propagation that prefers
the *farther* neighbour fill the cracks that remain (the background shows through a
disocclusion, as a relief warp expects), bounded by a morphological closing so the
silhouette never grows; each covered cell evaluates its winner's first-order model of the surface.

- **Footprints: each vertex's own cell.**  A vertex owns the part of the source plane half
  way to each grid neighbour it is *linked* to (:func:`_linked`: on the same surface, not
  across a wall); nothing towards an unlinked one, so coverage ends at the quad's border or
  a mask's edge exactly where the mesh's does.  A candidate cell is covered when the
  vertex's model maps it into that source cell (with ``_SOURCE_EPS`` of overlap towards
  linked neighbours, so neighbouring cells leave no crack, and within ``_EDGE_EPS`` cells
  of it, as the mesh's edges, so a border through a cell centre is no tie that rounding
  decides).  The cells tested are the box
  of the source cell's image through the model, so the footprint follows the local
  magnification and orientation: a rotated or magnified grid is tiled, a background
  vertex never wins through a gap in a magnified foreground.
- **Linking.**  Two neighbours are linked when their gap is at most ``_LINE_MIN_GAP`` cells,
  or at most ``_SMOOTH_RATIO`` times the gaps beyond each of them along the same direction
  (a magnified surface spreads its vertices evenly; a wall is a jump against its
  neighbours), and never beyond ``_MAX_LINK_GAP``.  The cells beside unlinked neighbours
  (or neighbours stretched beyond ``_STRETCH_RATIO`` of the flat gap, which footprints need
  not bridge) are drawn as the mesh's two triangles (the stretched wall the mesh draws),
  scan-converted with perspective-correct depth; back-facing ones are culled, and so are
  footprints whose model faces away.  In a view, a vertex where the relief folds away (a
  mesh triangle of a cell around it faces away: the relief's own silhouette, where a
  first-order model spans the fold) draws no footprint, and the cells around it are drawn
  as triangles too (:func:`_folded_vertices`).
- **Sub-cell reconstruction.**  A cell evaluates its winner's model
  ``a(p) = a_v + M_v (p - x_v)``, ``M_v`` (``A x 2``) the derivative of the attributes with
  respect to position, from the differences to the grid neighbours (one-sided on the
  smoother side at a wall, central on smooth surfaces): exact wherever the warp is locally
  affine (a flat texture gives the identity map, a constant displacement an exact scaling
  about the epipole) and first-order elsewhere; filled cells extrapolate their source.
- **One packed key.**  ``(bits(depth) << 32) | vertex_id`` makes the z-test one
  ``scatter_reduce(amin)``; hole filling propagates the same keys with a max.

Failure modes (measured in ``docs/methods.md``): cracks wider than the fill (walls seen very
obliquely, large disocclusions) stay empty; in texture space, beyond ``_MAX_LINK_GAP``
cells per texel, and in a close-up view beyond about 8 pixels per texel, footprints of a
smooth surface leave holes: ``render`` refuses a camera inside the relief
volume for that reason, and close-ups belong to ``mesh``.
"""

from __future__ import annotations

import torch

from reliefops.ops.raster import cell_diagonals, packed_key

__all__ = ["splat_warp"]

# A vertex at exactly half a cell from two cells covers both (float noise never opens a gap).
_RADIUS_EPS = 1e-3
# Neighbouring footprints overlap by this much in source coordinates (texels): two
# vertices' first-order models disagree slightly at the cell boundary between them, and a
# pixel there must fall in at least one of the two cells.
_SOURCE_EPS = 0.05
# A sample within this distance (cells, i.e. pixels in a view; the mesh's edge tolerance,
# ``raster._EDGE_EPS``) of a vertex's source cell is inside it, converted to source units
# by the vertex's model (``|du/dx| + |du/dy|`` per cell): a quad border or a mask's edge
# through a cell centre is then not a tie that the last bit of rounding decides (a framed
# view puts the look-at point, a corner, on the principal point, a pixel centre).
_EDGE_EPS = 1e-4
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
# In a view: neighbours farther apart than this multiple of that gap are drawn by the mesh's
# triangles of the cells beside them, linked or not (see :func:`_stretched`).
_STRETCH_RATIO = 1.5
# In a view: a triangle of the mesh faces away where its orientation is against the flat
# quad's by more than this fraction of its edges' squared length (edge-on ones do not count).
_FOLD_EPS = 1e-9

_EMPTY = -1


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
    gap, flat, both = _gaps(grid_positions, valid, sources, tangents, dim)
    return both & ((gap <= _LINE_MIN_GAP) | (gap <= _WALL_RATIO * flat))


def _gaps(grid_positions: torch.Tensor, valid: torch.Tensor, sources: torch.Tensor,
          tangents: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per pair of grid neighbours along ``dim`` (``(B, 1, ...)``, ``n - 1`` along ``dim``):
    its gap (max norm, cells), the gap its source step makes at one displacement
    (``|source step| * max(t_k, t_k+1)``, ``tangents`` the cells per unit of source ``u``
    (channel 0) or ``v`` (1) at fixed displacement) and whether both ends are valid."""
    n = grid_positions.shape[dim]

    def pair(x):
        return x.narrow(dim, 1, n - 1), x.narrow(dim, 0, n - 1)

    (p1, p0), (s1, s0), (v1, v0) = pair(grid_positions), pair(sources), pair(valid)
    gap = (p1 - p0).abs().amax(1, keepdim=True)
    axis = 0 if dim == 3 else 1  # rows step source u, columns source v
    t1, t0 = pair(tangents[:, axis:axis + 1])
    flat = (s1[:, axis:axis + 1] - s0[:, axis:axis + 1]).abs() * torch.maximum(t0, t1)
    return gap, flat, v0 & v1


def _stretched(grid_positions: torch.Tensor, valid: torch.Tensor, sources: torch.Tensor,
               tangents: torch.Tensor) -> dict[int, torch.Tensor]:
    """Pairs of grid neighbours (as :func:`_links`) whose gap is more than a cell and more
    than ``_STRETCH_RATIO`` times what their source step makes at one displacement
    (:func:`_gaps`): linked or not, the footprints (each its vertex's source cell through
    its own first-order model, the smoother side's at a height step) need not reach across
    them, so the cells beside them are drawn as the mesh's triangles too
    (:func:`_wall_cells`)."""
    out = {}
    for dim in (3, 2):
        if grid_positions.shape[dim] >= 2:
            gap, flat, both = _gaps(grid_positions, valid, sources, tangents, dim)
            out[dim] = both & (gap > 1.0) & (gap > _STRETCH_RATIO * flat)
    return out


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
            # Back to the full grid, zero where a vertex has no neighbour on this side (a
            # zero never raises the running maximum: low and high are >= 0).  Out of place,
            # not a copy_ into views: the maximum's backward reads its inputs (a gradient
            # w.r.t. the displacement or the camera flows through the footprints).
            before, after = (0, 1) if me_start == 0 else (1, 0)
            pad = (before, after, 0, 0) if dim == 3 else (0, 0, before, after)
            full = torch.nn.functional.pad(half, pad)
            low = torch.maximum(low, -full)
            high = torch.maximum(high, full)
    return low, high


def _wall_cells(valid: torch.Tensor, links: dict[int, torch.Tensor],
                stretched: dict[int, torch.Tensor], folded: torch.Tensor | None = None
                ) -> torch.Tensor:
    """``(B, Hv - 1, Wv - 1)`` bool: the cells of the vertex grid with a wall on an edge (its
    two ends valid and not linked, :func:`_links`): the cells the footprints leave to the
    wall triangles (:func:`_wall_triangles`)."""
    ok = valid[:, 0]
    batch, hv, wv = ok.shape
    cells = torch.zeros(batch, max(hv - 1, 0), max(wv - 1, 0), dtype=torch.bool,
                        device=valid.device)
    if hv < 2 or wv < 2:
        return cells
    rows = ok[:, :, 1:] & ok[:, :, :-1] & ~links[3][:, 0]  # (B, Hv, Wv - 1)
    cols = ok[:, 1:] & ok[:, :-1] & ~links[2][:, 0]  # (B, Hv - 1, Wv)
    if stretched:
        rows, cols = rows | stretched[3][:, 0], cols | stretched[2][:, 0]
    cells = rows[:, :-1] | rows[:, 1:] | cols[:, :, :-1] | cols[:, :, 1:]
    if folded is not None:
        f = folded[:, 0]
        cells = cells | f[:, :-1, :-1] | f[:, :-1, 1:] | f[:, 1:, :-1] | f[:, 1:, 1:]
    return cells


def _folded_vertices(grid_positions: torch.Tensor, valid: torch.Tensor, height: torch.Tensor,
                     orientation: torch.Tensor) -> torch.Tensor:
    """``(B, 1, Hv, Wv)`` bool: the valid corners of every cell the surface folds over in
    (one of the mesh's two triangles of the cell, :func:`reliefops.ops.raster.cell_diagonals`,
    faces away: its orientation in the grid is clearly not ``orientation``, more than
    ``_FOLD_EPS`` of its edges' squared length).  A vertex there is where the relief turns
    away from the viewer (its own silhouette): its first-order model, a difference across
    the fold, maps its cell past the silhouette on one side and short of it on the other,
    so it draws no footprint, and the cells around it are drawn as the mesh's triangles
    (:func:`_wall_cells`), whose back faces are culled as the mesh culls them."""
    batch, _, hv, wv = grid_positions.shape
    out = torch.zeros_like(valid)
    if hv < 2 or wv < 2:
        return out
    diagonal = cell_diagonals(height, valid)  # (B, Hv - 1, Wv - 1)
    x, y, ok = grid_positions[:, 0], grid_positions[:, 1], valid[:, 0]

    def corner(di, dj):
        return (x[:, di:hv - 1 + di, dj:wv - 1 + dj], y[:, di:hv - 1 + di, dj:wv - 1 + dj],
                ok[:, di:hv - 1 + di, dj:wv - 1 + dj])

    a, b, c, d = corner(0, 0), corner(0, 1), corner(1, 0), corner(1, 1)
    sign = orientation.to(x.dtype)[:, None, None]

    def away(p0, p1, p2):  # written out as the kernel's _faces_away
        e1x, e1y, e2x, e2y = p1[0] - p0[0], p1[1] - p0[1], p2[0] - p0[0], p2[1] - p0[1]
        area = e1x * e2y - e1y * e2x
        scale = (e1x * e1x + e1y * e1y) + (e2x * e2x + e2y * e2y)
        return p0[2] & p1[2] & p2[2] & (area * sign < -_FOLD_EPS * scale)

    folded = torch.where(diagonal, away(a, b, d) | away(a, d, c), away(a, b, c) | away(d, c, b))
    body = out[:, 0]
    for di in (0, 1):
        for dj in (0, 1):
            part = body[:, di:hv - 1 + di, dj:wv - 1 + dj]
            part |= folded
    return out & valid


def _triangle_spans(p0, p1, p2, rows):
    """The pixels ``[c0, c1]`` of row ``rows`` that a triangle covers: the centres within
    ``_RADIUS_EPS`` (horizontally) of its part within ``_RADIUS_EPS`` of the row's line, so
    shared edges never crack.  ``p* (n, 2)`` float, ``rows (n,)``; the span is the extent
    of the triangle's three edges clipped to that slab (``c1 < c0``: none)."""
    lo = torch.full_like(rows, float("inf"))
    hi = torch.full_like(rows, float("-inf"))
    for a, b in ((p0, p1), (p1, p2), (p2, p0)):
        ex, ey = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        flat = ey == 0
        safe = torch.where(flat, torch.ones_like(ey), ey)
        ta = (rows - _RADIUS_EPS - a[:, 1]) / safe
        tb = (rows + _RADIUS_EPS - a[:, 1]) / safe
        inside = (a[:, 1] >= rows - _RADIUS_EPS) & (a[:, 1] <= rows + _RADIUS_EPS)
        t0 = torch.where(flat, torch.zeros_like(ta), torch.minimum(ta, tb).clamp_min(0.0))
        t1 = torch.where(flat, torch.ones_like(ta), torch.maximum(ta, tb).clamp_max(1.0))
        hit = torch.where(flat, inside, t0 <= t1)
        x0, x1 = a[:, 0] + t0 * ex, a[:, 0] + t1 * ex
        lo = torch.where(hit, torch.minimum(lo, torch.minimum(x0, x1)), lo)
        hi = torch.where(hit, torch.maximum(hi, torch.maximum(x0, x1)), hi)
    return torch.ceil(lo - _RADIUS_EPS), torch.floor(hi + _RADIUS_EPS)


def _triangle_weights(p, p0, p1, p2, z0, z1, z2):
    """Perspective-correct weights ``(n, 3)`` (summing to 1) of a triangle's corners at
    pixels ``p`` (``(n, 2)``), and the depth there: the barycentric coordinates, clamped to
    the triangle (a filled pixel just outside it takes its nearest edge's values, so the
    attributes stay within the cell), each divided by its corner's depth key."""
    # Written out term by term in the kernel's order (``splat_cpu._triangle_weights``), so
    # that both round alike.
    e1, e2, dp = p1 - p0, p2 - p0, p - p0
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    l1 = (dp[:, 0] * e2[:, 1] - dp[:, 1] * e2[:, 0]) / det
    l2 = (e1[:, 0] * dp[:, 1] - e1[:, 1] * dp[:, 0]) / det
    l0 = (1.0 - l1 - l2).clamp_min(0.0)
    l1, l2 = l1.clamp_min(0.0), l2.clamp_min(0.0)
    norm = l0 + l1 + l2
    w0, w1, w2 = l0 / norm / z0, l1 / norm / z1, l2 / norm / z2
    total = w0 + w1 + w2
    return torch.stack([w0 / total, w1 / total, w2 / total], 1), 1.0 / total


def _wall_triangles(grid_positions, ray_param, valid, height, size, links, stretched,
                    orientation, folded=None):
    """The mesh's two triangles of every wall cell (:func:`_wall_cells`), scan-converted.

    A wall (two neighbours whose gap their source step does not explain) covers the stretched
    cells on either side of it, as the mesh draws them: each such cell is split along the
    diagonal of :func:`reliefops.ops.raster.cell_diagonals` (``height`` the values its rule
    reads), a triangle with an invalid corner is dropped.  A triangle covers the pixels of
    :func:`_triangle_spans` row by row (the candidates are its area plus its outline, never
    its bounding box), with the perspective-correct depth of :func:`_triangle_weights`.  A
    triangle whose orientation in the grid is not ``orientation`` (``(B,)`` +-1, that of
    the flat quad) faces away, and the mesh culls it: it is not drawn either.

    Returns ``(cells, keys, triangles)``: flat cell indices (``B * Ho * Wo`` = outside),
    packed z-test keys whose ids are ``num_vertices + triangle`` and the ``(T, 3)`` flat
    vertex ids of each triangle, in the order of the cells, first triangle first."""
    batch, _, hv, wv = grid_positions.shape
    ho, wo = size
    device = grid_positions.device
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    walls = _wall_cells(valid, links, stretched, folded)
    if not bool(walls.any()):
        return empty, empty, empty.reshape(0, 3)
    diagonal = cell_diagonals(height, valid)[walls]
    b, i, j = walls.nonzero().unbind(1)
    a = (b * hv + i) * wv + j  # corners A (i, j), B (i, j + 1), C (i + 1, j), D (i + 1, j + 1)
    bb, c, d = a + 1, a + wv, a + wv + 1
    # along A-D: (A, B, D), (A, D, C); along B-C: (A, B, C), (D, C, B) (the mesh's order)
    first = torch.stack([a, bb, torch.where(diagonal, d, c)], 1)
    second = torch.where(diagonal[:, None], torch.stack([a, d, c], 1), torch.stack([d, c, bb], 1))
    triangles = torch.stack([first, second], 1).reshape(-1, 3)
    ok = valid.reshape(-1)
    triangles = triangles[ok[triangles].all(1)]
    pos_flat = grid_positions.permute(0, 2, 3, 1).reshape(-1, 2)
    p0, p1, p2 = (pos_flat[triangles[:, k]] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # facing away or edge-on: nothing drawn (the triangle keeps its number)
    facing = area * orientation.to(area.dtype)[triangles[:, 0] // (hv * wv)] > 0
    ids = torch.arange(triangles.shape[0], device=device)[facing]
    if ids.numel() == 0:
        return empty, empty, triangles
    ys = torch.stack([p0[ids, 1], p1[ids, 1], p2[ids, 1]], 1)
    r0 = torch.ceil(ys.amin(1) - _RADIUS_EPS).clamp_min(0)
    r1 = torch.floor(ys.amax(1) + _RADIUS_EPS).clamp_max(ho - 1)
    count = (r1 - r0 + 1).clamp_min(0).long()
    tri = torch.repeat_interleave(ids, count)
    first_row = (torch.cumsum(count, 0) - count).repeat_interleave(count)
    row = r0.repeat_interleave(count) + (torch.arange(tri.numel(), device=device) - first_row)
    c0, c1 = _triangle_spans(p0[tri], p1[tri], p2[tri], row)
    c0, c1 = c0.clamp_min(0), c1.clamp_max(wo - 1)
    width = (c1 - c0 + 1).clamp_min(0).long()
    span = torch.repeat_interleave(torch.arange(tri.numel(), device=device), width)
    col = c0[span] + (torch.arange(span.numel(), device=device)
                      - (torch.cumsum(width, 0) - width)[span]).to(c0.dtype)
    tri, row = tri[span], row[span]
    s_flat = ray_param.reshape(-1)
    corners = triangles[tri]
    _, depth = _triangle_weights(torch.stack([col, row], 1), p0[tri], p1[tri], p2[tri],
                                 *(s_flat[corners[:, k]] for k in range(3)))
    b_idx = corners[:, 0] // (hv * wv)
    cells = (b_idx * ho + row.long()) * wo + col.long()
    keys = (packed_key(depth) << 32) | (batch * hv * wv + tri)
    return cells, keys, triangles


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
               fill_iterations: int = _FILL_ITERATIONS, tangents: torch.Tensor | None = None,
               orientation: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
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
        orientation: ``(B,)`` +-1, the orientation of the flat quad's image in the grid (the
            sign of ``d(x, y)/d(u, v)`` at fixed displacement); wall triangles of the other
            orientation face away and are not drawn.  None: +1 (texture space).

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
    if orientation is None:
        orientation = torch.ones(batch, device=device)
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
    # A vertex whose model turns the flat quad's way round faces away, and the mesh culls
    # its triangles (seen from below through the quad's open border): no footprint.
    det_m = model[:, 0, 0] * model[:, 1, 1] - model[:, 0, 1] * model[:, 1, 0]
    facing = (det_m * orientation.to(det_m.dtype)[:, None, None] >= 0)[:, None]
    height = attributes[:, 2:3] if num_attr > 2 else ray_param
    # Where the relief folds away (its own silhouette), the mesh's triangles draw instead.
    folded = None if tangents is None else _folded_vertices(grid_positions, valid, height,
                                                            orientation)
    drawn = valid & facing if folded is None else valid & facing & ~folded
    extent = torch.where(drawn, (last - first + 1).clamp_min(0),
                         torch.zeros_like(first))  # cells per axis, 0 if invalid or away
    # A candidate is covered when the vertex's model maps it into the vertex's cell in
    # source coordinates, with a little overlap towards linked neighbours (so neighbouring
    # cells leave no crack) and none past a free side (the quad's border stays exact).
    src_low = torch.where(src_low > 0, src_low + _SOURCE_EPS, src_low)
    src_high = torch.where(src_high > 0, src_high + _SOURCE_EPS, src_high)
    model_xy = model[:, :2].to(grid_positions.dtype)  # (B, 2, 2, Hv, Wv): u, v by x, y
    dump = batch * ho * wo
    vertex_id = torch.arange(batch * hv * wv, device=device).reshape(batch, hv, wv)
    key = (packed_key(ray_param[:, 0]) << 32) | vertex_id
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
    # ... or within _EDGE_EPS cells of it (written out as the kernel does)
    tol_flat = per_vertex(_EDGE_EPS * (model_xy[:, :, 0].abs() + model_xy[:, :, 1].abs()))[vert]
    ok = torch.ones_like(dx, dtype=torch.bool)
    for a in range(2):
        step = m_flat[:, a, 0] * dx + m_flat[:, a, 1] * dy
        ok = ok & (step >= -lo_flat[:, a] - tol_flat[:, a]) & (step <= hi_flat[:, a]
                                                                + tol_flat[:, a])
    cell = (vert // (hv * wv)) * (ho * wo) + cy.long() * wo + cx.long()
    best.scatter_reduce_(0, torch.where(ok, cell, torch.full_like(cell, dump)),
                         key.reshape(-1)[vert], reduce="amin", include_self=True)
    stretched = {} if tangents is None else _stretched(grid_positions, valid, sources, tangents)
    wall_cell, wall_key, triangles = _wall_triangles(grid_positions, ray_param, valid, height,
                                                     size, links, stretched, orientation,
                                                     folded)
    best.scatter_reduce_(0, wall_cell, wall_key, reduce="amin", include_self=True)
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
    on_wall = winner >= num_vertices
    vert = torch.where(on_wall, torch.zeros_like(winner), winner)
    delta = p - pos_flat[vert]  # (n, 2)
    model_flat = model.permute(0, 3, 4, 1, 2).reshape(-1, num_attr, 2)
    step = (model_flat[vert] @ delta[:, :, None])[..., 0]
    # within the winner's source cell (footprint cells within _EDGE_EPS; filled cells not)
    step_uv = torch.minimum(torch.maximum(step[:, :2], -per_vertex(src_low)[vert]),
                            per_vertex(src_high)[vert])
    step = torch.cat([step_uv, step[:, 2:]], 1)
    out = attr_flat[vert] + step.to(attributes.dtype)
    if triangles.numel():
        # Wall pixels: the perspective-correct interpolation of the triangle's corners (the
        # stretched cell the mesh draws), clamped to the triangle where a pixel was filled.
        wall_ids = on_wall.nonzero()[:, 0]
        corners = triangles[winner[wall_ids] - num_vertices]
        s_flat = ray_param.reshape(-1)
        weights, _ = _triangle_weights(p[wall_ids], *(pos_flat[corners[:, k]] for k in range(3)),
                                       *(s_flat[corners[:, k]] for k in range(3)))
        weights = weights.to(attributes.dtype)
        out[wall_ids] = ((weights[:, 0:1] * attr_flat[corners[:, 0]]
                          + weights[:, 1:2] * attr_flat[corners[:, 1]])
                         + weights[:, 2:3] * attr_flat[corners[:, 2]])
    if num_attr > 2:
        # within the range of the valid vertices' values (per batch item)
        extra = attributes[:, 2:].permute(1, 0, 2, 3).reshape(num_attr - 2, batch, -1)
        keep = valid[:, 0].reshape(1, batch, -1)
        big = torch.finfo(extra.dtype).max
        lowest = torch.where(keep, extra, torch.full_like(extra, big)).amin(2)  # (A - 2, B)
        highest = torch.where(keep, extra, torch.full_like(extra, -big)).amax(2)
        # out of place: the clamp's backward reads the values it clamps (a gradient w.r.t.
        # the displacement or the camera flows through here)
        clamped = torch.minimum(torch.maximum(out[:, 2:], lowest.T[b_idx]), highest.T[b_idx])
        out = torch.cat([out[:, :2], clamped], 1)
    values[b_idx, :, rest // wo, rest % wo] = out
    mask.view(batch, -1)[b_idx, rest] = True
    return values, mask
