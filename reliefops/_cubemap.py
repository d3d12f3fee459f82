"""Cube maps: direction <-> face lookup, seamless bilinear sampling, layouts, reflection.

Convention:
    Faces are ``(B, 6, C, S, S)`` in OpenGL order ``+X, -X, +Y, -Y, +Z, -Z`` (face index
    0..5) with OpenGL's per-face orientation (OpenGL 4.6 specification, table 8.19; 3.19 in
    the 2.x/3.x specifications).  A direction ``r = (rx, ry, rz)`` selects the face of its
    major (largest-magnitude) component ``ma`` and the face coordinates

    ====  =====  =====  ====
    face   sc     tc     ma
    ====  =====  =====  ====
    +X    -rz    -ry    rx
    -X    +rz    -ry    rx
    +Y    +rx    +rz    ry
    -Y    +rx    -rz    ry
    +Z    +rx    -ry    rz
    -Z    -rx    -ry    rz
    ====  =====  =====  ====

    ``s = (sc / |ma| + 1) / 2``, ``t = (tc / |ma| + 1) / 2``, both in ``[0, 1]``.  ``s`` runs
    along a face's columns and ``t`` along its rows: ``t = 0`` is row 0 (the top row of the
    stored image).  Texel ``(row i, col j)`` of a face has its centre at
    ``(s, t) = ((j + 0.5) / S, (i + 0.5) / S)``.  Ties between equal-magnitude components
    (cube edges and corners) go to x before y before z; sampling is seamless there, so the
    choice never shows.  Only the direction matters: ``r`` need not be unit length.

    Lat-long maps ``(B, C, Hl, Wl)`` (usually ``Wl = 2 Hl``) follow OpenImageIO's y-up
    convention (``TextureSystem.environment``): ``s = atan2(-rx, rz) / (2 pi) + 0.5``,
    ``t = 0.5 - atan2(ry, hypot(rz, rx)) / pi``; so the image centre looks along ``+z``,
    ``s = 0.25`` along ``+x``, ``s = 0.75`` along ``-x``, the top row is ``+y``.  Pixel
    ``(row i, col j)`` has its centre at ``(s, t) = ((j + 0.5) / Wl, (i + 0.5) / Hl)``;
    lookups wrap around in ``s`` and clamp in ``t``.  (OpenEXR files flagged
    ``envmap = latlong`` put the edge pixels' centres on the borders instead; convert such
    files at the I/O boundary.)

Reflection follows GLSL: ``reflect(I, N) = I - 2 (N . I) N``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
import torch.nn.functional as F

from reliefops import _validation as V
from reliefops._cache import TensorCache

__all__ = [
    "cube_atlas",
    "FACE_NAMES",
    "FACE_BASIS",
    "check_faces",
    "check_directions",
    "direction_to_face",
    "face_to_direction",
    "face_directions",
    "pad_faces",
    "sample_cubemap",
    "direction_to_latlong",
    "latlong_to_direction",
    "sample_latlong",
    "latlong_to_cubemap",
    "cubemap_to_latlong",
    "cubemap_to_cross",
    "cross_to_cubemap",
    "split_faces",
    "stack_faces",
    "reflect",
    "environment_rotation",
    "rotate_cubemap",
]

FACE_NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")

# direction = FACE_BASIS[face] @ (sc, tc, 1): the inverse of the major-axis table above
# (rows are x, y, z; columns the coefficients of sc, tc and the constant major component).
# The one copy of the cube's face table: reliefops.objects lays its faces out by it too.
FACE_BASIS = (
    ((0, 0, 1), (0, -1, 0), (-1, 0, 0)),   # +X: ( 1, -tc, -sc)
    ((0, 0, -1), (0, -1, 0), (1, 0, 0)),   # -X: (-1, -tc,  sc)
    ((1, 0, 0), (0, 0, 1), (0, 1, 0)),     # +Y: (sc,   1,  tc)
    ((1, 0, 0), (0, 0, -1), (0, -1, 0)),   # -Y: (sc,  -1, -tc)
    ((1, 0, 0), (0, -1, 0), (0, 0, 1)),    # +Z: (sc, -tc,   1)
    ((-1, 0, 0), (0, -1, 0), (0, 0, -1)),  # -Z: (-sc, -tc, -1)
)

# Cross layouts: (row, column) of each face in units of S, and whether it is stored rotated
# by 180 degrees.  With OpenGL's face orientation these layouts are seamless: every shared
# edge of the cube is a shared edge of the picture.
_CROSS = {
    "horizontal": ((3, 4), ((1, 2, False), (1, 0, False), (0, 1, False), (2, 1, False),
                            (1, 1, False), (1, 3, False))),
    "vertical": ((4, 3), ((1, 2, False), (1, 0, False), (0, 1, False), (2, 1, False),
                          (1, 1, False), (3, 1, True))),
}


# -- validation ----------------------------------------------------------------------------

def check_faces(op: str, arg: str, faces: object) -> torch.Tensor:
    """Validate cube-map faces: a float ``(B, 6, C, S, S)`` tensor with square faces.

    Args:
        op: the calling op's name (for the message).
        arg: the argument's name.
        faces: the value to check.

    Returns:
        ``faces`` unchanged.

    Raises:
        ReliefTypeError: not a tensor, or an integer dtype.
        ReliefValueError: wrong rank, not 6 faces, non-square or empty faces.

    Example:
        >>> check_faces("demo", "faces", torch.zeros(1, 6, 3, 4, 4)).shape
        torch.Size([1, 6, 3, 4, 4])
    """
    faces = V.check_tensor(op, arg, faces)
    if faces.ndim != 5:
        fix = "add a batch dimension with faces[None]" if faces.ndim == 4 else (
            "stack six (B, C, S, S) face images with reliefops.ops.cubemap.stack_faces")
        V.fail(op, arg, "a 5-D tensor of shape (B, 6, C, S, S) (faces +X, -X, +Y, -Y, +Z, -Z)",
               f"shape {tuple(faces.shape)}", fix)
    if faces.shape[1] != 6:
        V.fail(op, arg, "of shape (B, 6, C, S, S) with 6 faces in the order +X, -X, +Y, -Y, +Z, -Z",
               f"shape {tuple(faces.shape)}")
    if faces.shape[-1] != faces.shape[-2]:
        V.fail(op, arg, "made of square faces (S x S)", f"faces of {faces.shape[-2]} x "
               f"{faces.shape[-1]} texels (shape {tuple(faces.shape)})",
               "resample the faces to a common square size")
    if faces.shape[-1] < 1 or faces.shape[2] < 1 or faces.shape[0] < 1:
        V.fail(op, arg, "non-empty (B, C, S >= 1)", f"shape {tuple(faces.shape)}")
    V.check_float_image(op, arg, faces)
    return faces


def check_directions(op: str, arg: str, directions: object) -> torch.Tensor:
    """Validate a ``(B, 3, ...)`` float tensor of directions (channel dim 1 holds x, y, z)."""
    directions = V.check_tensor(op, arg, directions)
    if directions.ndim < 2 or directions.shape[1] != 3:
        V.fail(op, arg, "of shape (B, 3, ...) (x, y, z in dim 1)",
               f"shape {tuple(directions.shape)}",
               "move the xyz axis to dim 1, e.g. d.permute(0, 3, 1, 2) for (B, h, w, 3)")
    V.check_float_image(op, arg, directions)
    return directions


# -- direction <-> face ----------------------------------------------------------------------

def _major_axis(directions: torch.Tensor):
    """Face index (as a float), sc, tc and |ma| of ``(B, 3, ...)`` directions.

    Ties go to x, then y, then z.  The table is evaluated with 0/1 selectors and products
    rather than ``torch.where`` chains or a dim-1 ``argmax`` (both far slower on CPU):
    with ``m`` the signed major component and ``sgn = sign(m)``, the table reads
    ``sc = -sgn rz | rx | sgn rx`` and ``tc = -ry | sgn rz | -ry`` for x-, y-, z-major.
    """
    x, y, z = directions.unbind(1)
    ax, ay, az = x.abs(), y.abs(), z.abs()
    dtype = directions.dtype
    pick_x = ((ax >= ay) & (ax >= az)).to(dtype)
    pick_y = ((ay > ax) & (ay >= az)).to(dtype)
    pick_z = 1 - pick_x - pick_y
    major = pick_x * x + pick_y * y + pick_z * z
    sgn = torch.sign(major)
    face = 2 * pick_y + 4 * pick_z + (major < 0).to(dtype)
    sc = sgn * (pick_z * x - pick_x * z) + pick_y * x
    tc = pick_y * sgn * z - (1 - pick_y) * y
    return face, sc, tc, major.abs()


def direction_to_face(directions: torch.Tensor):
    """Which face, and where on it, each direction hits (OpenGL's major-axis table).

    Args:
        directions: ``(B, 3, ...)`` world directions, any length (only the direction counts).

    Returns:
        ``(face, s, t)``: ``face`` ``(B, ...)`` int64 in ``0..5`` (+X, -X, +Y, -Y, +Z, -Z);
        ``s``, ``t`` ``(B, ...)`` in ``[0, 1]`` with the dtype of ``directions``.

    Convention:
        See the module docstring: ``s = (sc / |ma| + 1) / 2``, ``t = (tc / |ma| + 1) / 2``;
        ``t = 0`` is row 0 of the face; ties go to x, then y, then z.  A zero direction gives
        face 0 (+X) at ``s = t = 0.5`` (callers mask it: :func:`sample_cubemap` returns 0).

    Example:
        >>> face, s, t = direction_to_face(torch.tensor([[0.0, 0.0, 2.0]]))
        >>> int(face), float(s), float(t)
        (4, 0.5, 0.5)
    """
    directions = check_directions("direction_to_face", "directions", directions)
    face, sc, tc, ma = _major_axis(directions)
    ma = torch.where(ma > 0, ma, torch.ones_like(ma))
    return face.long(), 0.5 * (sc / ma + 1), 0.5 * (tc / ma + 1)


def face_to_direction(face, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The direction through point ``(s, t)`` of cube face ``face`` (inverse of
    :func:`direction_to_face`).

    Args:
        face: int or int64 tensor of face indices ``0..5``, broadcastable with ``s``, ``t``.
        s: float tensor of face coordinates (columns), ``0..1`` on the face.
        t: float tensor of face coordinates (rows, ``t = 0`` is row 0).

    Returns:
        ``(B, 3, ...)`` un-normalised directions whose major component is exactly ``+-1``
        (a point on the cube ``[-1, 1]^3``), for inputs broadcasting to ``(B, ...)``; a
        0-d input gives ``(3,)``.  ``(s, t)`` outside ``[0, 1]`` continue the face's plane.

    Example:
        >>> face_to_direction(0, torch.tensor([0.5]), torch.tensor([0.5]))
        tensor([[1., 0., 0.]])
    """
    s = V.check_tensor("face_to_direction", "s", s)
    t = V.check_tensor("face_to_direction", "t", t)
    V.check_float_image("face_to_direction", "s", s)
    face = torch.as_tensor(face, device=s.device)
    if face.is_floating_point() or face.dtype == torch.bool:
        V.fail("face_to_direction", "face", "an integer face index 0..5 (or int64 tensor)",
               f"dtype {face.dtype}", kind=V.ReliefTypeError)
    if face.numel() and (int(face.min()) < 0 or int(face.max()) > 5):
        V.fail("face_to_direction", "face", "in 0..5 (+X, -X, +Y, -Y, +Z, -Z)",
               f"values in [{int(face.min())}, {int(face.max())}]")
    face, s, t = torch.broadcast_tensors(face.long(), s, t.to(s.dtype))
    basis = torch.tensor(FACE_BASIS, dtype=s.dtype, device=s.device)[face]  # (..., 3, 3)
    coeff = torch.stack([2 * s - 1, 2 * t - 1, torch.ones_like(s)], dim=-1)  # (..., 3)
    directions = (basis * coeff[..., None, :]).sum(-1)                        # (..., 3)
    if directions.ndim == 1:
        return directions
    return directions.movedim(-1, 1)


def face_directions(size: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Directions through the texel centres of all six faces of an ``S = size`` cube map.

    Returns:
        ``(6, 3, S, S)``; ``[k, :, i, j]`` points through texel ``(row i, col j)`` of face
        ``k`` (major component ``+-1``, not normalised).

    Example:
        >>> face_directions(1)[4, :, 0, 0]
        tensor([0., 0., 1.])
    """
    if int(size) < 1:
        V.fail("face_directions", "size", "a positive int", repr(size))
    size = int(size)
    centres = (torch.arange(size, dtype=torch.float64, device=device) + 0.5) / size
    t, s = torch.meshgrid(centres, centres, indexing="ij")
    faces = torch.arange(6, device=device).view(6, 1, 1)
    return face_to_direction(faces, s[None], t[None]).to(dtype)


# -- seamless sampling ------------------------------------------------------------------------

def _face_coords_on(face: torch.Tensor, directions: torch.Tensor):
    """``(s, t)`` of ``directions`` (..., 3) projected onto the given faces (no argmax)."""
    basis = torch.tensor(FACE_BASIS, dtype=directions.dtype)[face]  # (..., 3, 3)
    # basis is orthogonal with +-1 entries: its transpose inverts it.
    coeff = (basis.transpose(-1, -2) * directions[..., None, :]).sum(-1)  # (sc, tc, ma)
    return 0.5 * (coeff[..., 0] / coeff[..., 2] + 1), 0.5 * (coeff[..., 1] / coeff[..., 2] + 1)


@lru_cache(maxsize=16)
def _padding_indices(size: int):
    """Gather indices building the one-texel ring around every face from its neighbours.

    Returns ``(ring, corners)``: ``ring`` ``(6, S + 2, S + 2)`` int64 indices into the
    flattened ``(6 * S * S)`` faces (interior texels map to themselves, ring texels to the
    neighbour face's texel just across the edge; the four corner entries are placeholders),
    and ``corners`` ``(6, 4, 3)``: for each padded corner the three texels meeting at that
    cube corner (the face's own corner texel and its two ring neighbours), to be averaged.
    Computed in float64 from the face table, so no orientation is written by hand.
    """
    S = size
    P = S + 2
    idx = torch.empty(6, P, P, dtype=torch.long)
    rows = torch.arange(S)
    idx[:, 1:-1, 1:-1] = (torch.arange(6).view(6, 1, 1) * S * S + rows.view(1, S, 1) * S
                          + rows.view(1, 1, S))
    centre = (rows.double() + 0.5) / S
    # The four edges: (slice into the padded face, s on the edge, t on the edge).
    edges = []
    for name in ("left", "right", "top", "bottom"):
        if name in ("left", "right"):
            s_edge = torch.full((S,), 0.0 if name == "left" else 1.0, dtype=torch.float64)
            t_edge = centre
            s_out = s_edge + (-0.5 if name == "left" else 0.5) / S
            t_out = t_edge
        else:
            s_edge = centre
            t_edge = torch.full((S,), 0.0 if name == "top" else 1.0, dtype=torch.float64)
            s_out = s_edge
            t_out = t_edge + (-0.5 if name == "top" else 0.5) / S
        edges.append((name, s_edge, t_edge, s_out, t_out))
    for face in range(6):
        for name, s_edge, t_edge, s_out, t_out in edges:
            f = torch.full((S,), face, dtype=torch.long)
            # The neighbour face: where a point half a texel beyond the edge lands (its major
            # axis is unambiguous there); the texel: the edge point projected onto that face.
            beyond = face_to_direction(f, s_out, t_out)            # (S, 3)
            neighbour, _, _ = direction_to_face(beyond)
            on_edge = face_to_direction(f, s_edge, t_edge)         # (S, 3)
            s_n, t_n = _face_coords_on(neighbour, on_edge)
            col = (s_n * S).floor().long().clamp(0, S - 1)
            row = (t_n * S).floor().long().clamp(0, S - 1)
            flat = neighbour * S * S + row * S + col
            if name == "left":
                idx[face, 1:-1, 0] = flat
            elif name == "right":
                idx[face, 1:-1, -1] = flat
            elif name == "top":
                idx[face, 0, 1:-1] = flat
            else:
                idx[face, -1, 1:-1] = flat
    # Padded corner (py, px) averages the own corner texel (cy, cx) and the two ring texels
    # beside it: the three texels that meet at that corner of the cube.
    corners = torch.empty(6, 4, 3, dtype=torch.long)
    for k, (py, px, cy, cx) in enumerate(((0, 0, 1, 1), (0, P - 1, 1, P - 2),
                                          (P - 1, 0, P - 2, 1), (P - 1, P - 1, P - 2, P - 2))):
        corners[:, k, 0] = idx[:, cy, cx]
        corners[:, k, 1] = idx[:, py, cx]
        corners[:, k, 2] = idx[:, cy, px]
        idx[:, py, px] = idx[:, cy, cx]  # placeholder, overwritten by the average
    return idx, corners


def pad_faces(faces: torch.Tensor) -> torch.Tensor:
    """Every face grown by a one-texel ring taken from its neighbours on the cube.

    Args:
        faces: ``(B, 6, C, S, S)``.

    Returns:
        ``(B, 6, C, S + 2, S + 2)``: texel ``(i + 1, j + 1)`` is the face's texel ``(i, j)``;
        the ring holds the neighbouring faces' texels just across each edge; each corner of
        the ring is the mean of the three texels that meet at that cube corner.  Bilinear
        interpolation inside a padded face is then continuous across every cube edge and
        corner (the same texels and weights are used on both sides).

    Example:
        >>> pad_faces(torch.rand(1, 6, 3, 4, 4)).shape
        torch.Size([1, 6, 3, 6, 6])
    """
    faces = check_faces("pad_faces", "faces", faces)
    B, _, C, S, _ = faces.shape
    ring, corners = _padding_indices(S)
    ring, corners = ring.to(faces.device), corners.to(faces.device)
    flat = faces.permute(0, 2, 1, 3, 4).reshape(B, C, 6 * S * S)
    padded = flat[:, :, ring.reshape(-1)].reshape(B, C, 6, S + 2, S + 2)
    corner_values = flat[:, :, corners.reshape(-1)].reshape(B, C, 6, 4, 3).mean(-1)
    P = S + 2
    face_idx = torch.arange(6, device=faces.device).repeat_interleave(4)
    py = torch.tensor([0, 0, P - 1, P - 1] * 6, device=faces.device)
    px = torch.tensor([0, P - 1, 0, P - 1] * 6, device=faces.device)
    padded = _put_corners(padded, face_idx, py, px, corner_values.reshape(B, C, 24))
    return padded.permute(0, 2, 1, 3, 4)


def _put_corners(padded, face_idx, py, px, values):
    """Out-of-place write of the 24 corner texels (keeps autograd through both sources)."""
    B, C = padded.shape[:2]
    flat = padded.reshape(B, C, -1)
    P = padded.shape[-1]
    where = face_idx * P * P + py * P + px
    return flat.index_copy(2, where, values).reshape(padded.shape)


def sample_cubemap(faces: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Bilinear, seamless lookup of a cube map along world directions.

    Args:
        faces: ``(B, 6, C, S, S)`` cube map (see the module docstring for the layout).
        directions: ``(B, 3, ...)`` directions, any length; batch 1 broadcasts against N.

    Returns:
        ``(B, C, ...)`` colours, dtype and device of ``faces``.

    Convention:
        Each direction is projected to ``(face, s, t)`` by the major-axis table; the face
        texel coordinates are ``(s S - 0.5, t S - 0.5)`` (texel centres at integers), and the
        colour is the bilinear interpolation of the four nearest texels of the face padded
        with a one-texel ring from its neighbours (:func:`pad_faces`), so the lookup is
        continuous across face edges and corners.  No mip-mapping (point footprint).

    Edge cases:
        Zero-length or non-finite directions give colour 0 and no gradient (no NaN).
        Gradients flow to ``faces`` and to ``directions``.

    Example:
        >>> faces = torch.rand(1, 6, 3, 8, 8)
        >>> sample_cubemap(faces, torch.randn(1, 3, 4, 5)).shape
        torch.Size([1, 3, 4, 5])
    """
    op = "sample_cubemap"
    faces = check_faces(op, "faces", faces)
    directions = check_directions(op, "directions", directions)
    batch = V.check_batch(op, {"faces": faces.shape[0], "directions": directions.shape[0]})
    _, _, C, S, _ = faces.shape
    rest = tuple(directions.shape[2:])
    directions = directions.to(faces.dtype)
    # A sum is non-finite iff a component is (or it overflows): one fast reduction.
    finite = torch.isfinite(directions.sum(1))
    face, sc, tc, ma = _major_axis(torch.nan_to_num(directions, nan=0.0, posinf=0.0,
                                                    neginf=0.0))
    valid = (finite & (ma > 0)).to(faces.dtype)
    inverse = valid / (ma + (1 - valid))  # 1 / |ma|, and 0 (no gradient) where invalid
    P = S + 2
    # Faces stacked vertically into one (6P x P) atlas of padded faces: grid_sample's
    # normalised coordinates of (face, s, t) are gx = sc/|ma| S/P and
    # gy = face/3 + tc/|ma| S/(6P) - 5/6 (texel j of a face is padded pixel j + 1).
    atlas = cube_atlas(faces)
    grid = faces.new_empty(directions.shape[0], *rest, 2)
    grid[..., 0] = sc * inverse * (S / P)
    grid[..., 1] = face * (1.0 / 3.0) + tc * inverse * (S / (6.0 * P)) - 5.0 / 6.0
    out = _sample_broadcast(atlas, grid, batch).reshape(batch, C, *rest)
    return out * V.broadcast_batch(valid, batch).reshape(batch, 1, *rest)


def _sample_broadcast(image: torch.Tensor, grid: torch.Tensor, batch: int) -> torch.Tensor:
    """Bilinear, border-padded ``grid_sample`` of ``image`` ``(Bi, C, Hi, Wi)`` at the
    normalised points ``grid`` ``(Bg, ..., 2)``, batches 1 or ``batch``; returns
    ``(batch, C, N)`` with ``N`` the points per item.  One image and many point sets (one
    environment, many views) folds the batch into the points: no copies of the image."""
    channels = image.shape[1]
    grid = grid.reshape(grid.shape[0], -1, 1, 2)
    if image.shape[0] == 1 and batch > 1:
        grid = grid.reshape(1, -1, 1, 2)
    elif grid.shape[0] != batch:
        grid = grid.expand(batch, -1, -1, -1)
    if image.shape[0] != grid.shape[0]:
        image = image.expand(grid.shape[0], -1, -1, -1)
    out = F.grid_sample(image, grid, mode="bilinear", padding_mode="border",
                        align_corners=False)  # (b, C, N, 1)
    if out.shape[0] != batch:
        return out.reshape(channels, batch, -1).transpose(0, 1)
    return out.reshape(batch, channels, -1)


_ATLAS_CACHE = TensorCache(8)


def cube_atlas(faces: torch.Tensor) -> torch.Tensor:
    """The padded faces as one ``(B, C, 6 (S + 2), S + 2)`` atlas.

    Cached per faces tensor (by identity and in-place version counter, through a weak
    reference) when no gradient is needed: a fixed environment sampled by many renders pays
    for the padding once.  With gradients it is rebuilt, so autograd sees the gather.
    """
    if faces.requires_grad and torch.is_grad_enabled():
        return _build_atlas(faces)
    atlas = _ATLAS_CACHE.get(faces)
    if atlas is None:
        atlas = _ATLAS_CACHE.put(faces, _build_atlas(faces.detach()))
    return atlas


def _build_atlas(faces: torch.Tensor) -> torch.Tensor:
    B, _, C, S, _ = faces.shape
    return pad_faces(faces).permute(0, 2, 1, 3, 4).reshape(B, C, 6 * (S + 2), S + 2)


# -- lat-long ---------------------------------------------------------------------------------

def direction_to_latlong(directions: torch.Tensor):
    """OpenImageIO's y-up lat-long coordinates of ``(B, 3, ...)`` directions.

    Returns:
        ``(s, t)``, each ``(B, ...)``: ``s = atan2(-x, z) / (2 pi) + 0.5`` in ``[0, 1]``,
        ``t = 0.5 - atan2(y, hypot(z, x)) / pi`` in ``[0, 1]`` (``t = 0`` looks up, ``+y``).
        A zero direction gives ``(0.5, 0.5)``.

    Example:
        >>> s, t = direction_to_latlong(torch.tensor([[1.0, 0.0, 0.0]]))
        >>> round(float(s), 6), round(float(t), 6)
        (0.25, 0.5)
    """
    directions = check_directions("direction_to_latlong", "directions", directions)
    x, y, z = directions.unbind(1)
    s = torch.atan2(-x, z) / (2 * math.pi) + 0.5
    t = 0.5 - torch.atan2(y, torch.hypot(z, x)) / math.pi
    return s, t


def latlong_to_direction(s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Unit directions ``(B, 3, ...)`` at lat-long coordinates ``(s, t)`` ``(B, ...)``
    (inverse of :func:`direction_to_latlong`): with ``phi = 2 pi (s - 0.5)`` and
    ``theta = pi (0.5 - t)`` the elevation, ``r = (-cos theta sin phi, sin theta,
    cos theta cos phi)``.

    Example:
        >>> r = latlong_to_direction(torch.tensor([0.5, 0.25]), torch.tensor([0.5, 0.5]))
        >>> torch.allclose(r, torch.tensor([[0., 0., 1.], [1., 0., 0.]]), atol=1e-6)
        True
    """
    phi = (s - 0.5) * (2 * math.pi)
    theta = (0.5 - t) * math.pi
    cos_theta = torch.cos(theta)
    return torch.stack([-cos_theta * torch.sin(phi), torch.sin(theta),
                        cos_theta * torch.cos(phi)], dim=1)


def sample_latlong(image: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of a lat-long map along directions (as OpenImageIO's
    ``TextureSystem.environment`` with bilinear interpolation and no mip-mapping).

    Args:
        image: ``(B, C, Hl, Wl)`` lat-long map (y-up, see the module docstring).
        directions: ``(B, 3, ...)`` directions, any length; batch 1 broadcasts.

    Returns:
        ``(B, C, ...)``.  Wraps around in ``s`` (longitude), clamps in ``t`` (latitude).
        Within one texel of a pole (``t Hl < 1`` or ``t Hl > Hl - 1``) the colour fades to
        the mean of the edge row with weight ``(1 - texels from the edge)^2``, exactly as
        OpenImageIO's ``fade_to_pole``, so the pole has one colour.  Zero-length directions
        look along ``+z`` (the map's centre).

    Example:
        >>> sample_latlong(torch.rand(1, 3, 8, 16), torch.randn(1, 3, 5)).shape
        torch.Size([1, 3, 5])
    """
    op = "sample_latlong"
    image = V.check_image(op, "image", image)
    directions = check_directions(op, "directions", directions)
    batch = V.check_batch(op, {"image": image.shape[0], "directions": directions.shape[0]})
    _, C, H, W = image.shape
    rest = tuple(directions.shape[2:])
    s, t = direction_to_latlong(directions.to(image.dtype))
    # One wrapped column on each side makes the horizontal lookup periodic; border padding
    # clamps in t.
    wrapped = torch.cat([image[..., -1:], image, image[..., :1]], dim=-1)
    gx = (s * W + 1) * (2.0 / (W + 2)) - 1
    gy = 2 * t - 1
    out = _sample_broadcast(wrapped, torch.stack([gx, gy], dim=-1), batch)
    out = out.reshape(batch, C, *rest)
    # Within a texel of either pole, fade to the mean of the edge row with weight
    # (1 - distance in texels)^2, as OpenImageIO does: without it the lookup at the pole
    # would depend on the longitude (a pinch point).
    rows = t.reshape(batch if t.shape[0] == batch else t.shape[0], 1, *rest) * H
    w_top = (1 - rows).clamp(0, 1) ** 2
    w_bottom = (rows - (H - 1)).clamp(0, 1) ** 2
    shape = (image.shape[0], C) + (1,) * len(rest)
    top = image[..., 0, :].mean(-1).reshape(shape)
    bottom = image[..., -1, :].mean(-1).reshape(shape)
    return (out * (1 - w_top - w_bottom) + w_top * top + w_bottom * bottom)


def latlong_to_cubemap(image: torch.Tensor, face_size: int | None = None,
                       rotation: torch.Tensor | None = None) -> torch.Tensor:
    """Resample a lat-long environment into cube-map faces.

    Args:
        image: ``(B, C, Hl, Wl)`` lat-long map in OpenImageIO's y-up convention.
        face_size: ``S``; default ``max(1, Hl // 2)`` (the same angular resolution at the
            face centres as the map at its equator for ``Wl = 2 Hl``).
        rotation: optional ``(3, 3)`` or ``(Br, 3, 3)`` rotation placing the map in the
            world (``world = R @ map direction``, see :func:`environment_rotation`); the
            map is sampled once along ``R^T d``, with no second resampling.

    Returns:
        ``(B, 6, C, S, S)`` faces; each texel is the bilinear lat-long lookup along the
        direction through its centre (point sampling: downsampling a much finer map aliases;
        blur it first).

    Example:
        >>> latlong_to_cubemap(torch.rand(1, 3, 16, 32)).shape
        torch.Size([1, 6, 3, 8, 8])
    """
    op = "latlong_to_cubemap"
    image = V.check_image(op, "image", image)
    if face_size is None:
        face_size = max(1, image.shape[-2] // 2)
    if isinstance(face_size, bool) or not isinstance(face_size, int) or face_size < 1:
        V.fail(op, "face_size", "a positive int (or None for Hl // 2)", repr(face_size))
    if rotation is not None:
        rotation = V.check_rotation(op, "rotation", rotation)
        V.check_batch(op, {"image": image.shape[0], "rotation": rotation.shape[0]})
    dirs = _environment_directions(face_size, rotation, image.dtype, image.device)
    return sample_latlong(image, dirs).permute(0, 2, 1, 3, 4).contiguous()


def cubemap_to_latlong(faces: torch.Tensor, height: int | None = None) -> torch.Tensor:
    """Resample cube-map faces into a lat-long map ``(B, C, height, 2 height)``.

    Args:
        faces: ``(B, 6, C, S, S)``.
        height: rows of the lat-long map; default ``2 S``.

    Returns:
        ``(B, C, height, 2 height)`` in OpenImageIO's y-up convention; pixel ``(i, j)`` is the
        seamless bilinear cube-map lookup along the direction of its centre.

    Example:
        >>> cubemap_to_latlong(torch.rand(1, 6, 3, 8, 8)).shape
        torch.Size([1, 3, 16, 32])
    """
    op = "cubemap_to_latlong"
    faces = check_faces(op, "faces", faces)
    if height is None:
        height = 2 * faces.shape[-1]
    if isinstance(height, bool) or not isinstance(height, int) or height < 1:
        V.fail(op, "height", "a positive int (or None for 2 S)", repr(height))
    width = 2 * height
    kw = {"dtype": torch.float64, "device": faces.device}
    t = (torch.arange(height, **kw) + 0.5) / height
    s = (torch.arange(width, **kw) + 0.5) / width
    tt, ss = torch.meshgrid(t, s, indexing="ij")
    dirs = latlong_to_direction(ss[None], tt[None]).to(faces.dtype)  # (1, 3, H, W)
    return sample_cubemap(faces, dirs)


# -- layouts ----------------------------------------------------------------------------------

def cubemap_to_cross(faces: torch.Tensor, layout: str = "horizontal",
                     fill: float = 0.0) -> torch.Tensor:
    """Lay the six faces out as a cross image.

    Args:
        faces: ``(B, 6, C, S, S)``.
        layout: ``"horizontal"`` (``(B, C, 3S, 4S)``) or ``"vertical"`` (``(B, C, 4S, 3S)``).
        fill: value of the unused cells.

    Returns:
        The cross.  Horizontal::

                  +Y
              -X  +Z  +X  -Z
                  -Y

        Vertical: the same first three rows and ``-Z`` below ``-Y``, rotated by 180 degrees.
        Faces are stored in their OpenGL orientation, which makes every edge between
        neighbouring cells an edge of the cube (the picture is continuous across it).

    Example:
        >>> cubemap_to_cross(torch.rand(1, 6, 3, 4, 4)).shape
        torch.Size([1, 3, 12, 16])
    """
    op = "cubemap_to_cross"
    faces = check_faces(op, "faces", faces)
    V.check_choice(op, "layout", layout, tuple(_CROSS))
    (rows, cols), cells = _CROSS[layout]
    B, _, C, S, _ = faces.shape
    out = faces.new_full((B, C, rows * S, cols * S), float(fill))
    for k, (r, c, rotated) in enumerate(cells):  # six faces, not pixels
        face = faces[:, k].flip(-1, -2) if rotated else faces[:, k]
        out[:, :, r * S:(r + 1) * S, c * S:(c + 1) * S] = face
    return out


def cross_to_cubemap(image: torch.Tensor, layout: str | None = None) -> torch.Tensor:
    """Cut a cross image into ``(B, 6, C, S, S)`` faces (inverse of :func:`cubemap_to_cross`).

    Args:
        image: ``(B, C, 3S, 4S)`` (horizontal) or ``(B, C, 4S, 3S)`` (vertical).
        layout: ``"horizontal"``, ``"vertical"`` or None to tell from the aspect ratio.

    Example:
        >>> cross_to_cubemap(torch.rand(1, 3, 12, 16)).shape
        torch.Size([1, 6, 3, 4, 4])
    """
    op = "cross_to_cubemap"
    image = V.check_image(op, "image", image)
    H, W = image.shape[-2:]
    if layout is None:
        layout = "horizontal" if 3 * W == 4 * H else "vertical" if 4 * W == 3 * H else None
        if layout is None:
            V.fail(op, "image", "a cross: 3S x 4S (horizontal) or 4S x 3S (vertical) pixels",
                   f"{H} x {W} pixels")
    V.check_choice(op, "layout", layout, tuple(_CROSS))
    (rows, cols), cells = _CROSS[layout]
    if H % rows or W % cols or H // rows != W // cols or H == 0:
        V.fail(op, "image", f"a {layout} cross of {rows}S x {cols}S pixels",
               f"{H} x {W} pixels")
    S = H // rows
    faces = [image[:, :, r * S:(r + 1) * S, c * S:(c + 1) * S] for r, c, _ in cells]
    faces = [f.flip(-1, -2) if cell[2] else f for f, cell in zip(faces, cells, strict=True)]
    return torch.stack(faces, dim=1)


def split_faces(faces: torch.Tensor) -> list[torch.Tensor]:
    """The six faces as separate ``(B, C, S, S)`` images, in the order +X, -X, +Y, -Y, +Z, -Z
    (file names conventionally ``px nx py ny pz nz``)."""
    faces = check_faces("split_faces", "faces", faces)
    return list(faces.unbind(1))


def stack_faces(images) -> torch.Tensor:
    """Six ``(B, C, S, S)`` face images (order +X, -X, +Y, -Y, +Z, -Z) -> ``(B, 6, C, S, S)``.

    Example:
        >>> stack_faces([torch.rand(1, 3, 4, 4)] * 6).shape
        torch.Size([1, 6, 3, 4, 4])
    """
    op = "stack_faces"
    if isinstance(images, torch.Tensor) or len(images) != 6:
        V.fail(op, "images", "a sequence of six (B, C, S, S) face images (+X, -X, +Y, -Y, +Z, -Z)",
               f"{type(images).__name__} of length {len(images)}")
    images = [V.check_image(op, f"images[{k}] ({FACE_NAMES[k]})", im)
              for k, im in enumerate(images)]
    shapes = {tuple(im.shape) for im in images}
    if len(shapes) != 1:
        V.fail(op, "images", "six images of one shape",
               f"shapes {[tuple(im.shape) for im in images]}")
    return check_faces(op, "images", torch.stack(images, dim=1))


# -- reflection -------------------------------------------------------------------------------

def reflect(incident: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """GLSL ``reflect``: ``R = I - 2 (N . I) N`` over dim 1.

    Args:
        incident: ``(B, 3, ...)`` incident directions (from the eye toward the surface).
        normal: ``(B, 3, ...)`` unit normals (as in GLSL, ``N`` must be unit length for a
            true mirror direction); shapes broadcast, batch 1 against N.

    Returns:
        ``(B, 3, ...)``, as long as ``incident``.

    Example:
        >>> reflect(torch.tensor([[1.0, -1.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
        tensor([[1., 1., 0.]])
    """
    incident = check_directions("reflect", "incident", incident)
    normal = check_directions("reflect", "normal", normal)
    V.check_batch("reflect", {"incident": incident.shape[0], "normal": normal.shape[0]})
    return incident - 2 * (normal * incident).sum(1, keepdim=True) * normal


def _rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotation ``(3, 3)`` taking unit ``a`` to unit ``b``; for opposite
    vectors the half turn about ``z`` (about ``x`` when ``a`` lies along ``z``)."""
    cos = float(a @ b)
    if cos < -1 + 1e-12:
        axis = torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype)
        if abs(float(a[2])) > 0.9:
            axis = torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype)
        axis = axis - (axis @ a) * a
        axis = axis / axis.norm()
        return 2 * torch.outer(axis, axis) - torch.eye(3, dtype=a.dtype)
    v = torch.linalg.cross(a, b)
    vx = torch.tensor([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]],
                      dtype=a.dtype)
    return torch.eye(3, dtype=a.dtype) + vx + vx @ vx / (1 + cos)


def environment_rotation(up=(0.0, -1.0, 0.0), yaw_deg: float = 0.0,
                         native_up=(0.0, 1.0, 0.0)) -> torch.Tensor:
    """The rotation that places an environment in the world: ``world = R @ environment``.

    ``R`` is the smallest rotation taking the environment's own up direction
    ``native_up`` to the world direction ``up`` (for opposite directions: the half turn
    about ``z``, so the map's centre keeps looking along ``+z``), followed by a turn of
    ``yaw_deg`` degrees about ``up`` (right-handed: counter-clockwise seen from the tip of
    ``up``).  A lat-long map's up is ``+y`` (its top row); so is a cube map's ``+Y`` face.

    Args:
        up: world direction (any length, not zero) the environment's up should point to.
            The default ``(0, -1, 0)`` matches the OpenCV-style cameras whose image up is
            world ``-y``, so a sky-up lat-long shows its sky at the top of such views.
        yaw_deg: turn about ``up``, degrees.
        native_up: the environment's own up direction; ``(0, 1, 0)`` for files.

    Returns:
        ``(3, 3)`` float64.  Use it with :meth:`reliefops.CubeMap.rotated` or
        :meth:`reliefops.CubeMap.from_latlong`.

    Example:
        >>> R = environment_rotation(up=(0, -1, 0))
        >>> R @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        tensor([ 0., -1.,  0.], dtype=torch.float64)
    """
    op = "environment_rotation"
    vectors = []
    for arg, value in (("up", up), ("native_up", native_up)):
        vector = torch.as_tensor(value, dtype=torch.float64).flatten() if not isinstance(
            value, torch.Tensor) else value.detach().to(torch.float64).flatten().cpu()
        if vector.numel() != 3 or not bool(torch.isfinite(vector).all()) or float(
                vector.norm()) == 0:
            V.fail(op, arg, "a finite non-zero 3-vector", repr(value))
        vectors.append(vector / vector.norm())
    yaw = float(yaw_deg) if isinstance(yaw_deg, (int, float)) and not isinstance(
        yaw_deg, bool) else float("nan")
    if not math.isfinite(yaw):
        V.fail(op, "yaw_deg", "a finite number of degrees", repr(yaw_deg))
    world_up, own_up = vectors
    align = _rotation_between(own_up, world_up)
    # Rodrigues' formula for the turn about world_up.
    k = world_up
    kx = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]],
                      dtype=torch.float64)
    angle = math.radians(yaw)
    turn = torch.eye(3, dtype=torch.float64) + math.sin(angle) * kx + (
        1 - math.cos(angle)) * (kx @ kx)
    return turn @ align


def _environment_directions(face_size: int, rotation: torch.Tensor | None, dtype,
                            device) -> torch.Tensor:
    """Directions in the environment's own frame seen through the world cube's texel
    centres: ``(Br, 3, 6, S, S)`` with ``Br`` the rotations' batch (1 without one)."""
    world = face_directions(face_size, dtype=torch.float64, device=device)  # (6,3,S,S)
    world = world.permute(1, 0, 2, 3)[None]                               # (1,3,6,S,S)
    if rotation is not None:
        # environment = R^T world, per rotation.
        world = torch.einsum("bji,zjfhw->bifhw", rotation.to(torch.float64), world)
    return world.to(dtype)


def rotate_cubemap(faces: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """Resample cube-map faces so the environment turns by ``rotation``.

    The result ``new`` satisfies ``new(d) = faces(R^T d)`` for every world direction
    ``d``: what the environment showed along ``e`` it now shows along ``R e``.

    Args:
        faces: ``(B, 6, C, S, S)``.
        rotation: ``(3, 3)`` or ``(Br, 3, 3)`` rotation (e.g. from
            :func:`environment_rotation`); batch 1 on either side broadcasts.

    Returns:
        ``(B', 6, C, S, S)`` in the faces' dtype; each texel is the seamless bilinear lookup
        along the rotated direction through its centre.  Rotations by multiples of 90
        degrees about an axis move texels exactly.

    Example:
        >>> faces = torch.rand(1, 6, 3, 4, 4)
        >>> quarter = environment_rotation(up=(1, 0, 0))       # +y to +x
        >>> back = rotate_cubemap(rotate_cubemap(faces, quarter), quarter.T)
        >>> bool((back - faces).abs().max() < 1e-5)
        True
    """
    op = "rotate_cubemap"
    faces = check_faces(op, "faces", faces)
    rotation = V.check_rotation(op, "rotation", rotation)
    V.check_batch(op, {"faces": faces.shape[0], "rotation": rotation.shape[0]})
    dirs = _environment_directions(faces.shape[-1], rotation, faces.dtype, faces.device)
    return sample_cubemap(faces, dirs).permute(0, 2, 1, 3, 4).contiguous()
