"""Compiled CPU kernels of :func:`reliefops.objects.render_object`'s compositing (numba).

The object's faces are drawn by the mesh or splat kernel as one batch of views (one item per
camera and face it needs, the items of a camera contiguous); these kernels then composite the
items of every camera in a few passes over the pixels, where the torch composite
(:func:`reliefops.ops.depth.zmin_stack`) scattered every item into a ``(B, S, ...)`` stack and
ran a dozen whole-stack passes, and fetched every item's colour and sampling quality at every
pixel of the view:

1. :func:`choose_winners`: per pixel, the first nearest drawn item (z-min, the lower item
   wins ties) and, for the sampling-aware choice, the candidates within the tolerance of it
   where there are two or more (elsewhere the nearest item wins whatever its quality), the
   best-sampled one chosen from an estimate of their quality where it is clear, and the
   rest listed;
2. for those few, the caller fetches the candidates' exact sampling quality
   (:func:`candidate_points`, :func:`pack_by_item` + ``grid_sample``: only at those pixels,
   the values are ``grid_sample``'s to the bit) and :func:`prefer_sampled` lets the
   best-sampled candidate win (the first on ties);
3. :func:`write_winners` writes each pixel's depth, coords, mask and face from its winner,
   and its colour, fetched from the winning face as the mesh and splat kernels fetch it:
   one fetch per drawn pixel, not one per item.

Every decision compares the values the torch composite compares, in the same dtype and order,
so the result is the torch composite's bit for bit (tests/test_objects_fused.py).
"""

from __future__ import annotations

import threading

import numpy as np

from reliefops.engines._numba import AVAILABLE
from reliefops.engines._numba import index as _index
from reliefops.engines._numba import njit as _njit
from reliefops.engines.mesh_cpu import (
    FETCH_AHEAD_ROWS,
    FETCH_AHEAD_STEP,
    _fetch_texel,
    prefetch_footprint,
)

__all__ = ["AVAILABLE", "camera_in_box", "candidate_points", "choose_winners", "needed_faces",
           "pack_by_item", "prefer_sampled", "scratch_views", "write_winners"]

@_njit
def _camera_in_box(R, t, center, rotation, half, eyes, local, heights):
    """:func:`camera_in_box` into ``eyes`` ``(Bc, 3)``, ``local`` ``(B, 3)`` and ``heights``
    ``(B, 6)`` (float64); ``R``, ``t`` the cameras' ``(Bc, ...)``, ``center``, ``rotation``,
    ``half`` the boxes' ``(Bo, ...)``, each batch 1 or ``B``."""
    for b in range(eyes.shape[0]):
        for i in range(3):
            eyes[b, i] = -((np.float64(R[b, 0, i]) * np.float64(t[b, 0])
                            + np.float64(R[b, 1, i]) * np.float64(t[b, 1]))
                           + np.float64(R[b, 2, i]) * np.float64(t[b, 2]))
    rel = np.empty(3)
    for b in range(local.shape[0]):
        bc = b if eyes.shape[0] > 1 else 0
        bo = b if center.shape[0] > 1 else 0
        br = b if rotation.shape[0] > 1 else 0
        bh = b if half.shape[0] > 1 else 0
        for i in range(3):
            rel[i] = eyes[bc, i] - np.float64(center[bo, i])
        for i in range(3):
            local[b, i] = (np.float64(rotation[br, 0, i]) * rel[0]
                           + np.float64(rotation[br, 1, i]) * rel[1]) \
                + np.float64(rotation[br, 2, i]) * rel[2]
        for k in range(6):
            axis, sign = k // 2, 1.0 - 2.0 * (k % 2)
            extent = np.float64(half[bh, axis])
            heights[b, k] = (extent - sign * local[b, axis]) / (2.0 * extent)


def camera_in_box(R: np.ndarray, t: np.ndarray, center: np.ndarray, rotation: np.ndarray,
                  half: np.ndarray, batch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cameras seen from the boxes, in one compiled call, float64 whatever the inputs'
    dtype: ``eyes`` ``(Bc, 3)`` the camera centres ``C = -R^T t``; ``local`` ``(B, 3)``
    those centres in each box's frame, ``R_box^T (C - c)``; ``heights`` ``(B, 6)`` each
    camera's height in each face's inward frame, in units of the box's full extent along
    the face's axis (face ``k`` on axis ``k // 2``, its outward normal of sign ``1 - 2 (k %
    2)``): ``(half - sign local) / (2 half)``, below 0 in front of the face's plane.

    As a dozen NumPy ops ahead of an object's render these took 0.3-0.5 ms right after the
    previous render's kernels (each small op's code out of the caches); compiled, a few
    microseconds.
    """
    arrays = [np.ascontiguousarray(x) for x in (R, t, center, rotation, half)]
    eyes = np.empty((arrays[0].shape[0], 3))
    local = np.empty((batch, 3))
    heights = np.empty((batch, 6))
    _camera_in_box(*arrays, eyes, local, heights)
    return eyes, local, heights


# The items' views are scratch (consumed by the composite before the call returns): kept
# between calls up to this size, since fresh pages cost first-touch page faults on every call
# (measured: 4 items of a 256x256 view drew in 2.3 ms with fresh arrays on an idle machine,
# and up to 3x that with another process faulting pages); larger batches allocate per call.
_SCRATCH_KEEP_BYTES = 48 << 20
_SCRATCH = threading.local()


def scratch_views(items: int, size: tuple[int, int], dtype) -> tuple[np.ndarray, ...]:
    """``(out (N, 4, h, w), grid (N, h, w, 2), mask (N, 1, h, w))`` arrays of ``dtype`` for a
    kernel's ``outputs``, reused between calls of this thread (see ``_SCRATCH_KEEP_BYTES``);
    their content is undefined."""
    h, w = size
    dtype = np.dtype(dtype)
    per_item = h * w * (6 * dtype.itemsize + 1)
    if items * per_item > _SCRATCH_KEEP_BYTES:
        return (np.empty((items, 4, h, w), dtype), np.empty((items, h, w, 2), dtype),
                np.empty((items, 1, h, w), np.bool_))
    kept = getattr(_SCRATCH, "views", {})
    _SCRATCH.views = kept
    key = (h, w, dtype.str)
    buffers = kept.get(key)
    if buffers is None or buffers[0].shape[0] < items:
        kept.clear()  # one view size at a time: a caller alternating sizes pays, not grows
        buffers = (np.empty((items, 4, h, w), dtype), np.empty((items, h, w, 2), dtype),
                   np.empty((items, 1, h, w), np.bool_))
        kept[key] = buffers
    return tuple(b[:items] for b in buffers)


@_njit
def choose_winners(out, mask, boxes, starts, tolerance, collect, quality, rows, scale, shift,
                   margin):  # noqa: C901
    """Every pixel's winning item, in one pass over each camera's pixels, and the
    candidates left for the exact sampling quality.

    Per pixel, over the camera's items in order:

    1. the first nearest drawn item (z-min, strict ``<``: the lower item wins ties);
    2. for the sampling-aware choice (``collect``), the candidates: the items drawn there
       whose depth is at most the nearest depth plus ``tolerance`` (added in ``out``'s
       dtype, as torch adds a Python float to a tensor).  One candidate is the nearest item,
       which wins whatever its quality.  With two or more, each candidate's quality is
       estimated by a bilinear, border-clamped read of its face's quality image at the grid
       point :func:`candidate_points` makes, which differs from ``grid_sample``'s value only
       by rounding (a few ulps of the coordinate times the texels' difference: below 1e-4
       for qualities in ``[0, 1]``).  Where one candidate's estimate exceeds every other's
       by more than ``margin`` it is the exact first maximum too, and wins; the other
       pixels' candidates are returned, for the exact fetch (:func:`prefer_sampled`).

    Args:
        out: ``(N, 4, h, w)`` the items' kernel outputs (u, v, displacement, depth).
        mask: ``(N, 1, h, w)`` bool, where each item drew.
        boxes: ``(N, 4)`` int64 each item's box of pixels, rows ``[0]:[1]``, columns
            ``[2]:[3]`` (the kernel's ``touched``): nothing is drawn outside it, and ``out``
            and ``mask`` are not read there.
        starts: ``(B + 1,)`` int64: camera ``b``'s items are ``starts[b]:starts[b + 1]``.
        tolerance: ``(1,)`` of ``out``'s dtype.
        collect: whether to make the sampling-aware choice at all.
        quality: ``(M, H, W)`` the face quality images; ``rows`` ``(N,)`` each item's.
        scale, shift: as :func:`candidate_points`.
        margin: the lead that settles a pixel.

    Returns:
        ``winner (B, h, w)`` int64, the global item index (-1 where nothing drew), ``union
        (B, 4)`` int64 each camera's box of pixels its items may have drawn (the union of
        their boxes, as ``boxes``; all 0 where none drew), and the open pixels'
        candidates: ``pair_pixel (P,)`` (flat ``(b, r, c)`` index) and ``pair_item (P,)``,
        grouped by pixel in pixel order, in item order within a pixel.
    """
    batch = starts.shape[0] - 1
    height, width = out.shape[2], out.shape[3]
    q_height, q_width = quality.shape[1], quality.shape[2]
    winner = np.full((batch, height, width), -1, dtype=np.int64)
    union = np.zeros((batch, 4), dtype=np.int64)
    most = 1
    capacity = 0
    for b in range(batch):
        most = max(most, starts[b + 1] - starts[b])
    if collect:
        # at most one candidate per item and pixel of its box
        for n in range(boxes.shape[0]):
            capacity += max(boxes[n, 1] - boxes[n, 0], 0) * max(boxes[n, 3] - boxes[n, 2], 0)
    pair_pixel = np.empty(capacity, dtype=np.int64)
    pair_item = np.empty(capacity, dtype=np.int64)
    candidate = np.empty(most, dtype=np.int64)
    estimate = np.empty(most)
    total = 0
    for b in range(batch):
        s0, s1 = starts[b], starts[b + 1]
        # the union of the camera's boxes: elsewhere nothing is drawn
        r_lo, r_hi, c_lo, c_hi = height, 0, width, 0
        for n in range(s0, s1):
            if boxes[n, 1] > boxes[n, 0] and boxes[n, 3] > boxes[n, 2]:
                r_lo, r_hi = min(r_lo, boxes[n, 0]), max(r_hi, boxes[n, 1])
                c_lo, c_hi = min(c_lo, boxes[n, 2]), max(c_hi, boxes[n, 3])
        if r_hi <= r_lo or c_hi <= c_lo:
            r_lo = r_hi = c_lo = c_hi = 0  # nothing drawn
        union[b, 0], union[b, 1], union[b, 2], union[b, 3] = r_lo, r_hi, c_lo, c_hi
        best_row = winner[b]
        for r in range(r_lo, r_hi):
            # unsigned indices (engines._numba.index): a loop from a box's bound is not
            # known to be non-negative, and numba wrapped every access
            row = _index(r)
            for c in range(c_lo, c_hi):
                col = _index(c)
                best = -1
                for n in range(s0, s1):
                    item = _index(n)
                    if boxes[n, 0] <= r < boxes[n, 1] and boxes[n, 2] <= c < boxes[n, 3] \
                            and mask[item, 0, row, col] and (
                                best < 0 or out[item, 3, row, col] < out[_index(best), 3, row,
                                                                         col]):
                        best = n
                if best < 0:
                    continue
                best_row[row, col] = best
                if not collect:
                    continue
                limit = out[_index(best), 3, row, col] + tolerance[0]  # in out's dtype
                count = 0
                for n in range(s0, s1):
                    item = _index(n)
                    if boxes[n, 0] <= r < boxes[n, 1] and boxes[n, 2] <= c < boxes[n, 3] \
                            and mask[item, 0, row, col] and out[item, 3, row, col] <= limit:
                        candidate[count] = n
                        count += 1
                if count < 2:
                    continue
                lead = 0
                for k in range(count):
                    item = _index(candidate[k])
                    gx = float(out[item, 0, row, col] * scale[0] - shift[0])
                    gy = float(out[item, 1, row, col] * scale[1] - shift[0])
                    # clamped in an order that takes a NaN to 0 (a candidate is a drawn
                    # pixel, whose coords are finite, but an unsigned index must never come
                    # from a NaN)
                    x = min(q_width - 1.0, max(0.0, (gx + 1.0) * (q_width / 2.0) - 0.5))
                    y = min(q_height - 1.0, max(0.0, (gy + 1.0) * (q_height / 2.0) - 0.5))
                    x0, y0 = int(x), int(y)  # x, y >= 0: the truncation is the floor
                    fx, fy = x - x0, y - y0
                    image = _index(rows[item])
                    left, right = _index(x0), _index(min(x0 + 1, q_width - 1))
                    top, bottom = _index(y0), _index(min(y0 + 1, q_height - 1))
                    estimate[k] = ((quality[image, top, left] * (1.0 - fx)
                                    + quality[image, top, right] * fx) * (1.0 - fy)
                                   + (quality[image, bottom, left] * (1.0 - fx)
                                      + quality[image, bottom, right] * fx) * fy)
                    if estimate[k] > estimate[lead]:
                        lead = k
                clear = True
                for k in range(count):
                    if k != lead and estimate[k] >= estimate[lead] - margin:
                        clear = False
                if clear:
                    best_row[row, col] = candidate[lead]
                    continue
                pixel = (b * height + r) * width + c
                for k in range(count):
                    pair_pixel[total] = pixel
                    pair_item[total] = candidate[k]
                    total += 1
    return winner, union, pair_pixel[:total], pair_item[:total]


@_njit
def candidate_points(out, pair_pixel, pair_item, scale, shift):
    """``(P, 2)`` the ``grid_sample`` coordinates of each candidate's source texel, as
    :func:`reliefops.ops.fetch.sample_texels` makes them from the render's coords:
    ``u * scale[0] - shift[0]``, ``v * scale[1] - shift[0]`` in ``out``'s dtype (``scale``
    ``(2,)`` = ``(2 / W, 2 / H)`` and ``shift`` ``(1,)`` = 1 of that dtype), so the fetch
    gives the values the full-view fetch gives at those pixels."""
    pixels = out.shape[2] * out.shape[3]
    points = np.empty((pair_pixel.shape[0], 2), dtype=out.dtype)
    for p in range(pair_pixel.shape[0]):
        q = pair_pixel[p] % pixels
        r, c = q // out.shape[3], q % out.shape[3]
        points[p, 0] = out[pair_item[p], 0, r, c] * scale[0] - shift[0]
        points[p, 1] = out[pair_item[p], 1, r, c] * scale[1] - shift[0]
    return points


@_njit
def prefer_sampled(winner, pair_pixel, pair_item, quality, image, slot):
    """Let the candidate of highest sampling quality win at each listed pixel (the first in
    item order on ties: the torch composite's running ``>``), in place.  Candidate ``p``'s
    quality is ``quality[image[p], 0, 0, slot[p]]`` (a ``grid_sample`` of
    :func:`pack_by_item`'s grid)."""
    flat = winner.reshape(-1)
    k = 0
    total = pair_pixel.shape[0]
    while k < total:
        pixel = pair_pixel[k]
        best, best_score = pair_item[k], quality[image[k], 0, 0, slot[k]]
        k += 1
        while k < total and pair_pixel[k] == pixel:
            score = quality[image[k], 0, 0, slot[k]]
            if score > best_score:
                best, best_score = pair_item[k], score
            k += 1
        flat[pixel] = best


@_njit
def write_winners(out, winner, union, item_face, color, rows, depth, coords, mask, face,
                  image):
    """The winners' depth, coords, mask and face, and their colour, fetched from each
    pixel's winning item.

    The colour is the mesh and splat kernels' own fetch
    (:func:`reliefops.engines.mesh_cpu._fetch_texel`, what ``grid_sample(align_corners=False,
    padding_mode="zeros")`` gives, to rounding) at the winner's texel, from its coords as
    those kernels fetch at them: the colour :func:`reliefops.render` gives that item's
    pixel, to the bit.  One fetch per drawn pixel, not one per item; the texture lines of
    the row two rows down are asked for as each row is fetched
    (:func:`reliefops.engines.mesh_cpu.prefetch_rows_ahead`'s hint).

    Args:
        out: ``(N, 4, h, w)`` the items' kernel outputs (u, v, displacement, depth).
        winner: ``(B, h, w)`` int64 item per pixel, -1 where empty.
        union: ``(B, 4)`` int64 each camera's box holding its drawn pixels, rows
            ``[0]:[1]``, columns ``[2]:[3]`` (:func:`choose_winners`).
        item_face: ``(N,)`` int64 the face of each item.
        color: ``(M, C, H, W)`` the face colour images; ``rows`` ``(N,)`` each item's.
        depth, coords, mask, face, image: the outputs ``(B, 1, h, w)``, ``(B, 2, h, w)``,
            ``(B, 1, h, w)`` bool, ``(B, 1, h, w)`` int64, ``(B, C, h, w)``; written
            everywhere (``+inf``, NaN, False, -1, 0 where empty).
    """
    batch, height, width = winner.shape
    span_u, span_v = float(color.shape[3]), float(color.shape[2])
    for b in range(batch):
        fetched = image[b]
        for r in range(height):
            ahead = r + FETCH_AHEAD_ROWS
            if ahead < height:
                for c in range(0, width, FETCH_AHEAD_STEP):
                    n = winner[b, ahead, c]
                    if n >= 0:
                        item = _index(n)
                        prefetch_footprint(color[_index(rows[item])],
                                           min(max(out[item, 0, ahead, c], 0.5),
                                               span_u - 0.5) - 0.5,
                                           min(max(out[item, 1, ahead, c], 0.5),
                                               span_v - 0.5) - 0.5)
            # the empty pixel's values first, in loops the compiler vectorises, then the
            # winners over them
            for c in range(width):
                depth[b, 0, r, c] = np.inf
                coords[b, 0, r, c] = np.nan
                coords[b, 1, r, c] = np.nan
                mask[b, 0, r, c] = False
                face[b, 0, r, c] = -1
            for ch in range(fetched.shape[0]):
                for c in range(width):
                    fetched[ch, r, c] = 0.0
            if r < union[b, 0] or r >= union[b, 1]:
                continue
            for c in range(union[b, 2], union[b, 3]):
                n = winner[b, r, c]
                if n < 0:
                    continue
                item = _index(n)
                u, v = out[item, 0, r, c], out[item, 1, r, c]
                depth[b, 0, r, c] = out[item, 3, r, c]
                coords[b, 0, r, c] = u
                coords[b, 1, r, c] = v
                mask[b, 0, r, c] = True
                face[b, 0, r, c] = item_face[item]
                # the kernels' fetch point: their coords (within [0, W] x [0, H]) clamped to
                # the outermost texel centres
                _fetch_texel(color[_index(rows[item])],
                             min(max(u, 0.5), span_u - 0.5) - 0.5,
                             min(max(v, 0.5), span_v - 0.5) - 0.5, fetched, r, c)


@_njit
def pack_by_item(item, points, items, fill):
    """Lay scattered sample points out as one ``grid_sample`` grid per image.

    ``grid_sample`` computes every output sample from its own grid point alone, so a point
    fetched here gives the value it gives in any other layout, such as the full view's.

    Args:
        item: ``(P,)`` int64 the image each point samples.
        points: ``(P, 2)`` the points' ``grid_sample`` coordinates.
        items: ``N``, the number of images.
        fill: the coordinate of the unused slots.

    Returns:
        ``grid (N, 1, L, 2)`` (``L`` the most points of one image, at least 1), ``slot
        (P,)`` (point ``p`` is ``grid[item[p], 0, slot[p]]``) and ``count (N,)`` the points
        of each image (its row's slots beyond are ``fill``).
    """
    count = np.zeros(items, dtype=np.int64)
    for p in range(item.shape[0]):
        count[item[p]] += 1
    longest = max(1, count.max()) if items > 0 else 1
    grid = np.full((items, 1, longest, 2), fill, dtype=points.dtype)
    slot = np.empty(item.shape[0], dtype=np.int64)
    count[:] = 0
    for p in range(item.shape[0]):
        n = item[p]
        slot[p] = count[n]
        grid[n, 0, count[n], 0] = points[p, 0]
        grid[n, 0, count[n], 1] = points[p, 1]
        count[n] += 1
    return grid, slot, count


@_njit
def needed_faces(points, normal, offset, sq_norm, holders, eye, front, texels, cosine):
    """Which faces hold surface a camera sees that its front faces do not
    (:func:`reliefops.objects.chosen_faces`), face by face with an early exit.

    Args:
        points, normal: ``(Bf, N, 3)`` world surface points and outward unit normals of the
            ``N = 6 H W`` texels, face by face (NaN where empty).
        offset, sq_norm: ``(Bf, N)`` ``n . p`` and ``|p|^2``.
        holders: ``(Bf, N)`` uint8, bit ``j`` set where face ``j`` holds the texel's point.
        eye: ``(B, 3)`` float64 camera centres.
        front: ``(B, 6)`` bool the faces each camera is in front of (never needed: drawn).
        texels: ``H W``, the texels of one face.
        cosine: the facing test's cosine ``c``.

    Returns:
        ``(B, 6)`` bool: face ``k`` has a valid texel facing camera ``b`` (``n . (e - p) >
        c |e - p|``, in float64) whose point no front face of ``b`` holds.
    """
    batch = eye.shape[0]
    needed = np.zeros((batch, 6), dtype=np.bool_)
    c2 = cosine * cosine
    for b in range(batch):
        bf = b if points.shape[0] > 1 else 0
        ex, ey, ez = eye[b, 0], eye[b, 1], eye[b, 2]
        e2 = ex * ex + ey * ey + ez * ez
        bits = 0
        for k in range(6):
            if front[b, k]:
                bits |= 1 << k
        for k in range(6):
            if front[b, k]:
                continue
            for i in range(k * texels, (k + 1) * texels):
                if holders[bf, i] & bits:
                    continue
                ahead = (normal[bf, i, 0] * ex + normal[bf, i, 1] * ey
                         + normal[bf, i, 2] * ez) - offset[bf, i]
                if not ahead > 0:  # NaN (an empty texel) too
                    continue
                dist2 = e2 - 2.0 * (points[bf, i, 0] * ex + points[bf, i, 1] * ey
                                    + points[bf, i, 2] * ez) + sq_norm[bf, i]
                if ahead * ahead > c2 * dist2:
                    needed[b, k] = True
                    break
    return needed
