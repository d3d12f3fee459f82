"""Oliveira's serial two-pass pre-warp (``method="two_pass"``), vectorised.

Oliveira, Bishop and McAllister (SIGGRAPH 2000, section 3) factor the pre-warp of a relief
texture into two 1-D warps.  The *horizontal pass* moves every texel of a row to its final
column ``x_i`` (its final row ``y_i`` travels with it as an attribute) and fills the output
cells between consecutive texels of the row by linear interpolation; the *vertical pass* does
the same along the columns of that intermediate image, moving every entry to its carried
``y_i``.  Where writes overlap, McMillan's occlusion-compatible order decides: each line is
traversed from its ends *toward the epipole* and the last write wins, because of two samples
that land on one spot the one whose source is nearer the epipole is nearer the viewer.

Here each pass is one set of whole-tensor operations over every line and every segment of the
batch: a segment (two consecutive samples of a line) covers the integer cells between its end
points (``repeat_interleave`` spans, as in :mod:`reliefops.ops.raster`), and the traversal
order becomes a priority, the closeness of the segment's source interval to the epipole,
packed with the fragment id into one int64 key so a single ``scatter_reduce(amax)`` resolves
every overlap.  There is no Python loop over the batch, lines or cells.

Known failure (faithful to the paper): the horizontal pass resolves visibility within a row
before the vertical pass has moved the samples apart.  Two samples of one row that land on
one column but belong to different final rows (a tall protrusion seen obliquely: its top is
pushed across the base samples of its own row, which the vertical pass would have moved
elsewhere) are merged into one: the one nearer the epipole survives and the other is lost, so
the result shows gaps and smears next to tall features.  ``docs/methods.md`` measures it.
"""

from __future__ import annotations

import torch

__all__ = ["two_pass_warp"]

# A sample within this distance (cells) of an integer position covers it: consecutive
# segments then share their end cells exactly, so float noise never drops a cell.
_EDGE_EPS = 1e-4


def _closeness_key(distance: torch.Tensor) -> torch.Tensor:
    """Order-preserving int64 image of ``1 / (1 + distance)`` (larger = nearer the epipole):
    the IEEE bit pattern of a positive float32 orders like the float."""
    close = (1.0 / (1.0 + distance.to(torch.float32))).clamp_min(1e-30)
    return close.view(torch.int32).to(torch.int64)


def _warp_lines(coord: torch.Tensor, source: torch.Tensor, valid: torch.Tensor,
                attributes: torch.Tensor, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One 1-D pass: warp every line of samples to its integer cells, nearest-epipole last.

    Convention:
        Lines are the ``L`` axis, samples along a line the ``N`` axis (in source order);
        output cell ``k`` of a line is at coordinate ``k`` (cell centres at integers).

    Args:
        coord: ``(B, L, N)`` warped position of each sample along its line.
        source: ``(B, L, N)`` source position along the line *relative to the epipole*
            (monotonic in ``N``): the traversal order.
        valid: ``(B, L, N)`` bool; a segment is drawn only when both its ends are valid.
        attributes: ``(B, A, L, N)`` linearly interpolated along each segment.
        length: number of output cells per line.

    Returns:
        ``(values, mask)``: ``(B, A, L, length)`` (0 where empty) and ``(B, L, length)`` bool.
    """
    batch, lines, samples = coord.shape
    num_attr = attributes.shape[1]
    device = coord.device
    values = attributes.new_zeros(batch, num_attr, lines, length)
    mask = torch.zeros(batch, lines, length, dtype=torch.bool, device=device)
    if batch == 0 or lines == 0 or samples < 2 or length == 0:
        return values, mask
    xa, xb = coord[..., :-1].reshape(-1), coord[..., 1:].reshape(-1)
    keep = (valid[..., :-1] & valid[..., 1:]).reshape(-1)
    keep &= torch.isfinite(xa) & torch.isfinite(xb)
    lo = torch.ceil(torch.minimum(xa, xb) - _EDGE_EPS).clamp(min=0)
    hi = torch.floor(torch.maximum(xa, xb) + _EDGE_EPS).clamp(max=length - 1)
    keep &= hi >= lo
    seg = keep.nonzero()[:, 0]
    if seg.numel() == 0:
        return values, mask
    xa, xb, lo = xa[seg], xb[seg], lo[seg].long()
    counts = hi[seg].long() - lo + 1
    # Traversal toward the epipole = priority by the distance of the segment's source
    # interval to the epipole (0 for the segment that contains it).
    sa, sb = source[..., :-1].reshape(-1)[seg], source[..., 1:].reshape(-1)[seg]
    distance = torch.clamp(torch.maximum(torch.minimum(sa, sb), -torch.maximum(sa, sb)), min=0)
    frag_seg = torch.repeat_interleave(torch.arange(seg.numel(), device=device), counts)
    start = torch.cumsum(counts, 0) - counts
    cell = lo[frag_seg] + (torch.arange(frag_seg.numel(), device=device) - start[frag_seg])
    line = seg[frag_seg] // (samples - 1)  # flat (b, l) index of the segment's line
    target = line * length + cell
    key = (_closeness_key(distance)[frag_seg] << 32) | torch.arange(frag_seg.numel(),
                                                                   device=device)
    best = torch.full((batch * lines * length,), -1, dtype=torch.int64, device=device)
    best.scatter_reduce_(0, target, key, reduce="amax", include_self=True)
    covered = (best >= 0).nonzero()[:, 0]
    winner = best[covered] & 0xFFFFFFFF
    wseg = seg[frag_seg[winner]]
    span = xb[frag_seg[winner]] - xa[frag_seg[winner]]
    t = (cell[winner].to(coord.dtype) - xa[frag_seg[winner]]) / torch.where(
        span != 0, span, torch.ones_like(span))
    t = torch.where(span != 0, t, torch.zeros_like(t)).clamp(0, 1).to(attributes.dtype)
    # Linear interpolation between the segment's two samples (the paper's reconstruction).
    seg_line, seg_pos = wseg // (samples - 1), wseg % (samples - 1)
    b_idx, l_idx = seg_line // lines, seg_line % lines
    attr_a = attributes[b_idx, :, l_idx, seg_pos]  # (n, A)
    attr_b = attributes[b_idx, :, l_idx, seg_pos + 1]
    out = attr_a + t[:, None] * (attr_b - attr_a)
    b_out, rest = covered // (lines * length), covered % (lines * length)
    values[b_out, :, rest // length, rest % length] = out
    mask.view(-1)[covered] = True
    return values, mask


def two_pass_warp(grid_positions: torch.Tensor, ray_param: torch.Tensor, valid: torch.Tensor,
                  attributes: torch.Tensor, size: tuple[int, int], epipole: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Oliveira's serial two-pass pre-warp of a texel vertex grid into an offset-map grid.

    Pass 1 (rows): vertex ``(i, j)`` moves along row ``i`` to column ``x_ij``; cells between
    consecutive valid vertices of a row get ``a_j + t (a_{j+1} - a_j)``,
    ``t = (x - x_j) / (x_{j+1} - x_j)``, for the attributes and the final ``y``.  Pass 2
    (columns): every entry of the intermediate ``(Hv, Wo)`` image moves along its column to
    its interpolated ``y``, interpolated the same way.  In both passes overlapping writes keep
    the segment whose source is nearest the epipole (McMillan's order: traverse toward the
    epipole, last write wins); the vertices' depth (``ray_param``) only sets that source
    position, ``source - e = ray_param * (position - e)``, never a z-test.

    Convention:
        Grid space: output cell ``(row y, col x)`` is the point ``(x, y)``, cell centres at
        integers, ``x`` first in ``grid_positions`` and ``epipole``.  Vertices are in source
        order (row ``i``, column ``j`` of the texel vertex grid,
        :func:`reliefops.ops.prewarp.texel_vertex_grid`).

    Failure mode: the row pass resolves visibility before the column pass has moved samples
    apart, so near tall protrusions seen obliquely samples are lost (see the module docstring
    and ``docs/methods.md``).  Empty (invalid) vertices are never drawn nor stretched into: a
    segment needs both ends valid.  The epipole may be inside or outside the texture (or at
    infinity in one direction, as long as it is finite).

    Args:
        grid_positions: ``(B, 2, Hv, Wv)`` pre-warped vertex positions in grid space.
        ray_param: ``(B, 1, Hv, Wv)`` ``1 + k3 d = (h - d) / h > 0`` of each vertex.
        valid: ``(B, 1, Hv, Wv)`` bool.
        attributes: ``(B, A, Hv, Wv)`` carried attributes (source ``u``, ``v``, displacement).
        size: ``(Ho, Wo)`` of the output grid.
        epipole: ``(B, 2)`` the epipole in grid space.

    Returns:
        ``(values, mask)``: ``(B, A, Ho, Wo)`` interpolated attributes (0 where empty) and the
        ``(B, 1, Ho, Wo)`` bool coverage.

    Example:
        >>> ys, xs = torch.meshgrid(torch.arange(4.), torch.arange(4.), indexing="ij")
        >>> pos = torch.stack([xs, ys])[None]  # a flat texture: nothing moves
        >>> vals, mask = two_pass_warp(pos, torch.ones(1, 1, 4, 4),
        ...     torch.ones(1, 1, 4, 4, dtype=torch.bool), pos, (4, 4), torch.tensor([[9., 1]]))
        >>> bool(mask.all()), torch.equal(vals, pos)
        (True, True)
    """
    batch, _, hv, wv = grid_positions.shape
    ho, wo = size
    num_attr = attributes.shape[1]
    valid = valid[:, 0]
    ex = epipole[:, 0, None, None].to(grid_positions.dtype)
    ey = epipole[:, 1, None, None].to(grid_positions.dtype)
    x, y = grid_positions[:, 0], grid_positions[:, 1]
    s = ray_param[:, 0].to(grid_positions.dtype)
    # The pre-warp is a scaling about the epipole by 1 / s: the source, relative to the
    # epipole, is s times the pre-warped position relative to it (exact, no shift needed).
    source_x, source_y = s * (x - ex), s * (y - ey)
    # Pass 1 along the rows; the final y and the source row travel as attributes.
    carried = torch.cat([attributes, y[:, None].to(attributes.dtype),
                         source_y[:, None].to(attributes.dtype)], dim=1)
    rows, rows_mask = _warp_lines(x, source_x, valid, carried, wo)  # (B, A+2, Hv, Wo)
    # Pass 2 along the columns of the intermediate image.
    cols_attr = rows[:, :num_attr].transpose(2, 3)  # (B, A, Wo, Hv)
    cols_y = rows[:, num_attr].transpose(1, 2).to(grid_positions.dtype)
    cols_source = rows[:, num_attr + 1].transpose(1, 2).to(grid_positions.dtype)
    cols, cols_mask = _warp_lines(cols_y, cols_source, rows_mask.transpose(1, 2), cols_attr, ho)
    values = cols.transpose(2, 3).contiguous()  # (B, A, Ho, Wo)
    mask = cols_mask.transpose(1, 2).contiguous()[:, None]
    return values, mask
