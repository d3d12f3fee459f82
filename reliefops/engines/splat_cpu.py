"""Compiled CPU kernel of the view-space point splat (numba): ``render(method="splat")``.

The splat of :func:`reliefops.ops._splat.splat_warp`, step for step, drawn straight into the
view: the warped texel vertex grid is projected to pixels; neighbours are linked where they
lie on one surface; every vertex covers the pixels that its first-order model maps into its
source cell, with a z-test on camera depth; the cells beside unlinked (or stretched) neighbours are
drawn as the mesh's triangles; one
ring of holes is filled from the farther neighbour within the closing of the coverage; each
covered pixel holds its winner's model evaluated at its centre.  The torch function is the
reference (any device; the same winners, so float64 agrees to rounding); this kernel does the
same work in a few passes over the padded vertex grid instead of about a hundred whole-array
torch operations (a 256x256 view: about 1.2 ms against 44 ms; ``docs/design-decisions.md``
§6c says what each pass does to vectorise).  The models, footprints and z-test go block of
vertex rows by block through small buffers, and a winning vertex writes its attributes as it
wins, so no model of the whole grid is ever stored.

Every pass runs over a range of rows: a batch goes one view per thread, each view through
all its rows (:func:`_render_splat`); one view is split between threads phase by phase, each
thread a range of rows of each (:func:`render_splat`), with the single-threaded result bit
for bit.  The output pass also fetches the colour, given one.

Scratch memory (the vertex grid's projection and links, the block buffers, the z-buffer, the
fill's byte images) is kept between calls (:class:`reliefops.engines._scratch.ScratchPool`):
fresh pages would be paid in first-touch page faults on every call.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from reliefops.engines import mesh_cpu
from reliefops.engines._numba import AVAILABLE
from reliefops.engines._numba import njit as _njit
from reliefops.engines._numba import njit_inline as _njit_inline
from reliefops.engines._scratch import ScratchPool
from reliefops.engines._threads import run_phases
from reliefops.engines.mesh_cpu import (
    _fetch_texel,
    chunk,
    fused_color,
    prefetch_rows_ahead,
    run_views,
)

__all__ = ["AVAILABLE", "render_splat"]

# The reference's constants, written out: numba's cache keys compiled code on this file
# only, so a constant imported from _splat would stay frozen at its cached value when that
# file changes (tests/test_engines.py checks that they agree).
_RADIUS_EPS = 1e-3
_SOURCE_EPS = 0.05
_EDGE_EPS = 1e-4
_SMOOTH_RATIO = 2.0
_MIN_DET = 1e-8
_LINE_MIN_GAP = 2.0
_WALL_RATIO = 3.0
_STRETCH_RATIO = 1.5
_FOLD_EPS = 1e-9
FILL_ITERATIONS = 1  # the hole filling below is written for one ring (a 3x3 closing)
_BLOCK = 16  # vertex rows whose models and footprints are made before their z-test


@_njit_inline
def _project_vertex(cb, bx, by, bz, u, d, near, in_front):
    """Pixel ``x, y``, camera ``z`` of the vertex ``(u, v, d)`` (row terms ``b*`` hold
    ``v``) and whether it is usable: in front of the near plane, camera on the right side."""
    hx = bx + u * cb[1, 0] + d * cb[3, 0]
    hy = by + u * cb[1, 1] + d * cb[3, 1]
    hz = bz + u * cb[1, 2] + d * cb[3, 2]
    good = (hz > near) & in_front
    inv_z = 1.0 / hz if good else 0.0
    return hx * inv_z, hy * inv_z, hz, good


@_njit
def _tangent_rows(cb, px, py, pz, ok, tu, tv, terms, row_turn, r0, r1):
    """The tangents along source ``u`` (``cb[1]``) and ``v`` (``cb[2]``) of the padded
    vertices of rows ``r0 <= r < r1``, for the links (:func:`_link_rows`): pixels per unit
    of the source coordinate at fixed displacement (max norm) at a vertex projected to ``(x,
    y)`` at depth ``z``, ``(c_xy - (x, y) c_z) / z`` with ``c`` the homogeneous pixel's rate
    along that coordinate (as ``render._splat_torch``; 0 where the vertex is unusable); and
    each row's share of the flat quad's orientation in ``row_turn[r]``: the sum, in column
    order, of ``d(x, y)/d(u, v)`` at fixed displacement over its usable vertices
    (:func:`_orientation` adds the rows up).  The terms go through the row buffer ``terms``
    and are summed in a loop of their own: a running sum inside the loop kept it from
    vectorising (its divisions then took about 15 % of the kernel)."""
    wp = px.shape[1]
    cu, cv = cb[1], cb[2]
    for r in range(r0, r1):
        xr, yr, zr, okr, ur, vr = px[r], py[r], pz[r], ok[r], tu[r], tv[r]
        for j in range(wp):
            good = okr[j]
            x, y = xr[j], yr[j]
            z = zr[j] if good else 1.0
            ux, uy = (cu[0] - x * cu[2]) / z, (cu[1] - y * cu[2]) / z
            vx, vy = (cv[0] - x * cv[2]) / z, (cv[1] - y * cv[2]) / z
            ur[j] = max(abs(ux), abs(uy)) if good else 0.0
            vr[j] = max(abs(vx), abs(vy)) if good else 0.0
            terms[j] = ux * vy - uy * vx if good else 0.0
        total = 0.0
        for j in range(wp):
            total += terms[j]
        row_turn[r] = total


@_njit
def _orientation(row_turn):
    """The orientation of the flat quad's image (+-1, as ``render._splat_torch``): the sign
    of the rows' shares (:func:`_tangent_rows`) added in row order (the same sum however
    the rows were split), whose wall triangles face the viewer."""
    turn = 0.0
    for r in range(row_turn.shape[0]):
        turn += row_turn[r]
    return -1.0 if turn < 0 else 1.0


@_njit
def _value_range(pd, ok, r0, r1):
    """The lowest and highest displacement of the usable vertices of padded rows ``r0 <= r
    < r1`` (``(inf, -inf)`` if none; :func:`_range_of` combines the parts')."""
    lo, hi = np.inf, -np.inf
    wp = pd.shape[1]
    for i in range(r0, r1):
        dr, okr = pd[i], ok[i]
        for j in range(wp):
            if okr[j]:
                lo = min(lo, dr[j])
                hi = max(hi, dr[j])
    return lo, hi


@_njit
def _range_of(ranges):
    """The usable vertices' displacement range from the parts' ``ranges`` ``(P, 2)`` (the
    parts' :func:`_value_range`), ``(0, 0)`` if none: a pixel's first-order displacement
    is kept within it (as ``_splat.splat_warp``)."""
    lo, hi = np.inf, -np.inf
    for k in range(ranges.shape[0]):
        lo = min(lo, ranges[k, 0])
        hi = max(hi, ranges[k, 1])
    if lo > hi:
        return 0.0, 0.0
    return lo, hi


@_njit
def _project(disp_b, mask_b, cb, near, in_front, us, vs, px, py, pz, pd, ok, i0, i1):
    """Pixel position, camera depth, displacement and usability of the grid vertices of rows
    ``i0 <= i < i1``.

    The vertex arrays are padded by one unusable vertex all round (vertex ``(i, j)`` of the
    grid at ``[i + 1, j + 1]``; the ring is written once, by the scratch), so that every
    neighbour access in the passes below is a fixed non-negative offset in a row: loops of
    that form are the ones the compiler vectorises.  ``ok`` is False behind the near plane,
    for masked-out texels and for a camera on the wrong side of the base plane
    (``in_front`` False); positions there are 0 (finite)."""
    wv = len(us)
    height, width = disp_b.shape
    has_mask = mask_b.shape[0] > 0
    for i in range(i0, i1):
        ti = min(max(i - 1, 0), height - 1)
        v = vs[i]
        bx = cb[0, 0] + v * cb[2, 0]
        by = cb[0, 1] + v * cb[2, 1]
        bz = cb[0, 2] + v * cb[2, 2]
        drow = disp_b[ti]
        rx, ry, rz, rd, rok = px[i + 1], py[i + 1], pz[i + 1], pd[i + 1], ok[i + 1]
        for t in range(width):  # texel t is vertex t + 1, at t + 2 in the padded row
            d = np.float64(drow[t])
            rx[t + 2], ry[t + 2], rz[t + 2], rok[t + 2] = _project_vertex(
                cb, bx, by, bz, us[t + 1], d, near, in_front)
            rd[t + 2] = d
        for j, t in ((0, 0), (wv - 1, width - 1)):  # the quad's border ring
            d = np.float64(drow[t])
            rx[j + 1], ry[j + 1], rz[j + 1], rok[j + 1] = _project_vertex(
                cb, bx, by, bz, us[j], d, near, in_front)
            rd[j + 1] = d
        if has_mask:
            mrow = mask_b[ti]
            for t in range(width):
                rok[t + 2] = rok[t + 2] & mrow[t]
            rok[1] = rok[1] & mrow[0]
            rok[wv] = rok[wv] & mrow[width - 1]


@_njit_inline
def _difference(fx, fy, fa, bx, by, ba, ok_f, ok_b):
    """One difference of position ``(x, y)`` and an attribute ``a`` along a grid direction,
    from the forward (``f``) and backward (``b``) one-sided differences: their mean on a
    smooth surface (lengths within ``_SMOOTH_RATIO``), else the shorter one, else the only
    one (as ``_splat._neighbour_differences``; lengths are the max norm).  Returns it and
    whether it exists (a valid neighbour on either side)."""
    len_f, len_b = max(abs(fx), abs(fy)), max(abs(bx), abs(by))
    smooth = ok_f & ok_b & (max(len_f, len_b) <= _SMOOTH_RATIO * min(len_f, len_b))
    use_f = ok_f & ((not ok_b) | (len_f <= len_b))
    dx = 0.5 * (fx + bx) if smooth else (fx if use_f else bx)
    dy = 0.5 * (fy + by) if smooth else (fy if use_f else by)
    da = 0.5 * (fa + ba) if smooth else (fa if use_f else ba)
    return dx, dy, da, ok_f | ok_b


@_njit_inline
def _half_way(delta, near, lo, hi):
    """The footprint's reach ``(lo, hi)`` on one axis grown to half a neighbour's offset
    ``delta`` on that axis, if that neighbour is on the same surface (``near``)."""
    half = 0.5 * delta if near else 0.0
    return max(lo, -half), max(hi, half)


@_njit_inline
def _jacobian(x, y, d, me, xr, yr, dr, okr, xl, yl, dl, okl, xd, yd, dd, okd, xu, yu, du,
              oku, fu, bu, fv, bv):
    """A vertex's differences along the row (source ``u``; right ``r``, left ``l``) and the
    column (source ``v``; down ``d``, up ``u``): ``(rx, ry, ru, rd)``, ``(cx, cy, cv, cd)`` and
    the inverse of ``det [[rx, cx], [ry, cy]]`` (0 where either difference is missing or the
    determinant is below ``_MIN_DET``), as ``_splat._local_models``.  Scalars only: the
    callers load the stencil (an inlined helper taking arrays defeats the compiler)."""
    ok_r, ok_l, ok_d, ok_u = me & okr, me & okl, me & okd, me & oku
    rx, ry, rd, row_ok = _difference(xr - x, yr - y, dr - d, x - xl, y - yl, d - dl, ok_r, ok_l)
    _, _, ru, _ = _difference(xr - x, yr - y, fu, x - xl, y - yl, bu, ok_r, ok_l)
    cx, cy, cd, col_ok = _difference(xd - x, yd - y, dd - d, x - xu, y - yu, d - du, ok_d, ok_u)
    _, _, cv, _ = _difference(xd - x, yd - y, fv, x - xu, y - yu, bv, ok_d, ok_u)
    det = rx * cy - cx * ry
    usable = row_ok & col_ok & (abs(det) > _MIN_DET)
    inv_det = 1.0 / (det if usable else 1.0) if usable else 0.0
    return rx, ry, ru, rd, cx, cy, cv, cd, inv_det


@_njit_inline
def _model(rx, ry, ru, rd, cx, cy, cv, cd, inv_det):
    """The six model coefficients ``du/dx, du/dy, dv/dx, dv/dy, dd/dx, dd/dy`` from a
    vertex's differences (:func:`_jacobian`): ``M = [da_row da_col] inv([[rx, cx], [ry,
    cy]])``, with ``da = (ru, 0)`` for u, ``(0, cv)`` for v and ``(rd, cd)`` for d.  One
    formula for the row passes and for a filled hole's winner, so both get the same bits."""
    return (ru * cy * inv_det, -ru * cx * inv_det, -cv * ry * inv_det, cv * rx * inv_det,
            (rd * cy - cd * ry) * inv_det, (cd * rx - rd * cx) * inv_det)


@_njit
def _model_rows(px, py, pd, ok, us, vs, i0, i1, model):
    """The derivative of the attributes ``(u, v, d)`` w.r.t. pixel position of every vertex
    of grid rows ``i0 <= i < i1`` (padded row ``i + 1``), ``model[:, i - i0, j + 1] = du/dx,
    du/dy, dv/dx, dv/dy, dd/dx, dd/dy`` (0 where it cannot be estimated): ``M = [da_row
    da_col] inv([[rx, cx], [ry, cy]])`` as ``_splat._local_models`` (``u`` does not change
    along a column, nor ``v`` along a row).  ``model``: a ``(6, _BLOCK, Wv + 2)`` buffer of a
    block of rows, consumed as it is made (see :func:`_render_splat`).  Two passes of three
    outputs each (see :func:`_footprint_rows`); ``us``, ``vs`` padded like the vertex
    arrays."""
    wv = px.shape[1] - 2
    for i in range(i0, i1):
        xa, xm, xz = px[i], px[i + 1], px[i + 2]
        ya, ym, yz = py[i], py[i + 1], py[i + 2]
        da, dm, dz = pd[i], pd[i + 1], pd[i + 2]
        oa, om, oz = ok[i], ok[i + 1], ok[i + 2]
        fv, bv = vs[i + 2] - vs[i + 1], vs[i + 1] - vs[i]
        for half in range(2):  # three output rows per pass: the form that vectorises
            ma, mb, mc = (model[3 * half, i - i0], model[3 * half + 1, i - i0],
                          model[3 * half + 2, i - i0])
            for j in range(wv):
                rx, ry, ru, rd, cx, cy, cv, cd, inv_det = _jacobian(
                    xm[j + 1], ym[j + 1], dm[j + 1], om[j + 1],
                    xm[j + 2], ym[j + 2], dm[j + 2], om[j + 2], xm[j], ym[j], dm[j], om[j],
                    xz[j + 1], yz[j + 1], dz[j + 1], oz[j + 1],
                    xa[j + 1], ya[j + 1], da[j + 1], oa[j + 1],
                    us[j + 2] - us[j + 1], us[j + 1] - us[j], fv, bv)
                m0, m1, m2, m3, m4, m5 = _model(rx, ry, ru, rd, cx, cy, cv, cd, inv_det)
                if half == 0:  # (the other three are dead code in each pass)
                    ma[j + 1], mb[j + 1], mc[j + 1] = m0, m1, m2
                else:
                    ma[j + 1], mb[j + 1], mc[j + 1] = m3, m4, m5


@_njit_inline
def _vertex_model(px, py, pd, ok, us, vs, n):
    """The six coefficients of :func:`_model_rows` for one vertex (padded flat index ``n``
    into the flat vertex arrays, rows of ``len(us)``), with the same arithmetic: a filled
    hole's winner, whose row buffer is gone by then."""
    wp = us.shape[0]
    i = n // wp
    j = n - i * wp
    rx, ry, ru, rd, cx, cy, cv, cd, inv_det = _jacobian(
        px[n], py[n], pd[n], ok[n], px[n + 1], py[n + 1], pd[n + 1], ok[n + 1],
        px[n - 1], py[n - 1], pd[n - 1], ok[n - 1],
        px[n + wp], py[n + wp], pd[n + wp], ok[n + wp],
        px[n - wp], py[n - wp], pd[n - wp], ok[n - wp],
        us[j + 1] - us[j], us[j] - us[j - 1], vs[i + 1] - vs[i], vs[i] - vs[i - 1])
    return _model(rx, ry, ru, rd, cx, cy, cv, cd, inv_det)


@_njit_inline
def _linked(gap, flat):
    """The view's link rule of ``_splat._linked_by_tangents``: a pair's max-norm ``gap`` is
    short, or at most ``_WALL_RATIO`` times ``flat``, what its source step makes at one
    displacement (times the larger of its ends' tangents)."""
    return (gap <= _LINE_MIN_GAP) | (gap <= _WALL_RATIO * flat)


@_njit
def _link_rows(px, py, ok, tu, tv, us, vs, link_row, link_col, stretch_row, stretch_col, r0,
               r1):
    """Which grid neighbours lie on one surface (as ``_splat._linked_by_tangents``), for the
    pairs that start on padded rows ``r0 <= i < r1``: ``link_row[i, j]`` for padded vertices
    ``(i, j)`` and ``(i, j + 1)``, ``link_col[i, j]`` for ``(i, j)`` and ``(i + 1, j)``;
    pairs with an unusable end (the padding ring included) are not linked.  Each pair is
    judged on its own two ends: the gap against the tangents (:func:`_tangent_rows`);
    ``us``, ``vs`` padded like the vertex arrays.  Also which pairs are stretched beyond the
    footprints' reach (``stretch_*``, as ``_splat._stretched``: more than a pixel and
    ``_STRETCH_RATIO`` times that gap)."""
    hp, wp = px.shape
    for i in range(r0, r1):
        xr, yr, okr, tr, link, wide = px[i], py[i], ok[i], tu[i], link_row[i], stretch_row[i]
        for j in range(wp - 1):
            gap = max(abs(xr[j + 1] - xr[j]), abs(yr[j + 1] - yr[j]))
            flat = abs(us[j + 1] - us[j]) * max(tr[j], tr[j + 1])
            both = okr[j] & okr[j + 1]
            link[j] = both & _linked(gap, flat)
            wide[j] = both & (gap > 1.0) & (gap > _STRETCH_RATIO * flat)
    for i in range(r0, min(r1, hp - 1)):
        x0, y0, o0, t0 = px[i], py[i], ok[i], tv[i]
        x1, y1, o1, t1 = px[i + 1], py[i + 1], ok[i + 1], tv[i + 1]
        link, wide, step = link_col[i], stretch_col[i], abs(vs[i + 1] - vs[i])
        for j in range(wp):
            gap = max(abs(x1[j] - x0[j]), abs(y1[j] - y0[j]))
            flat = step * max(t0[j], t1[j])
            both = o0[j] & o1[j]
            link[j] = both & _linked(gap, flat)
            wide[j] = both & (gap > 1.0) & (gap > _STRETCH_RATIO * flat)


@_njit_inline
def _source_cell(du_back, du_fore, dv_back, dv_fore, link_l, link_r, link_u, link_d):
    """A vertex's cell in source coordinates, ``u_low, u_high, v_low, v_high``: half way to
    each linked grid neighbour (``du``, ``dv``: the source steps to them; u changes only
    along rows, v only along columns), nothing towards an unlinked one (the quad's border,
    a mask's edge, a wall), as ``_splat._footprints`` on the source coordinates."""
    return (0.5 * du_back if link_l else 0.0, 0.5 * du_fore if link_r else 0.0,
            0.5 * dv_back if link_u else 0.0, 0.5 * dv_fore if link_d else 0.0)


@_njit_inline
def _cell_bounds(u_lo, u_hi, v_lo, v_hi):
    """The bounds of a source step from a vertex that its footprint accepts, ``lo_u, hi_u,
    lo_v, hi_v``: its source cell (:func:`_source_cell`) with ``_SOURCE_EPS`` of overlap
    towards linked neighbours only (a free side stays exact)."""
    return (-(u_lo + _SOURCE_EPS) if u_lo > 0 else -u_lo, u_hi + _SOURCE_EPS if u_hi > 0 else u_hi,
            -(v_lo + _SOURCE_EPS) if v_lo > 0 else -v_lo, v_hi + _SOURCE_EPS if v_hi > 0 else v_hi)


@_njit
def _footprint_rows(px, py, ok, us, vs, link_row, link_col, model, box, ho, wo, i0, i1,
                    orientation, fold):
    """The footprint of every vertex of grid rows ``i0 <= i < i1`` (as
    ``_splat._local_models``): the pixels to test for its source cell
    (:func:`_source_cell`), ``box[:, i - i0, j + 1] = c0, c1, r0, r1`` (empty: ``c1 < c0``;
    a ``(4, _BLOCK, Wv + 2)`` block buffer): the box of that cell's image through the
    inverse of the vertex's model (the block's ``model`` from :func:`_model_rows`), or half
    way to the linked neighbours in pixels where the model is unusable.  An unusable vertex
    covers nothing.

    Passes touch the padded vertex rows at fixed non-negative offsets and write few output
    rows: the form the compiler vectorises (with many outputs per loop it gives up on the
    aliasing checks between them), which is why links, footprints and models are separate
    passes and each recomputes the differences it needs."""
    wv = px.shape[1] - 2
    for i in range(i0, i1):
        xa, xm, xz = px[i], px[i + 1], px[i + 2]
        ya, ym, yz = py[i], py[i + 1], py[i + 2]
        om, fm = ok[i + 1], fold[i + 1]
        lr, la, lm = link_row[i + 1], link_col[i], link_col[i + 1]
        row = i - i0  # in the block buffers
        m0, m1, m2, m3 = model[0, row], model[1, row], model[2, row], model[3, row]
        b0, b1, b2, b3 = box[0, row], box[1, row], box[2, row], box[3, row]
        fv, bv = vs[i + 2] - vs[i + 1], vs[i + 1] - vs[i]
        for j in range(wv):  # branch-free: both boxes, then the one that applies
            x, y = xm[j + 1], ym[j + 1]
            u_lo, u_hi, v_lo, v_hi = _source_cell(us[j + 1] - us[j], us[j + 2] - us[j + 1],
                                                  bv, fv, lr[j], lr[j + 1], la[j + 1],
                                                  lm[j + 1])
            # the box of the cell's four corners through inv(M_uv) ...
            det_m = m0[j + 1] * m3[j + 1] - m1[j + 1] * m2[j + 1]
            usable = det_m != 0
            inv_m = 1.0 / (det_m if usable else 1.0) if usable else 0.0
            j00, j01 = m3[j + 1] * inv_m, -m1[j + 1] * inv_m
            j10, j11 = -m2[j + 1] * inv_m, m0[j + 1] * inv_m
            su0, su1, sv0, sv1 = -u_lo, u_hi, -v_lo, v_hi
            x00, x01, x10, x11 = (j00 * su0 + j01 * sv0, j00 * su0 + j01 * sv1,
                                  j00 * su1 + j01 * sv0, j00 * su1 + j01 * sv1)
            y00, y01, y10, y11 = (j10 * su0 + j11 * sv0, j10 * su0 + j11 * sv1,
                                  j10 * su1 + j11 * sv0, j10 * su1 + j11 * sv1)
            cell_lo_x = max(-min(min(x00, x01), min(x10, x11)), 0.0)
            cell_hi_x = max(max(max(x00, x01), max(x10, x11)), 0.0)
            cell_lo_y = max(-min(min(y00, y01), min(y10, y11)), 0.0)
            cell_hi_y = max(max(max(y00, y01), max(y10, y11)), 0.0)
            # ... or half way to the linked neighbours, in pixels
            lo_x = hi_x = lo_y = hi_y = 0.0
            for nx, ny, near in ((xm[j + 2], ym[j + 2], lr[j + 1]), (xm[j], ym[j], lr[j]),
                                 (xz[j + 1], yz[j + 1], lm[j + 1]),
                                 (xa[j + 1], ya[j + 1], la[j + 1])):
                lo_x, hi_x = _half_way(nx - x, near, lo_x, hi_x)
                lo_y, hi_y = _half_way(ny - y, near, lo_y, hi_y)
            lo_x = cell_lo_x if usable else lo_x
            hi_x = cell_hi_x if usable else hi_x
            lo_y = cell_lo_y if usable else lo_y
            hi_y = cell_hi_y if usable else hi_y
            # clamped to the image before the integer conversion
            c0 = min(max(np.ceil(x - (lo_x + _RADIUS_EPS)), 0.0), wo)
            c1 = max(min(np.floor(x + (hi_x + _RADIUS_EPS)), wo - 1.0), -1.0)
            r0 = min(max(np.ceil(y - (lo_y + _RADIUS_EPS)), 0.0), ho)
            r1 = max(min(np.floor(y + (hi_y + _RADIUS_EPS)), ho - 1.0), -1.0)
            b0[j + 1] = np.int32(c0)
            # a model turned against the flat quad's orientation faces away (the mesh culls
            # it), and a folded vertex's cells are drawn as triangles: no footprint, as the
            # reference
            facing = det_m * orientation >= 0.0
            b1[j + 1] = np.int32(c1 if om[j + 1] and facing and not fm[j + 1] else -1.0)
            b2[j + 1] = np.int32(r0)
            b3[j + 1] = np.int32(r1)


@_njit
def _splat_rows(px, py, pz, pd, us, vs, link_row, link_col, model, box, best_z, best_id,
                listed, out_u, out_v, out_d, i0, i1):
    """Z-test every vertex of padded rows ``i0 < i <= i1`` on the pixels of its footprint:
    those of its box (the block's ``box``) that its model (the block's ``model``) maps into
    its source cell (``_SOURCE_EPS`` beyond it towards linked neighbours), or within
    ``_EDGE_EPS`` pixels of it (the value then kept in the cell).  The key is
    ``(float32 z, id)``, smallest first, as the torch reference's packed key; the id is the
    padded flat index, which orders vertices as the reference's ids do, and vertices go in
    that order, so a tie keeps the smaller id.  A pixel a vertex wins gets that vertex's
    model evaluated at its centre, ``a + M (p - x)``, in ``out_u, out_v, out_d`` (a later
    winner overwrites it).  ``listed``: scratch for a row's drawn vertices."""
    wv = pz.shape[1] - 2
    wp = wv + 2
    for i in range(i0 + 1, i1 + 1):
        row = i - 1 - i0  # in the block buffers
        c0, c1, r0, r1 = box[0, row], box[1, row], box[2, row], box[3, row]
        count = 0
        for j in range(wv):  # the vertices whose box holds a pixel, listed without a branch
            listed[count] = j + 1
            count += (c1[j + 1] >= c0[j + 1]) & (r1[j + 1] >= r0[j + 1])
        zrow, xrow, yrow, drow = pz[i], px[i], py[i], pd[i]
        m0, m1, m2, m3, m4, m5 = (model[0, row], model[1, row], model[2, row], model[3, row],
                                  model[4, row], model[5, row])
        lr, la, lm = link_row[i], link_col[i - 1], link_col[i]
        bv, fv = vs[i] - vs[i - 1], vs[i + 1] - vs[i]
        vi = vs[i]
        for k in range(count):
            j = listed[k]
            z32 = np.float32(zrow[j])
            vid = np.int32(i * wp + j)
            x, y, uj, dj = xrow[j], yrow[j], us[j], drow[j]
            a0, a1, a2, a3, a4, a5 = m0[j], m1[j], m2[j], m3[j], m4[j], m5[j]
            u_lo, u_hi, v_lo, v_hi = _source_cell(us[j] - us[j - 1], us[j + 1] - us[j], bv,
                                                  fv, lr[j - 1], lr[j], la[j], lm[j])
            lo_u, hi_u, lo_v, hi_v = _cell_bounds(u_lo, u_hi, v_lo, v_hi)
            # a pixel within _EDGE_EPS of the cell is in it (its value kept in the cell)
            tol_u = _EDGE_EPS * (abs(a0) + abs(a1))
            tol_v = _EDGE_EPS * (abs(a2) + abs(a3))
            in_lo_u, in_hi_u = lo_u - tol_u, hi_u + tol_u
            in_lo_v, in_hi_v = lo_v - tol_v, hi_v + tol_v
            for r in range(r0[j], r1[j] + 1):
                zb, ib = best_z[r], best_id[r]
                ou, ov, od = out_u[r], out_v[r], out_d[r]
                dy = r - y
                for c in range(c0[j], c1[j] + 1):
                    dx = c - x
                    step_u = a0 * dx + a1 * dy
                    step_v = a2 * dx + a3 * dy
                    if (step_u >= in_lo_u and step_u <= in_hi_u and step_v >= in_lo_v
                            and step_v <= in_hi_v and z32 < zb[c]):
                        zb[c] = z32
                        ib[c] = vid
                        ou[c] = uj + min(max(step_u, lo_u), hi_u)
                        ov[c] = vi + min(max(step_v, lo_v), hi_v)
                        od[c] = dj + (a4 * dx + a5 * dy)


@_njit_inline
def _split_along_ad(da, db, dc, dd, ok_a, ok_b, ok_c, ok_d):
    """The diagonal rule of :func:`reliefops.ops.raster.cell_diagonals` for one cell with
    corners A = (i, j), B = (i, j + 1), C = (i + 1, j), D = (i + 1, j + 1): True to split
    along A-D (written out, as the constants above, for numba's per-file cache)."""
    invalid = 4 - (int(ok_a) + int(ok_b) + int(ok_c) + int(ok_d))
    if invalid == 1:
        return not (ok_b and ok_c)
    gap_ad = abs(da - dd)
    gap_bc = abs(db - dc)
    return gap_ad < gap_bc or (gap_ad == gap_bc and da + dd > db + dc)


@_njit_inline
def _cell_triangle(a, k, flat_d, flat_ok, wp):
    """The corners of the ``k``-th (0 or 1) mesh triangle of the cell whose first corner is
    ``a`` (padded flat index; B, C, D to its right, below, below right): ``(A, B, D)`` and
    ``(A, D, C)`` where :func:`_split_along_ad` splits it along A-D, else ``(A, B, C)`` and
    ``(D, C, B)``."""
    b, c, d = a + 1, a + wp, a + wp + 1
    if _split_along_ad(flat_d[a], flat_d[b], flat_d[c], flat_d[d], flat_ok[a], flat_ok[b],
                       flat_ok[c], flat_ok[d]):
        return (a, b, d) if k == 0 else (a, d, c)
    return (a, b, c) if k == 0 else (d, c, b)


@_njit_inline
def _faces_away(x0, y0, x1, y1, x2, y2, orientation):
    """Whether a triangle clearly faces away: its orientation against ``orientation`` by more
    than ``_FOLD_EPS`` of its edges' squared length (as ``_splat._folded_vertices``)."""
    e1x, e1y, e2x, e2y = x1 - x0, y1 - y0, x2 - x0, y2 - y0
    area = e1x * e2y - e1y * e2x
    scale = (e1x * e1x + e1y * e1y) + (e2x * e2x + e2y * e2y)
    return area * orientation < -_FOLD_EPS * scale


@_njit
def _away_rows(px, py, pd, ok, orientation, away, r0, r1):
    """``away[i, j]`` (1 or 0) for the cells of padded rows ``r0 <= i < r1`` (corners ``(i,
    j)`` to ``(i + 1, j + 1)``, ``1 <= i < Hv``, ``1 <= j < Wv``): whether one of the cell's
    mesh triangles (the split of :func:`_split_along_ad`, a triangle with an unusable corner
    dropped) faces away (:func:`_faces_away`), as ``_splat._folded_vertices``: the relief's
    own silhouette.  Without a branch (all four triangles, the split selecting); the other
    entries of ``away`` stay 0 (:func:`_fold_rows` reads them as cells that do not fold)."""
    hv, wv = ok.shape[0] - 2, ok.shape[1] - 2
    for i in range(max(r0, 1), min(r1, hv)):
        x0, x1, y0, y1 = px[i], px[i + 1], py[i], py[i + 1]
        d0, d1, o0, o1 = pd[i], pd[i + 1], ok[i], ok[i + 1]
        row = away[i]
        for j in range(1, wv):
            oa, ob, oc, od = (np.int32(o0[j]), np.int32(o0[j + 1]), np.int32(o1[j]),
                              np.int32(o1[j + 1]))
            xa, ya, xb, yb = x0[j], y0[j], x0[j + 1], y0[j + 1]
            xc, yc, xd, yd = x1[j], y1[j], x1[j + 1], y1[j + 1]
            da, db, dc, dd = d0[j], d0[j + 1], d1[j], d1[j + 1]
            gap_ad, gap_bc = abs(da - dd), abs(db - dc)
            three = np.int32(oa + ob + oc + od == 3)
            by_gap = np.int32((gap_ad < gap_bc) | ((gap_ad == gap_bc) & (da + dd > db + dc)))
            ad = three * (1 - ob * oc) + (1 - three) * by_gap  # _split_along_ad
            abd = oa * ob * od * np.int32(_faces_away(xa, ya, xb, yb, xd, yd, orientation))
            adc = oa * od * oc * np.int32(_faces_away(xa, ya, xd, yd, xc, yc, orientation))
            abc = oa * ob * oc * np.int32(_faces_away(xa, ya, xb, yb, xc, yc, orientation))
            dcb = od * oc * ob * np.int32(_faces_away(xd, yd, xc, yc, xb, yb, orientation))
            row[j] = ad * (abd | adc) + (1 - ad) * (abc | dcb)


@_njit
def _fold_rows(away, ok, fold, r0, r1):
    """``fold[r, j]`` for padded vertex rows ``r0 <= r < r1``: a usable corner of a cell
    that folds (:func:`_away_rows`, complete for the rows around), where a vertex draws no
    footprint and the cells around it are drawn as triangles (:func:`_wall_triangles`).
    Each part of a split view makes the rows it reads in a ``fold`` of its own."""
    hp, wp = ok.shape
    for r in range(r0, r1):
        row = fold[r]
        if r == 0 or r == hp - 1:  # the padding ring
            row[:] = False
            continue
        a0, a1, o = away[r - 1], away[r], ok[r]
        row[0] = False
        row[wp - 1] = False
        for j in range(1, wp - 1):
            row[j] = o[j] & ((a0[j - 1] | a0[j] | a1[j - 1] | a1[j]) != 0)


@_njit
def _wall_triangles(ok, pd, link_row, link_col, stretch_row, stretch_col, fold, tris, i0,
                    i1):
    """The mesh's triangles of every cell of padded rows ``i0 <= i < i1`` with a wall on an
    edge (its two ends usable, not linked, or stretched: :func:`_link_rows`; or a folded
    corner), as ``_splat._wall_triangles``: cells in raster order, each split by
    :func:`_split_along_ad` into ``(A, B, D), (A, D, C)`` or ``(A, B, C), (D, C, B)``, a
    triangle with an unusable corner dropped.  Writes ``tris[n] = (a, b, c, slot)``
    (padded flat indices; ``slot = 2 a + k`` for the cell's ``k``-th triangle, which
    :func:`_cell_triangle` turns back into its corners); returns ``n``.

    A triangle is numbered by its slot, not by its place in a list: the slots order the
    triangles as the reference's list does (cells in raster order), and every part of a
    split view numbers its cells' triangles as the whole view would."""
    hv, wv = ok.shape[0] - 2, ok.shape[1] - 2
    wp = wv + 2
    flat_ok, flat_d = ok.ravel(), pd.ravel()
    count = 0
    for i in range(max(i0, 1), min(i1, hv)):
        o0, o1, top, bottom, side = ok[i], ok[i + 1], link_row[i], link_row[i + 1], link_col[i]
        wide_top, wide_bottom, wide_side = stretch_row[i], stretch_row[i + 1], stretch_col[i]
        f0, f1 = fold[i], fold[i + 1]
        for j in range(1, wv):
            wall = ((o0[j] and o0[j + 1] and not top[j])
                    or (o1[j] and o1[j + 1] and not bottom[j])
                    or (o0[j] and o1[j] and not side[j])
                    or (o0[j + 1] and o1[j + 1] and not side[j + 1])
                    or wide_top[j] or wide_bottom[j] or wide_side[j] or wide_side[j + 1]
                    or f0[j] or f0[j + 1] or f1[j] or f1[j + 1])
            if not wall:
                continue
            a = i * wp + j
            for k in range(2):
                p, q, t = _cell_triangle(a, k, flat_d, flat_ok, wp)
                if flat_ok[p] and flat_ok[q] and flat_ok[t]:
                    tris[count, 0], tris[count, 1], tris[count, 2] = p, q, t
                    tris[count, 3] = 2 * a + k
                    count += 1
    return count


@_njit_inline
def _edge_span(ax, ay, bx, by, row, lo, hi):
    """The span ``(lo, hi)`` grown by the edge ``a``-``b`` clipped to the slab within
    ``_RADIUS_EPS`` of ``row``, as ``_splat._triangle_spans`` (the same arithmetic)."""
    ex, ey = bx - ax, by - ay
    if ey == 0.0:
        if not (ay >= row - _RADIUS_EPS and ay <= row + _RADIUS_EPS):
            return lo, hi
        t0, t1 = 0.0, 1.0
    else:
        ta = (row - _RADIUS_EPS - ay) / ey
        tb = (row + _RADIUS_EPS - ay) / ey
        t0, t1 = max(min(ta, tb), 0.0), min(max(ta, tb), 1.0)
        if not t0 <= t1:
            return lo, hi
    x0, x1 = ax + t0 * ex, ax + t1 * ex
    return min(lo, min(x0, x1)), max(hi, max(x0, x1))


@_njit_inline
def _triangle_weights(x, y, x0, y0, x1, y1, x2, y2, z0, z1, z2):
    """Perspective-correct corner weights at pixel ``(x, y)`` and the depth there, as
    ``_splat._triangle_weights`` term by term: the barycentric coordinates clamped to the
    triangle (a filled pixel takes its nearest edge's values), each divided by its corner's
    depth, normalised."""
    e1x, e1y, e2x, e2y = x1 - x0, y1 - y0, x2 - x0, y2 - y0
    dpx, dpy = x - x0, y - y0
    det = e1x * e2y - e1y * e2x
    l1 = (dpx * e2y - dpy * e2x) / det
    l2 = (e1x * dpy - e1y * dpx) / det
    l0 = max(1.0 - l1 - l2, 0.0)
    l1, l2 = max(l1, 0.0), max(l2, 0.0)
    norm = l0 + l1 + l2
    w0, w1, w2 = l0 / norm / z0, l1 / norm / z1, l2 / norm / z2
    total = w0 + w1 + w2
    return w0 / total, w1 / total, w2 / total, 1.0 / total


@_njit_inline
def _wall_value(a, b, c, r, col, px, py, pz, pd, us, vs):
    """``(u, v, d)`` of the wall triangle ``(a, b, c)`` (padded flat indices; ``us``, ``vs``
    padded) at pixel ``(r, col)``: its corners' values with :func:`_triangle_weights` (as
    ``_splat.splat_warp``)."""
    wp = us.shape[0]
    w0, w1, w2, _ = _triangle_weights(float(col), float(r), px[a], py[a], px[b], py[b], px[c],
                                      py[c], pz[a], pz[b], pz[c])
    return ((w0 * us[a % wp] + w1 * us[b % wp]) + w2 * us[c % wp],
            (w0 * vs[a // wp] + w1 * vs[b // wp]) + w2 * vs[c // wp],
            (w0 * pd[a] + w1 * pd[b]) + w2 * pd[c])


@_njit
def _draw_walls(px, py, pz, pd, us, vs, tris, count, orientation, ho, wo, best_z, best_id,
                out_u, out_v, out_d):
    """Each wall triangle scan-converted row by row (its span per row, as
    ``_splat._wall_triangles``: cost its area and outline) with a z-test on its
    perspective-correct depth; triangle ``n`` has id ``len(px) + tris[n, 3]`` (flat
    arrays; its slot, :func:`_wall_triangles`); one whose orientation is not
    ``orientation`` (:func:`_orientation`) faces away and is not drawn.  A pixel a triangle
    wins gets its :func:`_wall_value`."""
    num_vertices = px.shape[0]
    for n in range(count):
        a, b, c = tris[n, 0], tris[n, 1], tris[n, 2]
        x0, y0, x1, y1, x2, y2 = px[a], py[a], px[b], py[b], px[c], py[c]
        if not ((x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)) * orientation > 0.0:
            continue  # facing away or edge-on: nothing to cover
        r0 = int(max(math.ceil(min(min(y0, y1), y2) - _RADIUS_EPS), 0.0))
        r1 = int(min(math.floor(max(max(y0, y1), y2) + _RADIUS_EPS), ho - 1.0))
        vid = np.int32(num_vertices + tris[n, 3])
        for r in range(r0, r1 + 1):
            row = float(r)
            lo, hi = np.inf, -np.inf
            lo, hi = _edge_span(x0, y0, x1, y1, row, lo, hi)
            lo, hi = _edge_span(x1, y1, x2, y2, row, lo, hi)
            lo, hi = _edge_span(x2, y2, x0, y0, row, lo, hi)
            if lo > hi:
                continue
            c0 = int(max(math.ceil(lo - _RADIUS_EPS), 0.0))
            c1 = int(min(math.floor(hi + _RADIUS_EPS), wo - 1.0))
            zb, ib = best_z[r], best_id[r]
            for col in range(c0, c1 + 1):
                _, _, _, z = _triangle_weights(float(col), row, x0, y0, x1, y1, x2, y2, pz[a],
                                               pz[b], pz[c])
                z32 = np.float32(z)
                if z32 < zb[col] or (z32 == zb[col] and vid < ib[col]):
                    zb[col] = z32
                    ib[col] = vid
                    out_u[r, col], out_v[r, col], out_d[r, col] = _wall_value(
                        a, b, c, r, col, px, py, pz, pd, us, vs)


@_njit
def _cover_rows(best_id, cover, r0, r1):
    """The coverage before any fill, ``cover[r + 2, c + 2] = best_id[r, c] >= 0``, for output
    rows ``r0 <= r < r1`` (``cover`` ``(ho + 4, wo + 4)`` uint8, its 2-pixel border 0)."""
    wo = best_id.shape[1]
    for r in range(r0, r1):
        crow, irow = cover[r + 2], best_id[r]
        for c in range(wo):
            crow[c + 2] = irow[c] >= 0


@_njit
def _merge_rows(best_z, best_id, out_u, out_v, out_d, part_z, part_id, part_out, cover, r0,
                r1):
    """Output rows ``r0 <= r < r1`` of a split view's parts merged into the first's
    (``best_z``, ``best_id``, ``out_*``), then their coverage (:func:`_cover_rows`).  Each
    later part ``p`` drew its vertices and walls into ``part_z[p]``, ``part_id[p]``,
    ``part_out[p]`` (``u, v, d``); a pixel keeps the smallest key ``(z, id)`` of all parts.
    That is the single-threaded winner bit for bit: drawn one after another, vertices in
    id order with ``z < best`` and walls with ``z < best or (z == best and id < best id)``
    each leave the pixel the smallest key of what it saw, and the smallest key of all
    candidates does not depend on how they were grouped.  The winner's attributes come from
    its own part, where it wrote them."""
    wo = best_id.shape[1]
    for r in range(r0, r1):
        zb, ib, ou, ov, od = best_z[r], best_id[r], out_u[r], out_v[r], out_d[r]
        for p in range(part_z.shape[0]):
            zp, ip = part_z[p, r], part_id[p, r]
            pu, pv, pdd = part_out[p, 0, r], part_out[p, 1, r], part_out[p, 2, r]
            for c in range(wo):
                take = (zp[c] < zb[c]) | ((zp[c] == zb[c]) & (ip[c] < ib[c]))
                zb[c] = zp[c] if take else zb[c]
                ib[c] = ip[c] if take else ib[c]
                ou[c] = pu[c] if take else ou[c]
                ov[c] = pv[c] if take else ov[c]
                od[c] = pdd[c] if take else od[c]
    _cover_rows(best_id, cover, r0, r1)


@_njit
def _fill_rows(zbits, best_id, cover, rowwise, dilated, eroded, holes, r0, r1, px, py, pz, pd,
               ok, us, vs, link_row, link_col, out_u, out_v, out_d):
    """One ring of hole filling from the farther neighbour, kept within the 3x3 closing of
    the coverage, for output rows ``r0 <= r < r1``: ``_splat._fill_holes`` with
    ``VIEW_FILL_ITERATIONS = 1``, exactly.

    The closing is computed with separable 3-wide passes on byte images padded by 2
    (``cover``, the coverage before any fill, :func:`_cover_rows`, complete for the whole
    view; ``rowwise``, ``dilated``, ``eroded``: ``(ho + 4, wo + 4)`` uint8 scratch of this
    band's own, of which it writes the rows it reads; row views and fixed offsets, so they
    vectorise); only the empty pixels inside it (one-pixel cracks, walls' gaps, concave
    corners of the silhouette: few) then take the largest packed key ``(bits(z) << 32) |
    id`` of their 3x3 among the covered pixels (the farthest surface; positive float32
    values order as their bits), and that winner's attributes at the pixel (its model, its
    source coordinates kept within its source cell as the footprints' test bounds them, or
    its wall triangle's, :func:`_cell_triangle`; flat vertex arrays, ``us``, ``vs``
    padded).  A band reads only ``cover`` and covered pixels, which no band's fill writes:
    bands filled at once give the single-threaded fill.  ``holes`` ``(ho * wo, 2)``
    scratch; ``zbits`` the z-buffer's float32 seen as int32."""
    pad = 2
    ho, wo = best_id.shape
    wp = wo + 2 * pad
    if r0 >= r1:
        return
    # the closing's rows this band reads: eroded rows r0 + 1 .. r1 + 2 (padded) from the
    # same rows dilated, from rows r0 .. r1 + 3 dilated along rows
    for r in range(r0, r1 + 4):  # dilation along rows ...
        a, o = cover[r], rowwise[r]
        for c in range(wp - 2):
            o[c + 1] = a[c] | a[c + 1] | a[c + 2]
    for r in range(r0 + 1, r1 + 3):  # ... then along columns
        a0, a1, a2, o = rowwise[r - 1], rowwise[r], rowwise[r + 1], dilated[r]
        for c in range(1, wp - 1):
            o[c] = a0[c] | a1[c] | a2[c]
    for r in range(r0 + 1, r1 + 3):  # erosion of the dilation along rows (columns below)
        a, o = dilated[r], eroded[r]
        for c in range(wo):
            o[c + pad] = a[c + 1] & a[c + 2] & a[c + 3]
    count = 0
    for r in range(r0, r1):
        a0, a1, a2, crow = eroded[r + 1], eroded[r + 2], eroded[r + 3], cover[r + pad]
        for c in range(wo):
            cp = c + pad
            if a0[cp] & a1[cp] & a2[cp] & (crow[cp] == 0):  # rare: a branch predicts well
                holes[count, 0] = r * wo + c
                count += 1
    for k in range(count):
        r, c = holes[k, 0] // wo, holes[k, 0] % wo
        best = np.int64(-1)
        for rr in range(max(r - 1, 0), min(r + 2, ho)):
            for cc in range(max(c - 1, 0), min(c + 2, wo)):
                if cover[rr + pad, cc + pad]:
                    best = max(best, (np.int64(zbits[rr, cc]) << 32) | np.int64(best_id[rr, cc]))
        holes[k, 1] = best & 0xFFFFFFFF
    for k in range(count):
        r, c = holes[k, 0] // wo, holes[k, 0] % wo
        n = holes[k, 1]
        best_id[r, c] = np.int32(n)
        if n < px.shape[0]:  # the winner's model, recomputed (see _vertex_model)
            m0, m1, m2, m3, m4, m5 = _vertex_model(px, py, pd, ok, us, vs, n)
            dx, dy = c - px[n], r - py[n]
            wpv = us.shape[0]
            i, j = n // wpv, n % wpv
            u_lo, u_hi, v_lo, v_hi = _source_cell(
                us[j] - us[j - 1], us[j + 1] - us[j], vs[i] - vs[i - 1], vs[i + 1] - vs[i],
                link_row[i, j - 1], link_row[i, j], link_col[i - 1, j], link_col[i, j])
            lo_u, hi_u, lo_v, hi_v = _cell_bounds(u_lo, u_hi, v_lo, v_hi)
            out_u[r, c] = us[j] + min(max(m0 * dx + m1 * dy, lo_u), hi_u)
            out_v[r, c] = vs[i] + min(max(m2 * dx + m3 * dy, lo_v), hi_v)
            out_d[r, c] = pd[n] + (m4 * dx + m5 * dy)
        else:
            slot = n - px.shape[0]
            a, b, t = _cell_triangle(slot // 2, slot % 2, pd, ok, us.shape[0])
            out_u[r, c], out_v[r, c], out_d[r, c] = _wall_value(a, b, t, r, c, px, py, pz, pd,
                                                                us, vs)


@_njit
def _finish(best_id, dq, d_lo, d_hi, width, height, out, grid, mask, r0, r1, texture,
            fetched):
    """Output rows ``r0 <= r < r1``: every pixel's camera depth where its ray reaches the
    displacement found (written by the z-tests and the fill in ``out[2]``, kept within
    ``[d_lo, d_hi]``, the usable vertices' range), ``z(P) (h - d) / h`` with ``z(P) = -h /
    (q . (x, y, 1))`` (``dq = q0, q1, q2, h``: ``(d - h) / (q . (x, y, 1))``), the fetch grid
    and the empty-pixel convention (as the mesh kernel).  A pixel whose ray does not reach
    that displacement in front of the camera (not a finite positive depth: a footprint's
    linear model reached past the horizon) is empty, as ``render._splat_torch``.  With a
    ``texture`` ``(C, H, W)`` (``C`` 0: none) its fetch at each pixel's texel into
    ``fetched`` ``(C, ho, wo)`` instead of the grid (what ``grid_sample`` on the grid gives,
    to rounding: :func:`reliefops.engines.mesh_cpu._fetch_texel`), 0 where empty, the
    texture's lines asked for a few rows ahead (``mesh_cpu.prefetch_rows_ahead``)."""
    wo = best_id.shape[1]
    sx, sy = 2.0 / width, 2.0 / height
    span_u, span_v = float(width), float(height)
    fetch = texture.shape[0] > 0
    for r in range(r0, r1):
        if fetch:  # (rows up to r1 are filled)
            prefetch_rows_ahead(texture, out[0], out[1], best_id, r, r1, 0, wo, span_u, span_v)
        ids, out_u, out_v, out_d, out_z = best_id[r], out[0, r], out[1, r], out[2, r], out[3, r]
        mask_r = mask[0, r]
        for c in range(wo):
            z = np.inf
            if ids[c] >= 0:
                out_d[c] = min(max(out_d[c], d_lo), d_hi)
                z = (out_d[c] - dq[3]) / (dq[0] * c + dq[1] * r + dq[2])
            if not (z > 0.0 and z < np.inf):
                mask_r[c] = False
                out_u[c] = np.nan
                out_v[c] = np.nan
                out_d[c] = 0.0
                out_z[c] = np.inf
                if fetch:
                    for ch in range(fetched.shape[0]):
                        fetched[ch, r, c] = 0.0
                else:
                    grid[r, c, 0] = -3.0
                    grid[r, c, 1] = -3.0
                continue
            # a footprint's model or a fill can round an ulp past the texture's border:
            # the contract is coords within [0, W] x [0, H] (as the mesh kernel's)
            u = min(max(out_u[c], 0.0), span_u)
            v = min(max(out_v[c], 0.0), span_v)
            out_u[c] = u
            out_v[c] = v
            mask_r[c] = True
            out_z[c] = z
            uc = min(max(u, 0.5), width - 0.5)
            vc = min(max(v, 0.5), height - 0.5)
            if fetch:
                _fetch_texel(texture, uc - 0.5, vc - 0.5, fetched, r, c)
            else:
                grid[r, c, 0] = uc * sx - 1.0
                grid[r, c, 1] = vc * sy - 1.0


class _Scratch:
    """One chunk's (or one split view's) shared working memory (see the module docstring);
    the vertex arrays padded by one unusable vertex all round (see :func:`_project`)."""

    def __init__(self, hv: int, wv: int, ho: int, wo: int):
        grid = (hv + 2, wv + 2)
        self.px, self.py, self.pz, self.pd, self.tu, self.tv = (np.zeros(grid)
                                                                for _ in range(6))
        self.ok = np.zeros(grid, dtype=np.bool_)  # the ring stays False
        self.row_turn = np.zeros(hv + 2)  # each padded row's share of the orientation
        # whether each cell folds (see _away_rows); the entries of no cell stay 0
        self.away = np.zeros(grid, dtype=np.int32)
        # pairs of neighbours: one more row and column, past the last pair unlinked
        self.link_row, self.link_col, self.stretch_row, self.stretch_col = (
            np.zeros((hv + 3, wv + 3), dtype=np.bool_) for _ in range(4))
        self.best_z = np.empty((ho, wo), dtype=np.float32)
        self.zbits = self.best_z.view(np.int32)
        self.best_id = np.empty((ho, wo), dtype=np.int32)
        # the coverage before the fill, its 2-pixel border 0 (empty)
        self.cover = np.zeros((ho + 4, wo + 4), dtype=np.uint8)

    def arrays(self):
        return (self.px, self.py, self.pz, self.pd, self.ok, self.tu, self.tv, self.row_turn,
                self.away, self.link_row, self.link_col, self.stretch_row, self.stretch_col,
                self.best_z, self.zbits, self.best_id, self.cover)


class _Part:
    """The working memory of one part of a view (its vertex rows' models, footprints, folds
    and wall triangles) and of one band of its output rows (the fill's byte images): each
    thread of a split view has its own."""

    def __init__(self, hv: int, wv: int, ho: int, wo: int):
        grid = (hv + 2, wv + 2)
        self.terms = np.zeros(wv + 2)  # a row's orientation terms (see _tangent_rows)
        self.fold = np.zeros(grid, dtype=np.bool_)  # vertices where the relief folds away
        # a block of vertex rows' models and footprint boxes: made and consumed in turn
        self.model = np.zeros((6, _BLOCK, wv + 2))
        self.box = np.zeros((4, _BLOCK, wv + 2), dtype=np.int32)
        self.listed = np.empty(wv, dtype=np.int64)
        self.tris = np.empty((2 * hv * wv, 4), dtype=np.int32)  # wall triangles, their slots
        self.rowwise, self.dilated, self.eroded = (np.zeros((ho + 4, wo + 4), dtype=np.uint8)
                                                   for _ in range(3))
        self.holes = np.empty((ho * wo, 2), dtype=np.int64)

    def arrays(self):
        return (self.terms, self.fold, self.model, self.box, self.listed, self.tris)

    def fill_arrays(self):
        return self.rowwise, self.dilated, self.eroded, self.holes


def _later_parts(key) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The z-buffers, ids and ``u, v, d`` of a split view's later parts, ``key`` ``(parts -
    1, ho, wo, dtype)`` (the first part draws into the view's own)."""
    count, ho, wo, dtype = key
    return (np.empty((count, ho, wo), dtype=np.float32),
            np.empty((count, ho, wo), dtype=np.int32),
            np.empty((count, 3, ho, wo), dtype=dtype))


# kept between calls (fresh pages cost first-touch page faults inside the kernels' writes):
# one shared set per concurrently running chunk of views or split view, one part set per
# thread of it, and the later parts' buffers of a split view
_POOL = ScratchPool(lambda shape: _Scratch(*shape), keep=8)
_PART_POOL = ScratchPool(lambda shape: _Part(*shape), keep=32)
_LATER_POOL = ScratchPool(_later_parts, keep=4)


@functools.lru_cache(maxsize=16)
def _vertex_coordinates(height: int, width: int):
    """Source ``u`` of the vertex grid's columns and ``v`` of its rows (texel centres plus
    the quad's border, as :func:`reliefops.ops.prewarp.texel_vertex_grid`), and the same
    padded by one entry each side (any finite value) to index as the padded vertex arrays."""
    us = np.concatenate([[0.0], np.arange(width) + 0.5, [float(width)]])
    vs = np.concatenate([[0.0], np.arange(height) + 0.5, [float(height)]])
    arrays = us, vs, np.pad(us, 1, mode="edge"), np.pad(vs, 1, mode="edge")
    for a in arrays:  # cached: shared by every call
        a.flags.writeable = False
    return arrays


# --- the passes of one view, each over a range of rows ------------------------------------
# A single-threaded view runs each over all its rows (_render_splat); a split view runs
# them phase by phase, every thread a range (render_splat's draw_split).


@_njit
def _prepare_part(disp_b, mask_b, cb, near, in_front, us, vs, px, py, pz, pd, ok, tu, tv,
                  terms, row_turn, r0, r1):
    """Phase 1, padded vertex rows ``r0 <= r < r1``: their projection (:func:`_project`) and
    tangents with the rows' shares of the orientation (:func:`_tangent_rows`)."""
    hv = len(vs)
    _project(disp_b, mask_b, cb, near, in_front, us, vs, px, py, pz, pd, ok, max(r0, 1) - 1,
             min(r1, hv + 1) - 1)
    _tangent_rows(cb, px, py, pz, ok, tu, tv, terms, row_turn, r0, r1)


@_njit
def _link_part(px, py, pd, ok, tu, tv, us_pad, vs_pad, link_row, link_col, stretch_row,
               stretch_col, away, row_turn, ranges, k, r0, r1):
    """Phase 2, padded rows ``r0 <= r < r1`` (every row projected): the links of the pairs
    that start there (:func:`_link_rows`), which of their cells fold (:func:`_away_rows`)
    and their displacement range into ``ranges[k]``."""
    _link_rows(px, py, ok, tu, tv, us_pad, vs_pad, link_row, link_col, stretch_row,
               stretch_col, r0, r1)
    _away_rows(px, py, pd, ok, _orientation(row_turn), away, r0, r1)
    ranges[k, 0], ranges[k, 1] = _value_range(pd, ok, r0, r1)


@_njit
def _draw_part(px, py, pz, pd, ok, us_pad, vs_pad, link_row, link_col, stretch_row,
               stretch_col, away, row_turn, v0, v1, fold, model, box, listed, tris, best_z,
               best_id, out_u, out_v, out_d):
    """Phase 3, vertex rows ``v0 <= i < v1`` (every row linked): their folds (the rows they
    read, into this part's ``fold``), the models, footprints and z-test of each block of
    rows in turn while it is in cache (the models and boxes are block buffers, never
    whole-grid arrays; blocks rather than single rows, since every call of a compiled
    function costs a reference count per array argument), then the wall triangles of the
    cells below them, into ``best_z``, ``best_id``, ``out_*`` (cleared first).  The winners
    write their attributes as they win, so no pass gathers models afterwards."""
    hp = px.shape[0]
    ho, wo = best_id.shape
    best_z[:, :] = np.inf
    best_id[:, :] = -1
    if v0 >= v1:
        return
    orientation = _orientation(row_turn)
    _fold_rows(away, ok, fold, v0 + 1, min(v1 + 2, hp))
    for i0 in range(v0, v1, _BLOCK):
        i1 = min(i0 + _BLOCK, v1)
        _model_rows(px, py, pd, ok, us_pad, vs_pad, i0, i1, model)
        _footprint_rows(px, py, ok, us_pad, vs_pad, link_row, link_col, model, box, ho, wo, i0,
                        i1, orientation, fold)
        _splat_rows(px, py, pz, pd, us_pad, vs_pad, link_row, link_col, model, box, best_z,
                    best_id, listed, out_u, out_v, out_d, i0, i1)
    count = _wall_triangles(ok, pd, link_row, link_col, stretch_row, stretch_col, fold, tris,
                            v0 + 1, v1 + 1)
    if count:
        _draw_walls(px.ravel(), py.ravel(), pz.ravel(), pd.ravel(), us_pad, vs_pad, tris, count,
                    orientation, ho, wo, best_z, best_id, out_u, out_v, out_d)


@_njit
def _finish_part(zbits, best_id, cover, rowwise, dilated, eroded, holes, px, py, pz, pd, ok,
                 us_pad, vs_pad, link_row, link_col, out_b, grid_b, mask_b, dq, ranges, width,
                 height, r0, r1, texture, fetched):
    """Phase 5, output rows ``r0 <= r < r1`` (every row drawn, merged and its coverage
    written): the hole fill (:func:`_fill_rows`) and the output pass (:func:`_finish`, with
    its fetch of ``texture`` given one)."""
    d_lo, d_hi = _range_of(ranges)
    _fill_rows(zbits, best_id, cover, rowwise, dilated, eroded, holes, r0, r1, px.ravel(),
               py.ravel(), pz.ravel(), pd.ravel(), ok.ravel(), us_pad, vs_pad, link_row,
               link_col, out_b[0], out_b[1], out_b[2])
    _finish(best_id, dq, d_lo, d_hi, width, height, out_b, grid_b, mask_b, r0, r1, texture,
            fetched)


@_njit
def _render_splat(disp, valid_tex, coeffs, depth_coeffs, in_front, near, us, vs, us_pad, vs_pad,
                  out, grid, mask, px, py, pz, pd, ok, tu, tv, row_turn, away, link_row,
                  link_col, stretch_row, stretch_col, best_z, zbits, best_id, cover, terms,
                  fold, model, box, listed, tris, rowwise, dilated, eroded, holes, color,
                  out_color):
    """Views ``b`` of a chunk, one after another through the same scratch, each with the
    passes of a split view's phases over all its rows (one part: nothing to merge).  With a
    ``color`` ``(Bc, C, H, W)`` (``Bc`` 1 broadcasts; ``C`` 0: none) its fetch into
    ``out_color`` ``(B, C, ho, wo)`` instead of the grid (``grid`` is then any array of one
    view, unread)."""
    batch = coeffs.shape[0]
    bd, height, width = disp.shape
    bm = valid_tex.shape[0]
    ho = best_id.shape[0]
    hp, hv = px.shape[0], px.shape[0] - 2
    ranges = np.empty((1, 2))
    fetch = color.shape[1] > 0
    for b in range(batch):
        cb = coeffs[b]
        _prepare_part(disp[b if bd > 1 else 0], valid_tex[b if bm > 1 else 0], cb, near,
                      in_front[b], us, vs, px, py, pz, pd, ok, tu, tv, terms, row_turn, 0, hp)
        _link_part(px, py, pd, ok, tu, tv, us_pad, vs_pad, link_row, link_col, stretch_row,
                   stretch_col, away, row_turn, ranges, 0, 0, hp)
        _draw_part(px, py, pz, pd, ok, us_pad, vs_pad, link_row, link_col, stretch_row,
                   stretch_col, away, row_turn, 0, hv, fold, model, box, listed, tris, best_z,
                   best_id, out[b, 0], out[b, 1], out[b, 2])
        _cover_rows(best_id, cover, 0, ho)
        _finish_part(zbits, best_id, cover, rowwise, dilated, eroded, holes, px, py, pz, pd, ok,
                     us_pad, vs_pad, link_row, link_col, out[b], grid[0 if fetch else b],
                     mask[b], depth_coeffs[b], ranges, float(width), float(height), 0, ho,
                     color[b if color.shape[0] > 1 else 0],
                     out_color[b if out_color.shape[0] > 1 else 0])


def _even_cuts(rows: int, parts: int) -> np.ndarray:
    """The cuts ``(parts + 1,)`` of ``rows`` padded vertex rows into ranges for the split's
    first two phases, whose work is the same per vertex: even ranges (any cut gives the
    same result)."""
    return np.linspace(0, rows, parts + 1).astype(np.int64)


def render_splat(disp: np.ndarray, valid_tex: np.ndarray | None, coeffs: np.ndarray,
                 depth_coeffs: np.ndarray, in_front: np.ndarray, size: tuple[int, int],
                 near: float, dtype=np.float64, threads: int = 1,
                 outputs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 color: np.ndarray | None = None):
    """Run the splat kernel on every view; the same outputs as
    :func:`reliefops.engines.mesh_cpu.render_mesh` (``(out, grid, mask)``, and ``color``
    likewise: given ``color`` ``(Bc, C, H, W)``, the kernel's own fetch in its
    output pass, by the thread that finishes the pixel's row, and ``(out, None, mask,
    color_out)``), with ``in_front`` ``(B,)`` bool in place of the mesh's facing and
    ``depth_coeffs`` ``(B, 4)``: ``q0, q1, q2, h`` with ``q . (x, y, 1)`` the rate at which
    pixel ``(x, y)``'s ray (at unit camera depth) changes height (in units of ``height``) and
    ``h`` the camera's height, so that depth is ``(d - h) / (q . (x, y, 1))``; ``outputs``
    as :func:`reliefops.engines.mesh_cpu.run_views`'s.

    With ``threads > 1`` a batch of at least as many views is split by views, as the mesh
    kernel's; fewer views (from ``_threads.SPLIT_MIN_PIXELS`` pixels) are split inside each
    view, bit-identically, in five phases (:func:`reliefops.engines._threads.run_phases`:
    every thread claims the next range of a phase, and a phase starts once the last has
    ended): the projection and tangents of ranges of vertex rows, their links and folds,
    then ranges of vertex rows drawn (footprints and walls) into a z-buffer of each part's
    own, cut where they cover about equal areas of the image (the mesh kernel's
    ``_balanced_cuts``), the parts merged band of output rows by band (:func:`_merge_rows`:
    the smallest key of all parts is the single-threaded winner), and the bands filled and
    finished (:func:`_fill_rows` reads only the coverage before the fill, complete by
    then)."""
    height, width = disp.shape[1:]
    us, vs, us_pad, vs_pad = _vertex_coordinates(height, width)
    disp = np.ascontiguousarray(disp)
    # no mask: one empty (0 x 0) mask image
    valid_tex = np.zeros((1, 0, 0), dtype=np.bool_) if valid_tex is None else (
        np.ascontiguousarray(valid_tex, dtype=np.bool_))
    coeffs = np.ascontiguousarray(coeffs, dtype=np.float64)
    depth_coeffs = np.ascontiguousarray(depth_coeffs, dtype=np.float64)
    in_front = np.ascontiguousarray(in_front, dtype=np.bool_)

    ho, wo = size
    key = (height + 2, width + 2, ho, wo)
    batch = coeffs.shape[0]
    fused = color is not None
    # the kernel's "no colour" is C = 0
    color, color_out = fused_color("splat_cpu.render_splat", color, batch, size, dtype,
                                   {"outputs": outputs}, (1, 0, 1, 1))
    no_grid = np.zeros((1, 1, 1, 2), dtype=dtype)

    def draw(b0: int, b1: int, out_part, grid_part, mask_part) -> None:
        scratch, part = _POOL.take(key), _PART_POOL.take(key)
        try:
            _render_splat(chunk(disp, b0, b1), chunk(valid_tex, b0, b1), coeffs[b0:b1],
                          depth_coeffs[b0:b1], in_front[b0:b1], float(near), us, vs, us_pad,
                          vs_pad, out_part, no_grid if fused else grid_part, mask_part,
                          *scratch.arrays(), *part.arrays(), *part.fill_arrays(),
                          chunk(color, b0, b1), color_out[b0:b1] if fused else color_out)
        finally:
            _PART_POOL.give(key, part)
            _POOL.give(key, scratch)

    def draw_split(out, grid, mask, parts: int) -> None:
        hp, hv = height + 4, height + 2  # padded and plain vertex rows
        parts = max(1, min(parts, hv))  # no part without a row of vertices
        later_key = (parts - 1, ho, wo, np.dtype(dtype))
        scratch = _POOL.take(key)
        own = [_PART_POOL.take(key) for _ in range(parts)]
        part_z, part_id, part_out = _LATER_POOL.take(later_key)
        ranges = np.empty((parts, 2))
        even = _even_cuts(hp, parts)
        cuts = np.empty(parts + 1, dtype=np.int64)
        row_cuts = np.empty(parts + 1, dtype=np.int64)
        (px, py, pz, pd, ok, tu, tv, row_turn, away, link_row, link_col, stretch_row,
         stretch_col, best_z, zbits, best_id, cover) = scratch.arrays()
        try:
            for b in range(coeffs.shape[0]):
                cb = coeffs[b]
                # the mesh kernel's cut of its H + 1 rows of cells, for the H + 2 rows of
                # vertices (the last range takes the last row too)
                bottom_first = mesh_cpu._balanced_cuts(cb, height, width, ho, wo, float(near),
                                                       cuts, row_cuts)
                cuts[parts] = hv
                disp_b = disp[b if disp.shape[0] > 1 else 0]
                mask_b = valid_tex[b if valid_tex.shape[0] > 1 else 0]

                def prepare(k: int, cb=cb, disp_b=disp_b, mask_b=mask_b, b=b) -> None:
                    _prepare_part(disp_b, mask_b, cb, float(near), in_front[b], us, vs, px, py,
                                  pz, pd, ok, tu, tv, own[k].terms, row_turn, int(even[k]),
                                  int(even[k + 1]))

                def link(k: int) -> None:
                    _link_part(px, py, pd, ok, tu, tv, us_pad, vs_pad, link_row, link_col,
                               stretch_row, stretch_col, away, row_turn, ranges, k,
                               int(even[k]), int(even[k + 1]))

                def draw_part(k: int, b=b) -> None:
                    if k == 0:
                        z, ids, values = best_z, best_id, out[b, :3]
                    else:
                        z, ids, values = part_z[k - 1], part_id[k - 1], part_out[k - 1]
                    _draw_part(px, py, pz, pd, ok, us_pad, vs_pad, link_row, link_col,
                               stretch_row, stretch_col, away, row_turn, int(cuts[k]),
                               int(cuts[k + 1]), own[k].fold, own[k].model, own[k].box,
                               own[k].listed, own[k].tris, z, ids, values[0], values[1],
                               values[2])

                def band(k: int, bottom_first=bottom_first) -> tuple[int, int]:
                    # band k lies where range k's vertices do (see render_mesh)
                    j = parts - 1 - k if bottom_first else k
                    return int(row_cuts[j]), int(row_cuts[j + 1])

                def merge(k: int, b=b) -> None:
                    _merge_rows(best_z, best_id, out[b, 0], out[b, 1], out[b, 2], part_z,
                                part_id, part_out, cover, *band(k))

                def finish(k: int, b=b) -> None:
                    _finish_part(zbits, best_id, cover, *own[k].fill_arrays(), px, py, pz, pd,
                                 ok, us_pad, vs_pad, link_row, link_col, out[b],
                                 no_grid[0] if fused else grid[b], mask[b], depth_coeffs[b],
                                 ranges, float(width), float(height), *band(k),
                                 color[b if color.shape[0] > 1 else 0],
                                 color_out[b if fused else 0])

                run_phases(((prepare, parts), (link, parts), (draw_part, parts),
                            (merge, parts), (finish, parts)), parts)
        finally:
            _LATER_POOL.give(later_key, (part_z, part_id, part_out))
            for part in own:
                _PART_POOL.give(key, part)
            _POOL.give(key, scratch)

    split = draw_split if outputs is None else None
    out, grid, mask = run_views(draw, batch, size, dtype, threads, zero_depth=False,
                                draw_split=split, outputs=outputs, with_grid=not fused)
    return (out, None, mask, color_out) if fused else (out, grid, mask)
