"""A vectorised, crack-free triangle rasteriser, and the warped texel grids drawn with it.

:func:`rasterize_triangles` is the one torch z-buffer rasteriser of the package: triangle
soups on a batch of sample grids, nearest wins.  It is written with whole-tensor operations
only (a scanline decomposition with ``repeat_interleave``), so the work is proportional to
the covered samples, never to the triangles' bounding boxes, and there is no Python loop
over triangles, pixels or the batch (only over chunks of triangles, which bound the memory).

:func:`rasterize_grid_mesh` is the engine of the ``"mesh"`` method: the texel grid,
displaced and warped, is a surface of two triangles per cell; rasterising it with a z-test
gives an exact, hole-free offset map (no cracks at walls, no holes at disocclusions), in
texture space or directly in view space.  Its torch engine is :func:`rasterize_triangles`
(plus the homogeneous rasterisation of triangles crossing the near plane);
:func:`reliefops.objects.object_from_mesh` draws meshes into an object's faces with it too.
"""

from __future__ import annotations

import torch

from reliefops import engines
from reliefops.engines import mesh_cpu

__all__ = ["rasterize_grid_mesh", "rasterize_triangles", "cell_diagonals"]

# Samples within this distance (in grid units) of an edge count as inside: a conservative
# rasteriser.  Shared edges are then covered twice and the z-test picks one, which is what
# makes the result crack-free even where floating point puts a sample exactly on an edge.
_EDGE_EPS = 1e-4
# Samples of the triangles' bounding boxes (an upper bound of their fragments) rasterised in
# one pass of rasterize_triangles: bounds its memory whatever the triangles' sizes.
_CHUNK_SAMPLES = 1 << 22


def packed_key(key: torch.Tensor) -> torch.Tensor:
    """Order-preserving int64 image of positive float keys (their float32 IEEE bit
    patterns): shifted left by 32 and or-ed with an index, one ``scatter_reduce`` finds the
    winner of a z-test and which fragment it was (the rasteriser's and the splat's)."""
    return key.to(torch.float32).clamp_min(1e-30).view(torch.int32).to(torch.int64)


def cell_diagonals(displacement: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Which diagonal splits each cell of a vertex grid into its two triangles.

    The rule depends only on the cell's four corner values, never on which corner is
    "first", so the reconstructed surface is a property of the relief and not of its
    parametrisation: reversing ``u`` or ``v``, or exchanging them, maps every cell's split to
    the same split in the world (a fixed diagonal would flip with the axis, and with it the
    walls at every sharp corner).

    With corners ``A = v[i, j]``, ``B = v[i, j+1]``, ``C = v[i+1, j]``, ``D = v[i+1, j+1]``:

    1. exactly one corner invalid: the diagonal that keeps the triangle of the other three
       (``A``–``D`` when ``B`` or ``C`` is the invalid one);
    2. otherwise the diagonal whose ends differ least, ``|d_A - d_D| < |d_B - d_C|`` (flat
       plateaus and floors stay flat, a block's corner is cut the same way whichever
       corner it is);
    3. on a tie, the higher diagonal, ``d_A + d_D > d_B + d_C`` (a saddle keeps its ridge);
       a tie of both means the cell is planar and both splits are the same surface.

    Evaluated in float64 (exact for float32 and float64 inputs), so every engine, compiled
    or torch, at either precision, makes the same choice.

    Args:
        displacement: ``(B, 1, Hv, Wv)`` vertex displacements.
        valid: ``(B, 1, Hv, Wv)`` bool vertex validity (the texture's mask).

    Returns:
        ``(B, Hv - 1, Wv - 1)`` bool, True where the cell is split along ``A``–``D``
        (triangles ``(A, B, D)`` and ``(A, D, C)``), False along ``B``–``C`` (triangles
        ``(A, B, C)`` and ``(D, C, B)``).

    Example:
        >>> d = torch.tensor([[[[1., 0.], [0., 0.]]]])  # a peak at A
        >>> cell_diagonals(d, torch.ones_like(d, dtype=torch.bool)).tolist()
        [[[False]]]
    """
    d = displacement.detach()[:, 0].to(torch.float64)
    ok = valid[:, 0]
    d_a, d_b, d_c, d_d = d[:, :-1, :-1], d[:, :-1, 1:], d[:, 1:, :-1], d[:, 1:, 1:]
    ok_a, ok_b, ok_c, ok_d = ok[:, :-1, :-1], ok[:, :-1, 1:], ok[:, 1:, :-1], ok[:, 1:, 1:]
    gap_ad, gap_bc = (d_a - d_d).abs(), (d_b - d_c).abs()
    by_height = (gap_ad < gap_bc) | ((gap_ad == gap_bc) & (d_a + d_d > d_b + d_c))
    invalid = 4 - (ok_a.int() + ok_b.int() + ok_c.int() + ok_d.int())
    keep_three = ~(ok_b & ok_c)  # B or C is the invalid corner
    return torch.where(invalid == 1, keep_three, by_height)


def rasterize_grid_mesh(
    positions: torch.Tensor,
    weight: torch.Tensor,
    valid: torch.Tensor,
    attributes: torch.Tensor,
    size: tuple[int, int],
    front_sign: torch.Tensor,
    engine: str = "auto",
    diagonal: torch.Tensor | None = None,
    homogeneous: torch.Tensor | None = None,
    near: float = 0.0,
    drop: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rasterise the two triangles of every cell of a warped vertex grid, nearest wins.

    Convention:
        - ``positions`` are in *grid space*: output sample ``(row r, col c)`` sits at
          ``(x, y) = (c, r)`` (sample centres at integer coordinates, as OpenCV pixels);
          channel 0 is x, channel 1 is y.
        - Cell ``(i, j)`` of the vertex grid is split into triangles
          ``(v[i,j], v[i,j+1], v[i+1,j])`` and ``(v[i+1,j+1], v[i+1,j], v[i,j+1])``, or,
          where ``diagonal`` is True, ``(v[i,j], v[i,j+1], v[i+1,j+1])`` and
          ``(v[i,j], v[i+1,j+1], v[i+1,j])``; all positively oriented when the grid is not
          warped (x right, y down).
        - ``weight`` is the perspective weight of each vertex (``1 / z`` in view space,
          ``1 / (1 + k3 d)`` in the pre-warp plane): it is affine over every triangle in grid
          space, so the z-test compares interpolated weights (larger = nearer) and
          attributes are interpolated perspective-correctly as
          ``sum(l_i w_i a_i) / sum(l_i w_i)`` with barycentrics ``l_i``.

    Triangles are dropped when any vertex is invalid, when their signed area has the wrong
    sign (``front_sign`` is the sign front-facing triangles have; the others face away from
    the viewer and are culled), when they are degenerate (area below 1e-12), or where
    ``drop`` marks them (torn surfaces: a triangle the caller judges not to exist).

    A view (``homogeneous`` given) can have vertices behind the camera, at or behind the
    near plane ``z <= near``, with no pixel: triangles with one or two of them are drawn
    where they are in front of the camera by homogeneous rasterisation (Olano & Greer
    1997): with ``M = [h0 h1 h2]`` the vertices' homogeneous pixels, pixel ``p = (x, y, 1)``
    is inside where ``l = M^-1 p`` is (all ``l_i >= 0``, ``sum(l) = 1/z > 0``), facing the
    viewer where ``det M`` has the sign ``front_sign`` (the 2D rule continued), and
    ``l / sum(l)`` are its perspective-correct barycentrics.  Only the pixels of the
    triangle's part in front of the near plane are visited.  Triangles entirely behind it
    are dropped; the others take the 2D path as without ``homogeneous``.

    Args:
        positions: ``(B, 2, Hv, Wv)`` vertex positions in grid space (x first).
        weight: ``(B, 1, Hv, Wv)`` perspective weights, positive for the vertices in front;
            with ``homogeneous``, nonzero for those behind the near plane too (``1/z``, or
            any nonzero value: the barycentrics of a triangle crossing the plane are
            handed to the interpolation divided by them).
        valid: ``(B, 1, Hv, Wv)`` bool, False for vertices that must not be drawn (with
            ``homogeneous``: the texture's validity, not the near plane's).
        attributes: ``(B, A, Hv, Wv)`` per-vertex attributes to interpolate.
        size: ``(Ho, Wo)`` of the output grid.
        front_sign: ``(B,)`` +1 or -1.
        engine: ``"auto"`` (the engine :func:`reliefops.engines.select` picks: the compiled
            CPU kernel for CPU tensors when numba is available and no gradient of the
            positions or weights is asked for, else the vectorised torch rasteriser),
            ``"torch"`` or ``"compiled"`` (``"numba"``, its older name).  Both find the same
            winners (up to exact ties); the interpolation is shared.
        diagonal: None (every cell split along ``v[i,j+1]``–``v[i+1,j]``) or ``(B, Hv-1,
            Wv-1)`` bool per cell (:func:`cell_diagonals` for a relief's vertex grid).
        homogeneous: None (every vertex in front, as a texture-space offset map's are) or
            ``(B, 3, Hv, Wv)`` homogeneous pixels ``K (R X + t)`` of the vertices (third
            component camera z; ``positions`` their projections where it is > ``near``).
        near: the near plane of ``homogeneous`` (camera z).
        drop: None or ``(B, Hv-1, Wv-1, 2)`` bool, True for triangle ``k`` of cell
            ``(i, j)`` (``k = 0`` the one with ``v[i, j]`` first in the vertex lists above,
            ``k = 1`` the other) that must not be drawn.

    Returns:
        ``(attributes, weight, mask)``: ``(B, A, Ho, Wo)`` interpolated attributes (0 where
        empty), ``(B, 1, Ho, Wo)`` interpolated weight of the winner (0 where empty), and the
        ``(B, 1, Ho, Wo)`` bool coverage mask.

    Example:
        >>> ys, xs = torch.meshgrid(torch.arange(3.), torch.arange(3.), indexing="ij")
        >>> pos = torch.stack([xs, ys])[None]
        >>> attr, w, mask = rasterize_grid_mesh(pos, torch.ones(1, 1, 3, 3),
        ...     torch.ones(1, 1, 3, 3, dtype=torch.bool), pos, (3, 3), torch.ones(1))
        >>> bool(mask.all()), torch.allclose(attr, pos)
        (True, True)
    """
    batch, _, hv, wv = positions.shape
    ho, wo = size
    num_attr = attributes.shape[1]
    device = positions.device
    out_attr = positions.new_zeros(batch, num_attr, ho, wo)
    out_weight = positions.new_zeros(batch, 1, ho, wo)
    out_mask = torch.zeros(batch, 1, ho, wo, dtype=torch.bool, device=device)
    if batch == 0 or hv < 2 or wv < 2 or ho == 0 or wo == 0:
        return out_attr, out_weight, out_mask

    if diagonal is None:
        diagonal = torch.zeros(batch, hv - 1, wv - 1, dtype=torch.bool, device=device)
    # Which engine finds the winners (reliefops.engines.select: the compiled kernel's
    # barycentrics carry no gradient to the positions).
    needs_grad = torch.is_grad_enabled() and any(
        x is not None and x.requires_grad for x in (positions, weight, homogeneous))
    if engines.select("grid_mesh", device=positions.device, needs_grad=needs_grad,
                      engine=engine).compiled:
        covered_idx, win_vert, win_bary = _visibility_numba(positions, weight, valid, front_sign,
                                                            size, diagonal, homogeneous, near,
                                                            drop)
    else:
        covered_idx, win_vert, win_bary = _visibility_torch(positions, weight, valid, front_sign,
                                                            size, diagonal, homogeneous, near,
                                                            drop)
    if covered_idx.numel() == 0:
        return out_attr, out_weight, out_mask
    # Perspective-correct interpolation, shared by both engines (differentiable in
    # `attributes`): sum(l_i w_i a_i) / sum(l_i w_i).
    win_lw = win_bary * weight.reshape(-1)[win_vert]
    attr_flat = attributes.permute(1, 0, 2, 3).reshape(num_attr, -1)  # (A, B*Hv*Wv)
    denom = win_lw.sum(1)
    values = (attr_flat[:, win_vert] * win_lw[None]).sum(-1) / denom
    b_idx = covered_idx // (ho * wo)
    pix_idx = covered_idx % (ho * wo)
    out_attr.view(batch, num_attr, -1)[b_idx, :, pix_idx] = values.t().to(out_attr.dtype)
    out_weight.view(batch, -1)[b_idx, pix_idx] = denom.to(out_weight.dtype)
    out_mask.view(batch, -1)[b_idx, pix_idx] = True
    return out_attr, out_weight, out_mask


def _triangle_vertices(v00: torch.Tensor, second: torch.Tensor, along_ad: torch.Tensor,
                       wv: int) -> torch.Tensor:
    """``(N, 3)`` vertex ids of triangle ``second`` (0 or 1) of the cells whose corner
    ``A = v[i, j]`` has id ``v00``, split along ``A``–``D`` where ``along_ad`` (see
    :func:`rasterize_grid_mesh` for the vertex order)."""
    v01, v10, v11 = v00 + 1, v00 + wv, v00 + wv + 1
    first = torch.where(second & ~along_ad, v11, v00)
    middle = torch.where(along_ad, torch.where(second, v11, v01),
                         torch.where(second, v10, v01))
    last = torch.where(along_ad, torch.where(second, v10, v11), torch.where(second, v01, v10))
    return torch.stack([first, middle, last], dim=1)


def _cell_vertices(hv: int, wv: int, diagonal: torch.Tensor) -> torch.Tensor:
    """``(B, T, 3)`` vertex ids (within one grid) of both triangles of every cell; triangle
    ``2 * cell + k``."""
    device = diagonal.device
    batch = diagonal.shape[0]
    rows = torch.arange(hv - 1, device=device)[:, None] * wv
    cols = torch.arange(wv - 1, device=device)[None, :]
    v00 = (rows + cols).reshape(1, -1, 1).expand(batch, -1, 2)
    second = torch.tensor([False, True], device=device).expand(batch, (hv - 1) * (wv - 1), 2)
    along_ad = diagonal.reshape(batch, -1, 1).expand(-1, -1, 2)
    ids = _triangle_vertices(v00.reshape(-1), second.reshape(-1), along_ad.reshape(-1), wv)
    return ids.reshape(batch, -1, 3)


def _visibility_numba(positions, weight, valid, front_sign, size, diagonal, homogeneous=None,
                      near=0.0, drop=None):
    batch, _, hv, wv = positions.shape
    pos = positions.detach().to(torch.float64).numpy()
    hom = None if homogeneous is None else homogeneous.detach().to(torch.float64).numpy()
    best_w, best_tri, best_bary = mesh_cpu.visibility(
        pos[:, 0], pos[:, 1], weight.detach()[:, 0].to(torch.float64).numpy(),
        valid[:, 0].numpy(), front_sign.detach().to(torch.float64).numpy(), size,
        diagonal.numpy(), hom, near, None if drop is None else drop.numpy())
    tri = torch.from_numpy(best_tri).reshape(-1)
    covered_idx = (tri >= 0).nonzero()[:, 0]
    tri = tri[covered_idx]
    ho, wo = size
    b_idx = covered_idx // (ho * wo)
    # Triangle 2 * cell + k of cell (i, j), its vertices as rasterize_grid_mesh lists them.
    cell, second = tri // 2, (tri % 2).bool()
    v00 = (cell // (wv - 1)) * wv + cell % (wv - 1) + b_idx * hv * wv
    along_ad = diagonal.reshape(-1)[b_idx * (hv - 1) * (wv - 1) + cell]
    win_vert = _triangle_vertices(v00, second, along_ad, wv)
    win_bary = torch.from_numpy(best_bary).reshape(-1, 3)[covered_idx].to(positions.dtype)
    return covered_idx, win_vert, win_bary


def _scan_polygons(px, py, ho, wo):
    """The samples of convex polygons ``(N, n)`` (vertices in order) on a ``ho x wo`` grid:
    rows per polygon, then samples per row, as ``(polygon, x, y)`` index tensors.

    Each row is intersected with every edge; edge endpoints are put in a canonical order (by
    y, then x) so the two triangles that share an edge compute bit-identical crossings: with
    the inclusive rounding below this leaves no cracks."""
    device, dtype = px.device, px.dtype
    y_lo = torch.ceil(py.amin(1) - _EDGE_EPS).clamp(-1.0, ho + 1.0).clamp(min=0).long()
    y_hi = torch.floor(py.amax(1) + _EDGE_EPS).clamp(-1.0, ho + 1.0).clamp(max=ho - 1).long()
    row_counts = (y_hi - y_lo + 1).clamp_min(0)

    # --- rows: one entry per (polygon, integer y) --------------------------------------
    row_tri = torch.repeat_interleave(torch.arange(px.shape[0], device=device), row_counts)
    row_start = torch.cumsum(row_counts, 0) - row_counts
    row_y = y_lo[row_tri] + (torch.arange(row_tri.numel(), device=device) - row_start[row_tri])
    y = row_y.to(dtype)
    x_min = torch.full_like(y, float("inf"))
    x_max = torch.full_like(y, float("-inf"))
    rpx, rpy = px[row_tri], py[row_tri]
    n = px.shape[1]
    for a in range(n):
        b = (a + 1) % n
        xa, ya, xb, yb = rpx[:, a], rpy[:, a], rpx[:, b], rpy[:, b]
        swap = (ya > yb) | ((ya == yb) & (xa > xb))
        xa, xb = torch.where(swap, xb, xa), torch.where(swap, xa, xb)
        ya, yb = torch.where(swap, yb, ya), torch.where(swap, ya, yb)
        span = yb - ya
        inside = (y >= ya - _EDGE_EPS) & (y <= yb + _EDGE_EPS)
        frac = ((y - ya) / torch.where(span > 0, span, torch.ones_like(span))).clamp(0, 1)
        x_cross = xa + frac * (xb - xa)
        # A horizontal edge on the row covers its whole extent.
        flat = span <= 0
        x_min = torch.where(inside, torch.minimum(x_min, torch.where(flat, xa, x_cross)), x_min)
        x_max = torch.where(inside, torch.maximum(x_max, torch.where(flat, xb, x_cross)), x_max)
    # clamped before the integer conversion: a vertex near the camera plane projects far
    x_lo = torch.ceil((x_min - _EDGE_EPS).clamp(min=-1.0)).clamp(min=0)
    x_hi = torch.floor((x_max + _EDGE_EPS).clamp(max=wo + 1.0)).clamp(max=wo - 1)
    span_counts = torch.where(torch.isfinite(x_min) & torch.isfinite(x_max),
                              x_hi - x_lo + 1, torch.zeros_like(x_lo)).clamp_min(0).long()

    # --- fragments: one entry per covered sample ----------------------------------------
    frag_row = torch.repeat_interleave(torch.arange(row_tri.numel(), device=device), span_counts)
    span_start = torch.cumsum(span_counts, 0) - span_counts
    frag_x = x_lo.long()[frag_row] + (
        torch.arange(frag_row.numel(), device=device) - span_start[frag_row]
    )
    return row_tri[frag_row], frag_x, row_y[frag_row]


def _clip_to_near(h, near):
    """``(N, 4)`` pixel x and y of the parts of triangles ``h`` ``(N, 3, 3)`` (homogeneous
    pixels, vertex first) in front of the plane ``z = near``, each with one or two vertices
    behind it (Sutherland-Hodgman: 3 or 4 vertices, the last repeated to make 4), as
    :func:`reliefops.engines.mesh_cpu._clip_to_near` computes them."""
    xs, ys, keep = [], [], []
    for e in range(3):
        p, q = h[:, e], h[:, (e + 1) % 3]
        p_front, q_front = p[:, 2] > near, q[:, 2] > near
        safe = torch.where(p_front, p[:, 2], torch.ones_like(p[:, 2]))
        xs.append(p[:, 0] / safe)
        ys.append(p[:, 1] / safe)
        keep.append(p_front)
        dz = q[:, 2] - p[:, 2]
        t = (near - p[:, 2]) / torch.where(dz != 0, dz, torch.ones_like(dz))
        xs.append((p[:, 0] + t * (q[:, 0] - p[:, 0])) / near)
        ys.append((p[:, 1] + t * (q[:, 1] - p[:, 1])) / near)
        keep.append(p_front != q_front)
    xs, ys, keep = torch.stack(xs, 1), torch.stack(ys, 1), torch.stack(keep, 1)
    # the kept candidates in order (a stable sort puts them first), the third repeated
    order = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices[:, :4]
    count = keep.sum(1, keepdim=True)
    order = torch.where((torch.arange(4, device=h.device) >= count), order[:, 2:3], order)
    return xs.gather(1, order), ys.gather(1, order)


def _homogeneous_weights(h, frag_x, frag_y, front):
    """Barycentrics times ``1/z`` of samples ``(frag_x, frag_y)`` in triangles ``h``
    ``(F, 3, 3)`` (homogeneous pixels, vertex first), clamped into the triangle, 0 outside
    it or behind the camera; and whether each triangle faces the viewer (``det M`` of the
    sign ``front``).  As :func:`reliefops.engines.mesh_cpu._homogeneous_weights`."""
    a, b, c = h[:, 0], h[:, 1], h[:, 2]
    rows = torch.stack([torch.linalg.cross(b, c, dim=-1), torch.linalg.cross(c, a, dim=-1),
                        torch.linalg.cross(a, b, dim=-1)], 1)  # adj(M): (F, 3, 3)
    det = (a * rows[:, 0]).sum(-1)
    p = torch.stack([frag_x, frag_y, torch.ones_like(frag_x)], -1)
    lam = (rows * p[:, None]).sum(-1)  # (F, 3) = det M * l
    total = lam.sum(1)
    lam = lam * torch.where(total < 0, -1.0, 1.0)[:, None]
    inside = (total * det > 0) & (lam.amin(1) >= -1e-7 * total.abs())
    lam = lam.clamp_min(0)
    norm = (total.abs() / det.abs()) / lam.sum(1).clamp_min(1e-300)
    lw = torch.where(inside[:, None], lam * norm[:, None], torch.zeros_like(lam))
    return lw


def _visibility_torch(positions, weight, valid, front_sign, size, diagonal, homogeneous=None,
                      near=0.0, drop=None):
    """The grid's triangles by :func:`rasterize_triangles`, those crossing the near plane
    (``homogeneous`` given) over their clipped polygons, homogeneously, in the same z-test
    (see :func:`rasterize_grid_mesh`)."""
    batch, _, hv, wv = positions.shape
    dtype = positions.dtype
    device = positions.device
    tri_vertices = _cell_vertices(hv, wv, diagonal)
    num_tri = tri_vertices.shape[1]
    flat_vertex = tri_vertices + (torch.arange(batch, device=device) * hv * wv)[:, None, None]
    flat_vertex = flat_vertex.reshape(-1, 3)  # (B*T, 3)
    pos_flat = positions.permute(0, 2, 3, 1).reshape(-1, 2)
    px = pos_flat[:, 0][flat_vertex]  # (N, 3)
    py = pos_flat[:, 1][flat_vertex]
    valid_flat = valid.reshape(-1)[flat_vertex].all(dim=1)
    if drop is not None:  # (B, Hv-1, Wv-1, 2): triangle 2 * cell + k, as flat_vertex's order
        valid_flat = valid_flat & ~drop.reshape(-1)
    tri_batch = torch.arange(batch, device=device).repeat_interleave(num_tri)
    sign = front_sign.to(dtype)[tri_batch]
    # front_sign 0 (a viewer who sees no front face) draws nothing, where the shared
    # rasteriser reads orientation 0 as both sides.
    keep = valid_flat & (sign != 0)
    extra = None
    if homogeneous is not None:
        hom_flat = homogeneous.permute(0, 2, 3, 1).reshape(-1, 3).to(dtype)
        behind = (hom_flat[:, 2] <= near)[flat_vertex].sum(1)
        keep &= behind == 0
        crossing = valid_flat & (behind > 0) & (behind < 3) & (sign != 0)
        crossing_ids = crossing.nonzero()[:, 0]
        if crossing_ids.numel() > 0:
            h = hom_flat[flat_vertex[crossing_ids]]  # (Nc, 3 vertices, 3)
            # facing the viewer: det M of the sign of front faces (tested per triangle
            # first, so the pixels of back faces are never visited)
            a, b, c = h[:, 0], h[:, 1], h[:, 2]
            det_m = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)
            scale = a.norm(dim=-1) * b.norm(dim=-1) * c.norm(dim=-1)
            faces = det_m * sign[crossing_ids] > 1e-12 * scale
            crossing_ids, h = crossing_ids[faces], h[faces]
            cx, cy = _clip_to_near(h, near)
            c_tri, c_x, c_y = _scan_polygons(cx, cy, *size)
            lw = _homogeneous_weights(h[c_tri], c_x.to(dtype), c_y.to(dtype),
                                      sign[crossing_ids][c_tri])
            hit = lw.sum(1) > 0
            c_tri, c_x, c_y, lw = c_tri[hit], c_x[hit], c_y[hit], lw[hit]
            c_vert = flat_vertex[crossing_ids[c_tri]]
            # handed to the interpolation as l_i / w_i: it multiplies them by the weights
            # again
            c_bary = lw / weight.reshape(-1)[c_vert]
            extra = (crossing_ids[c_tri], c_x, c_y, c_bary, lw.sum(1))
    # The nearer fragment has the larger interpolated weight (affine in grid space).
    covered_idx, tri, bary = rasterize_triangles(
        px, py, weight.reshape(-1)[flat_vertex], size, image=tri_batch, images=batch,
        orientation=sign, keep=keep, extra=extra)
    return covered_idx, flat_vertex[tri], bary


def _affine_barycentrics(tx: torch.Tensor, ty: torch.Tensor, x: torch.Tensor,
                         y: torch.Tensor) -> torch.Tensor:
    """``(F, 3)`` barycentrics of samples ``(x, y)`` ``(F,)`` in triangles ``(tx, ty)``
    ``(F, 3)`` by the triangle's affine inverse, clamped into the triangle (a conservative
    sample just outside an edge takes the edge's values) and summing to 1."""
    dtype = tx.dtype
    e1x, e1y = tx[:, 1] - tx[:, 0], ty[:, 1] - ty[:, 0]
    e2x, e2y = tx[:, 2] - tx[:, 0], ty[:, 2] - ty[:, 0]
    det = e1x * e2y - e2x * e1y
    dx, dy = x.to(dtype) - tx[:, 0], y.to(dtype) - ty[:, 0]
    l1 = ((dx * e2y - e2x * dy) / det).clamp(0, 1)
    l2 = ((e1x * dy - dx * e1y) / det).clamp(0, 1)
    l0 = (1 - l1 - l2).clamp_min(0)
    bary = torch.stack([l0, l1, l2], dim=1)
    return bary / bary.sum(1, keepdim=True)


def rasterize_triangles(
    px: torch.Tensor,
    py: torch.Tensor,
    nearness: torch.Tensor,
    size: tuple[int, int],
    image: torch.Tensor | None = None,
    images: int = 1,
    orientation: int | torch.Tensor = 0,
    keep: torch.Tensor | None = None,
    extra: tuple[torch.Tensor, ...] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rasterise a triangle soup on a batch of sample grids, nearest wins (a z-buffer).

    Convention:
        - Grid space as :func:`rasterize_grid_mesh`'s: sample ``(row r, col c)`` sits at
          ``(x, y) = (c, r)`` (sample centres at integer coordinates).
        - Conservative: a sample within 1e-4 of an edge counts as inside, with its
          barycentrics clamped onto the edge.  A sample on an edge two triangles share is
          covered by both and the z-test picks one, so closed meshes leave no cracks even
          where floating point puts a sample exactly on the edge.
        - ``nearness`` is given per vertex and must be affine over each triangle in grid
          space (``1 / z`` of a perspective view; an orthographic depth, negated and offset
          to be positive); it is interpolated at every fragment, and the fragment with the
          largest value wins.  Values are compared at float32 precision (values at or below
          1e-30 all tie) and ties go to the later fragment: triangle order, then row, then
          column, then ``extra``'s order.
        - Triangles are dropped when ``keep`` is False, when a vertex is not finite, when
          they cover no sample, and by ``orientation``: with the signed area
          ``A = (x1 - x0)(y2 - y0) - (x2 - x0)(y1 - y0)``, +1 keeps ``A > 1e-12``, -1 keeps
          ``A < -1e-12`` and 0 keeps both (``|A| > 1e-12``: only degenerate triangles go).

    Args:
        px, py: ``(N, 3)`` vertex x and y of the triangles in grid space.
        nearness: ``(N, 3)`` per-vertex nearness (larger = nearer, positive).
        size: ``(H, W)`` of every image's grid.
        image: None (every triangle on image 0) or ``(N,)`` int64 image of each triangle,
            in ``[0, images)``.
        images: the number of images ``B``.
        orientation: +1, -1 or 0 (see above), or ``(N,)`` per triangle.
        keep: None or ``(N,)`` bool, False for the triangles not to draw.
        extra: None or fragments rasterised otherwise that join the z-test after the
            triangles' own (:func:`rasterize_grid_mesh`'s triangles crossing the near plane):
            ``(triangle (F,) int64, x (F,) int64, y (F,) int64, barycentrics (F, 3),
            nearness (F,))``.

    Returns:
        ``(sample, triangle, barycentrics)``: ``(P,)`` int64 flat index ``(b * H + r) * W + c``
        of every covered sample in ascending order, ``(P,)`` int64 the triangle that wins
        it, and ``(P, 3)`` the winner's barycentrics there (for its vertices in order,
        summing to 1; ``extra``'s as given).

    Example:
        >>> px = torch.tensor([[0., 3., 0.], [0., 3., 0.]])
        >>> py = torch.tensor([[0., 0., 3.], [0., 0., 3.]])
        >>> near = torch.tensor([[1., 1., 1.], [2., 2., 2.]])  # triangle 1 is nearer
        >>> sample, tri, bary = rasterize_triangles(px, py, near, (2, 2))
        >>> sample.tolist(), tri.tolist()  # all four samples have x + y <= 3: inside
        ([0, 1, 2, 3], [1, 1, 1, 1])
        >>> [round(b, 4) for b in bary[3].tolist()]  # sample (x, y) = (1, 1)
        [0.3333, 0.3333, 0.3333]
    """
    ho, wo = size
    device, dtype = px.device, px.dtype
    if image is None:
        image = torch.zeros(px.shape[0], dtype=torch.int64, device=device)
    orientation = torch.as_tensor(orientation, dtype=dtype, device=device)
    signed_area = (px[:, 1] - px[:, 0]) * (py[:, 2] - py[:, 0]) - (
        px[:, 2] - px[:, 0]
    ) * (py[:, 1] - py[:, 0])
    ok = torch.where(orientation == 0, signed_area.abs(), signed_area * orientation) > 1e-12
    if keep is not None:
        ok &= keep
    ok &= torch.isfinite(px).all(1) & torch.isfinite(py).all(1)
    # Rows (integer y) each triangle spans, clipped to the grid.
    y_lo = torch.ceil(py.amin(1) - _EDGE_EPS).clamp(min=0)
    y_hi = torch.floor(py.amax(1) + _EDGE_EPS).clamp(max=ho - 1)
    x_lo = torch.ceil(px.amin(1) - _EDGE_EPS)
    x_hi = torch.floor(px.amax(1) + _EDGE_EPS)
    ok &= (y_hi >= y_lo) & (x_hi >= 0) & (x_lo <= wo - 1)
    tri_ids = ok.nonzero()[:, 0]

    # The z-test in one scatter per chunk: pack (key, fragment number) into an int64, so
    # the amax is the nearest fragment, ties to the later one; the numbers run on across
    # chunks, so the winners do not depend on where the chunks end.  Only the fragments'
    # triangles and barycentrics outlive their chunk (the scan's temporaries do not).
    best = torch.full((images * ho * wo,), -1, dtype=torch.int64, device=device)
    frag_tris, frag_barys = [], []

    def z_test(tri, x, y, bary, key):
        pixel = (image[tri] * ho + y) * wo + x
        first = sum(t.numel() for t in frag_tris)
        packed = (packed_key(key) << 32) | (first + torch.arange(key.numel(), device=device))
        best.scatter_reduce_(0, pixel, packed, reduce="amax", include_self=True)
        frag_tris.append(tri)
        frag_barys.append(bary)

    # Chunks of whole triangles whose bounding boxes hold about _CHUNK_SAMPLES samples.
    box = (y_hi - y_lo + 1)[tri_ids] * (x_hi.clamp(max=wo - 1) - x_lo.clamp(min=0) + 1)[tri_ids]
    ends = torch.cumsum(box.to(torch.float64), 0)
    start = 0
    while start < tri_ids.numel():
        done = 0.0 if start == 0 else float(ends[start - 1])
        stop = max(start + 1, int(torch.searchsorted(ends, done + _CHUNK_SAMPLES, right=True)))
        ids = tri_ids[start:stop]
        start = stop
        frag_tri, frag_x, frag_y = _scan_polygons(px[ids], py[ids], ho, wo)
        tri = ids[frag_tri]
        bary = _affine_barycentrics(px[tri], py[tri], frag_x, frag_y)
        z_test(tri, frag_x, frag_y, bary, (bary * nearness[tri]).sum(1))
    if extra is not None and extra[0].numel() > 0:
        z_test(*extra)
    if not frag_tris:
        return (torch.zeros(0, dtype=torch.int64, device=device),
                torch.zeros(0, dtype=torch.int64, device=device),
                torch.zeros(0, 3, dtype=dtype, device=device))
    covered = (best >= 0).nonzero()[:, 0]
    winner = best[covered] & 0xFFFFFFFF
    tri = frag_tris[0] if len(frag_tris) == 1 else torch.cat(frag_tris)
    bary = frag_barys[0] if len(frag_barys) == 1 else torch.cat(frag_barys)
    return covered, tri[winner], bary[winner]
