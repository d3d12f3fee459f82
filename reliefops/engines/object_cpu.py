"""Compiled CPU kernels of :func:`reliefops.objects.render_object`'s compositing (numba).

The object's faces are drawn by the mesh or splat kernel as one batch of views (one item per
camera and face it needs, the items of a camera contiguous); these kernels then composite the
items of every camera in a few passes over the pixels, where the torch composite
(:func:`reliefops.ops.depth.zmin_stack`) scattered every item into a ``(B, S, ...)`` stack and
ran a dozen whole-stack passes, and fetched every item's colour and sampling quality at every
pixel of the view:

1. :func:`nearest_items`: per pixel, the first nearest drawn item (z-min, the lower item
   wins ties) and, for the sampling-aware choice, the candidates within the tolerance of it
   at the pixels where there are two or more (elsewhere the nearest item wins whatever its
   quality);
2. the caller fetches the candidates' sampling quality (:func:`pack_by_item` +
   ``grid_sample``: only at those pixels, the values are ``grid_sample``'s to the bit) and
   :func:`prefer_sampled` lets the best-sampled candidate win (the first on ties);
3. :func:`write_winners` writes each pixel's depth, coords, mask and face from its winner and
   lists the pixels whose colour to fetch: one fetch per drawn pixel, not one per item, and
   :func:`scatter_rows` puts the fetched colours in place.

Every decision compares the values the torch composite compares, in the same dtype and order,
so the result is the torch composite's bit for bit (tests/test_objects_fused.py).
"""

from __future__ import annotations

import threading

import numpy as np

from reliefops.engines._numba import AVAILABLE
from reliefops.engines._numba import index as _index
from reliefops.engines._numba import njit as _njit

__all__ = ["AVAILABLE", "candidate_points", "nearest_items", "needed_faces", "pack_by_item",
           "prefer_sampled", "prefer_sampled_clear", "scatter_rows", "scratch_views",
           "write_winners"]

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
def nearest_items(out, mask, boxes, starts, tolerance, collect):
    """The first nearest drawn item of every pixel, and the sampling candidates.

    Args:
        out: ``(N, 4, h, w)`` the items' kernel outputs (u, v, displacement, depth).
        mask: ``(N, 1, h, w)`` bool, where each item drew.
        boxes: ``(N, 4)`` int64 each item's box of pixels, rows ``[0]:[1]``, columns
            ``[2]:[3]`` (the kernel's ``touched``): nothing is drawn outside it, and ``out``
            and ``mask`` are not read there.
        starts: ``(B + 1,)`` int64: camera ``b``'s items are ``starts[b]:starts[b + 1]``.
        tolerance: ``(1,)`` of ``out``'s dtype: a candidate's depth is at most the nearest
            depth plus this (added in that dtype, as torch adds a Python float to a tensor).
        collect: whether to list the candidates (the sampling-aware choice) at all.

    Returns:
        ``winner (B, h, w)`` int64, the global item index (-1 where nothing drew), and the
        candidates at pixels with two or more: ``pair_pixel (P,)`` (flat ``(b, r, c)``
        index) and ``pair_item (P,)``, grouped by pixel in item order.
    """
    batch = starts.shape[0] - 1
    height, width = out.shape[2], out.shape[3]
    winner = np.full((batch, height, width), -1, dtype=np.int64)
    candidates = np.zeros((batch, height, width) if collect else (0, 0, 0), dtype=np.int64)
    nearest = np.empty((height, width), dtype=out.dtype)
    total = 0
    for b in range(batch):
        best = winner[b]
        nearest[:] = np.inf
        # item by item over its own box: contiguous rows, and in item order a strict < keeps
        # the first minimum (the lower item wins ties)
        for n in range(starts[b], starts[b + 1]):
            # unsigned indices (engines._numba.index): a loop from a box's bound is not
            # known to be non-negative, and numba wrapped every access
            item = _index(n)
            for r in range(boxes[n, 0], boxes[n, 1]):
                row = _index(r)
                for c in range(boxes[n, 2], boxes[n, 3]):
                    col = _index(c)
                    if mask[item, 0, row, col] and (best[row, col] < 0
                                                    or out[item, 3, row, col]
                                                    < nearest[row, col]):
                        best[row, col] = n
                        nearest[row, col] = out[item, 3, row, col]
        if not collect:
            continue
        count = candidates[b]
        for r in range(height):
            for c in range(width):
                if best[r, c] >= 0:
                    nearest[r, c] = nearest[r, c] + tolerance[0]  # the limit, in out's dtype
        for n in range(starts[b], starts[b + 1]):
            item = _index(n)
            for r in range(boxes[n, 0], boxes[n, 1]):
                row = _index(r)
                for c in range(boxes[n, 2], boxes[n, 3]):
                    col = _index(c)
                    if mask[item, 0, row, col] and out[item, 3, row, col] <= nearest[row, col]:
                        count[row, col] += 1
        for r in range(height):
            for c in range(width):
                if count[r, c] >= 2:
                    total += count[r, c]
    pair_pixel = np.empty(total, dtype=np.int64)
    pair_item = np.empty(total, dtype=np.int64)
    k = 0
    for b in range(batch):
        for r in range(height):
            for c in range(width):
                if not collect or candidates[b, r, c] < 2:
                    continue
                # a single candidate is the nearest item, which wins whatever its quality
                limit = out[winner[b, r, c], 3, r, c] + tolerance[0]
                for n in range(starts[b], starts[b + 1]):
                    if boxes[n, 0] <= r < boxes[n, 1] and boxes[n, 2] <= c < boxes[n, 3] \
                            and mask[n, 0, r, c] and out[n, 3, r, c] <= limit:
                        pair_pixel[k] = (b * height + r) * width + c
                        pair_item[k] = n
                        k += 1
    return winner, pair_pixel, pair_item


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
def write_winners(out, grid, winner, item_face, depth, coords, mask, face):
    """The winners' depth, coords, mask and face, and the list of colour fetches.

    Args:
        out, grid: the items' kernel outputs ``(N, 4, h, w)`` and ``grid_sample`` grids
            ``(N, h, w, 2)``.
        winner: ``(B, h, w)`` int64 item per pixel, -1 where empty.
        item_face: ``(N,)`` int64 the face of each item.
        depth, coords, mask, face: the outputs ``(B, 1, h, w)``, ``(B, 2, h, w)``,
            ``(B, 1, h, w)`` bool, ``(B, 1, h, w)`` int64; written everywhere (``+inf``,
            NaN, False, -1 where empty).

    Returns:
        ``fetch_pixel (P,)`` flat ``(b, r, c)``, ``fetch_item (P,)`` and ``fetch_grid
        (P, 2)``: where to fetch each drawn pixel's colour (the winner's kernel grid).
    """
    batch, height, width = winner.shape
    drawn = 0
    for b in range(batch):
        for r in range(height):
            for c in range(width):
                if winner[b, r, c] >= 0:
                    drawn += 1
    fetch_pixel = np.empty(drawn, dtype=np.int64)
    fetch_item = np.empty(drawn, dtype=np.int64)
    fetch_grid = np.empty((drawn, 2), dtype=grid.dtype)
    k = 0
    for b in range(batch):
        for r in range(height):
            for c in range(width):
                n = winner[b, r, c]
                if n < 0:
                    depth[b, 0, r, c] = np.inf
                    coords[b, 0, r, c] = np.nan
                    coords[b, 1, r, c] = np.nan
                    mask[b, 0, r, c] = False
                    face[b, 0, r, c] = -1
                    continue
                depth[b, 0, r, c] = out[n, 3, r, c]
                coords[b, 0, r, c] = out[n, 0, r, c]
                coords[b, 1, r, c] = out[n, 1, r, c]
                mask[b, 0, r, c] = True
                face[b, 0, r, c] = item_face[n]
                fetch_pixel[k] = (b * height + r) * width + c
                fetch_item[k] = n
                fetch_grid[k, 0] = grid[n, r, c, 0]
                fetch_grid[k, 1] = grid[n, r, c, 1]
                k += 1
    return fetch_pixel, fetch_item, fetch_grid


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
def scatter_rows(values, item, slot, pixel, image):
    """``image`` ``(B, C, h, w)`` at flat pixel ``pixel[p]`` gets ``values[item[p], :, 0,
    slot[p]]`` (``values`` ``(N, C, 1, L)``: a ``grid_sample`` of :func:`pack_by_item`'s
    grid), in place."""
    batch, channels, height, width = image.shape
    flat = image.reshape(batch, channels, height * width)
    for p in range(pixel.shape[0]):
        b = pixel[p] // (height * width)
        q = pixel[p] - b * height * width
        for ch in range(channels):
            flat[b, ch, q] = values[item[p], ch, 0, slot[p]]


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


@_njit
def prefer_sampled_clear(winner, pair_pixel, pair_item, out, quality, rows, scale, shift,
                         margin):
    """Settle the sampling-aware choice where it is clear without ``grid_sample``'s exact
    quality, and list the pixels where it is not.

    Each candidate's quality is estimated by a bilinear, border-clamped read of its face's
    quality image at the grid point :func:`candidate_points` makes, which differs from
    ``grid_sample``'s value only by rounding (a few ulps of the coordinate times the
    texels' difference: below 1e-4 for qualities in ``[0, 1]``).  Where one candidate's
    estimate exceeds every other's by more than ``margin`` it is the exact first maximum
    too, and wins (written to ``winner``); the other pixels' candidates are returned for the
    exact fetch (:func:`prefer_sampled`).

    Args:
        winner, pair_pixel, pair_item: as :func:`nearest_items` returns them.
        out: ``(N, 4, h, w)`` the items' kernel outputs.
        quality: ``(M, H, W)`` the face quality images; ``rows`` ``(N,)`` each item's.
        scale, shift: as :func:`candidate_points`.
        margin: the lead that settles a pixel.

    Returns:
        ``keep (P,)`` bool: the candidates of the pixels left open.
    """
    flat = winner.reshape(-1)
    height, width = quality.shape[1], quality.shape[2]
    total = pair_pixel.shape[0]
    keep = np.zeros(total, dtype=np.bool_)
    estimate = np.empty(total)
    # Unsigned indices (engines._numba.index): numba wraps a signed computed index (a
    # negative one counts from the end) at every access, and a signed division of the
    # pixel index takes sign fix-ups; every index here is non-negative.
    pixels, view_w = _index(out.shape[2] * out.shape[3]), _index(out.shape[3])
    for p in range(total):
        q = _index(pair_pixel[p]) % pixels
        r = q // view_w
        c = q - r * view_w
        n = _index(pair_item[p])
        gx = float(out[n, 0, r, c] * scale[0] - shift[0])
        gy = float(out[n, 1, r, c] * scale[1] - shift[0])
        # clamped in an order that takes a NaN to 0 (a candidate is a drawn pixel, whose
        # coords are finite, but an unsigned index must never come from a NaN)
        x = min(width - 1.0, max(0.0, (gx + 1.0) * (width / 2.0) - 0.5))
        y = min(height - 1.0, max(0.0, (gy + 1.0) * (height / 2.0) - 0.5))
        x0, y0 = int(x), int(y)  # x, y >= 0: the truncation is the floor
        fx, fy = x - x0, y - y0
        image = _index(rows[n])
        left, right = _index(x0), _index(min(x0 + 1, width - 1))
        top, bottom = _index(y0), _index(min(y0 + 1, height - 1))
        estimate[p] = ((quality[image, top, left] * (1.0 - fx)
                        + quality[image, top, right] * fx) * (1.0 - fy)
                       + (quality[image, bottom, left] * (1.0 - fx)
                          + quality[image, bottom, right] * fx) * fy)
    k = 0
    while k < total:
        first = k
        best = k
        k += 1
        while k < total and pair_pixel[k] == pair_pixel[first]:
            if estimate[k] > estimate[best]:
                best = k
            k += 1
        clear = True
        for p in range(first, k):
            if p != best and estimate[p] >= estimate[best] - margin:
                clear = False
        if clear:
            flat[pair_pixel[first]] = pair_item[best]
        else:
            for p in range(first, k):
                keep[p] = True
    return keep
