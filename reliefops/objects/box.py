"""Objects as six relief textures on a box (Oliveira et al. 2000, section 4).

A :class:`ReliefObject` is a box (``center``, ``half_extents``, ``rotation``) with one relief
texture per face. Each face stores the object's surface as seen orthographically from that
face: its displacement is the depth *inward* from the face, as a fraction of the box's full
extent along that axis. :func:`render_object` draws the faces the camera is in front of (at
most three) in ONE batched :func:`reliefops.render` call and z-composites them;
:func:`object_from_sdf` and :func:`object_from_mesh` build the six faces by orthographic depth
rendering.

Convention:
    - Box: ``X_world = center + rotation @ X_local``; the box is ``|X_local| <= half_extents``
      component-wise.
    - Faces are laid out like cube-map faces, in OpenGL order +X, -X, +Y, -Y, +Z, -Z
      (:data:`FACE_NAMES`). Texel ``(u, v)`` of face ``k`` (texels, ``u`` first; texel
      ``(i, j)`` has its centre at ``(j + 0.5, i + 0.5)``) lies on the box surface at
      ``X_local = half_extents * d_k(s, t)`` (component-wise), with ``(s, t) = (u / W, v / H)``
      and ``d_k`` the OpenGL cube-map direction of face ``k`` whose major component is +-1:

      ======  ===========================  ======  ===========================
      face    d_k(s, t), a = 2s-1, b = 2t-1  face    d_k(s, t)
      ======  ===========================  ======  ===========================
      +X      ( 1, -b, -a)                  -X      (-1, -b,  a)
      +Y      ( a,  1,  b)                  -Y      ( a, -1, -b)
      +Z      ( a, -b,  1)                  -Z      (-a, -b, -1)
      ======  ===========================  ======  ===========================

      So a face looks mirrored from outside, as a cube-map face does.
    - The surface point of texel ``(u, v)`` with displacement ``d`` is
      ``X_local = half_extents * d_k(s, t) - d * 2 * half_extents[axis_k] * major_k``: ``d = 0``
      on the face, ``d = 1`` on the opposite face. In :class:`ReliefFrame` terms
      (:func:`face_frames`): ``origin = half * (M - S - T)``, ``u_axis = 2 half * S``,
      ``v_axis = 2 half * T``, ``height = -2 half * M`` (the inward normal times the full
      extent), rotated and translated into the world, with ``d_k = M + a S + b T``.
    - Normal maps of faces (optional) are in each face's tangent frame as everywhere in
      reliefops: x along ``u_axis``, y along ``v_axis``, z along the face's (inward)
      ``height``; so outward-facing surfaces have ``n_z < 0``.
    - Empty texels (``mask`` False) are never drawn nor stretched into; a face without a
      mask is full. An object whose faces are all empty renders empty (depth ``+inf``).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from reliefops import _validation as V
from reliefops._cache import TensorCache
from reliefops.ops.cubemap import FACE_BASIS, FACE_NAMES
from reliefops.ops.depth import zmin_stack
from reliefops.types import (
    Camera,
    CubeMap,
    DirectionalLight,
    PointLight,
    ReliefFrame,
    ReliefTexture,
    RenderResult,
)

__all__ = [
    "FACE_NAMES",
    "ReliefObject",
    "face_axes",
    "face_directions",
    "face_frames",
    "face_points",
    "face_sampling",
    "visible_faces",
    "render_object",
    "object_from_sdf",
    "object_from_mesh",
]

# OpenGL cube-map table (reliefops.ops.cubemap's, the one copy): d_k(s, t) = M_k + a S_k
# + b T_k with a = 2s - 1, b = 2t - 1; S, T and M are the columns of FACE_BASIS[k].
_S_AXIS, _T_AXIS, _MAJOR = (tuple(tuple(row[col] for row in basis) for basis in FACE_BASIS)
                            for col in range(3))
# face k looks along axis k // 2, towards + for even k
_AXIS_OF_FACE = tuple(k // 2 for k in range(6))
_SIGN_OF_FACE = tuple(1 - 2 * (k % 2) for k in range(6))


def face_axes(dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cube-map table as ``(M, S, T)``, each ``(6, 3)``: ``d_k(s, t) = M_k + a S_k + b T_k``
    with ``a = 2 s - 1``, ``b = 2 t - 1`` (OpenGL's major-axis table, inverted).

    Example:
        >>> M, S, T = face_axes()
        >>> (M[0] + S[0] + T[0]).tolist()  # +X face at (s, t) = (1, 1)
        [1.0, -1.0, -1.0]
    """
    return tuple(torch.tensor(x, dtype=dtype, device=device) for x in (_MAJOR, _S_AXIS, _T_AXIS))


def face_directions(s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Cube-map directions ``d_k(s, t)`` of all six faces, major component +-1.

    Args:
        s, t: broadcastable tensors of face coordinates in ``[0, 1]`` (``s`` along a face's
            columns, ``t`` along its rows; ``t = 0`` is row 0).

    Returns:
        ``(6, 3, *shape)`` directions (not normalised), faces in OpenGL order.

    Example:
        >>> face_directions(torch.tensor(0.5), torch.tensor(0.5))[:, :, ...].tolist()[4]
        [0.0, 0.0, 1.0]
    """
    s, t = torch.broadcast_tensors(s, t)
    M, S, T = face_axes(s.dtype, s.device)
    expand = (slice(None), slice(None)) + (None,) * s.ndim
    a, b = (2 * s - 1)[None, None], (2 * t - 1)[None, None]
    return M[expand] + a * S[expand] + b * T[expand]


@dataclass
class ReliefObject:
    """An object as six relief textures on a box.

    Args:
        center: ``(B, 3)`` or ``(3,)`` box centre in the world.
        half_extents: ``(B, 3)`` or ``(3,)`` positive half sizes along the box's local axes.
        rotation: ``(B, 3, 3)`` or ``(3, 3)`` rotation, ``X_world = center + rotation @ X_local``.
        faces: six :class:`ReliefTexture` in order +X, -X, +Y, -Y, +Z, -Z, all of the same
            size ``(H, W)``, channel count and dtype; displacement is the depth inward from the
            face as a fraction of the box's full extent along that axis (module docstring).
            Batches of faces and box are equal or 1.

    Raises:
        ReliefValueError / ReliefTypeError: wrong number or type of faces, faces of different
            sizes, channels or dtypes, non-positive half extents, a non-rotation.

    Example:
        >>> faces = [ReliefTexture(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8))
        ...          for _ in range(6)]
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> obj.face_size, obj.batch
        ((8, 8), 1)
    """

    center: torch.Tensor
    half_extents: torch.Tensor
    rotation: torch.Tensor
    faces: Sequence[ReliefTexture]

    def __post_init__(self) -> None:
        from reliefops.types import _as_tensor

        op = "ReliefObject"
        center = V.check_vec3(op, "center", _as_tensor(self.center))
        half = V.check_vec3(op, "half_extents", _as_tensor(self.half_extents))
        rotation = V.check_mat3(op, "rotation", _as_tensor(self.rotation))
        if bool((half <= 0).any()):
            V.fail(op, "half_extents", "positive in every component", half.tolist())
        rd = rotation.double()
        err = float((rd @ rd.transpose(-1, -2) - torch.eye(3, dtype=torch.float64)).abs().amax())
        if err > 1e-3 or bool((torch.linalg.det(rd) < 0).any()):
            V.fail(op, "rotation", "a rotation matrix (orthonormal, det +1)",
                   f"|R R^T - I| = {err:.3g}, det = {torch.linalg.det(rd).tolist()}")
        faces = self.faces
        if isinstance(faces, ReliefTexture) or not isinstance(faces, Sequence):
            V.fail(op, "faces", "a sequence of six ReliefTexture (+X, -X, +Y, -Y, +Z, -Z)",
                   V._describe(faces), kind=V.ReliefTypeError)
        if len(faces) != 6:
            V.fail(op, "faces", "six ReliefTexture, one per box face (+X, -X, +Y, -Y, +Z, -Z)",
                   f"{len(faces)} face(s)")
        for k, face in enumerate(faces):
            if not isinstance(face, ReliefTexture):
                V.fail(op, f"faces[{k}]", "a ReliefTexture", V._describe(face),
                       kind=V.ReliefTypeError)
        ref = faces[0]
        for k, face in enumerate(faces):
            name = f"faces[{k}] ({FACE_NAMES[k]})"
            if face.size != ref.size:
                V.fail(op, name, f"of size {ref.size} like faces[0] (all six faces share one "
                       "size)", f"size {face.size}", "resample the faces to one size")
            if face.color.shape[1] != ref.color.shape[1]:
                V.fail(op, name, f"with {ref.color.shape[1]} colour channels like faces[0]",
                       f"{face.color.shape[1]} channels")
            if face.dtype != ref.dtype:
                V.fail(op, name, f"of dtype {ref.dtype} like faces[0]", f"dtype {face.dtype}",
                       kind=V.ReliefTypeError)
            if (face.normal is None) != (ref.normal is None):
                V.fail(op, name, "with a normal map if and only if faces[0] has one",
                       "normal=None" if face.normal is None else "a normal map")
            if (face.offset is None) != (ref.offset is None):
                V.fail(op, name, "with vertex offsets if and only if faces[0] has them",
                       "offset=None" if face.offset is None else "vertex offsets")
        sizes = {"center": center.shape[0], "half_extents": half.shape[0],
                 "rotation": rotation.shape[0]}
        sizes.update({f"faces[{k}]": f.batch for k, f in enumerate(faces)})
        V.check_batch(op, sizes)
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "half_extents", half)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "faces", tuple(faces))

    @property
    def batch(self) -> int:
        return max([self.center.shape[0], self.half_extents.shape[0], self.rotation.shape[0]]
                   + [f.batch for f in self.faces])

    @property
    def face_size(self) -> tuple[int, int]:
        """``(H, W)`` of every face."""
        return self.faces[0].size

    @property
    def dtype(self) -> torch.dtype:
        return self.faces[0].dtype

    @property
    def device(self) -> torch.device:
        return self.faces[0].device

    def to(self, *args, **kwargs) -> ReliefObject:
        return ReliefObject(self.center.to(*args, **kwargs), self.half_extents.to(*args, **kwargs),
                            self.rotation.to(*args, **kwargs),
                            [f.to(*args, **kwargs) for f in self.faces])

    def stacked(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """The faces stacked along dim 1: ``color (Bf, 6, C, H, W)``, ``displacement
        (Bf, 6, 1, H, W)``, ``normal (Bf, 6, 3, H, W)`` or None, ``mask (Bf, 6, 1, H, W)``
        (all True for faces without one); ``Bf`` is 1 when every face has batch 1."""
        bf = max(f.batch for f in self.faces)

        def stack(get):
            return torch.stack([V.broadcast_batch(get(f), bf) for f in self.faces], dim=1)

        color = stack(lambda f: f.color)
        disp = stack(lambda f: f.displacement)
        normal = stack(lambda f: f.normal) if self.faces[0].normal is not None else None
        mask = stack(lambda f: f.mask if f.mask is not None
                     else torch.ones_like(f.displacement, dtype=torch.bool))
        return color, disp, normal, mask

    def stacked_offsets(self) -> torch.Tensor | None:
        """The faces' lateral vertex offsets stacked along dim 1, ``(Bf, 6, 2, H, W)``, or
        None when the faces have none."""
        if self.faces[0].offset is None:
            return None
        bf = max(f.batch for f in self.faces)
        return torch.stack([V.broadcast_batch(f.offset, bf) for f in self.faces], dim=1)


def _frame_tensors(obj: ReliefObject) -> tuple[torch.Tensor, ...]:
    """World ``origin, u_axis, v_axis, height`` of the six face frames, each ``(B, 6, 3)``."""
    dtype, device = obj.center.dtype, obj.center.device
    M, S, T = face_axes(dtype, device)
    half = obj.half_extents[:, None, :].to(dtype)  # (B, 1, 3)
    local = (half * (M - S - T), 2 * half * S, 2 * half * T, -2 * half * M)  # (B, 6, 3) each
    rot = obj.rotation.to(dtype)[:, None]  # (B, 1, 3, 3)
    origin, u_axis, v_axis, height = ((rot @ x[..., None])[..., 0] for x in local)
    origin = origin + obj.center[:, None, :]
    batch = obj.batch if obj.batch > 1 else origin.shape[0]
    return tuple(V.broadcast_batch(x, batch) if x.shape[0] != batch else x
                 for x in (origin, u_axis, v_axis, height))


def face_frames(obj: ReliefObject) -> list[ReliefFrame]:
    """The six faces' :class:`ReliefFrame` (each ``(B, 3)``), order +X, -X, +Y, -Y, +Z, -Z.

    ``X(u, v, d) = origin + (u / W) u_axis + (v / H) v_axis + d height`` is the surface point of
    texel ``(u, v)`` with displacement ``d``; ``height`` is the inward normal times the box's
    full extent along the face's axis, so the camera of an outside view is on the *back* side
    of every face it sees (``h < 0`` in :func:`reliefops.ops.prewarp.frame_coordinates`).

    Example:
        >>> faces = [ReliefTexture(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.tensor([1., 2., 3.]), torch.eye(3), faces)
        >>> face_frames(obj)[0].height.tolist()  # +X face: inward = -x, full extent 2
        [[-2.0, 0.0, 0.0]]
    """
    origin, u_axis, v_axis, height = _frame_tensors(obj)
    return [ReliefFrame(origin[:, k], u_axis[:, k], v_axis[:, k], height[:, k]) for k in range(6)]


def face_points(obj: ReliefObject) -> torch.Tensor:
    """World surface point of every texel of every face, ``(B, 6, 3, H, W)``, NaN where empty.

    Example:
        >>> faces = [ReliefTexture(torch.rand(1, 3, 4, 4), torch.zeros(1, 1, 4, 4))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> float(face_points(obj)[0, 0, 0].min())  # +X face, d = 0: on the plane x = 1
        1.0
    """
    origin, u_axis, v_axis, height = (x[..., None, None] for x in _frame_tensors(obj))
    _, disp, _, mask = obj.stacked()
    h, w = obj.face_size
    dtype, device = origin.dtype, origin.device
    s = (torch.arange(w, dtype=dtype, device=device) + 0.5) / w
    t = (torch.arange(h, dtype=dtype, device=device) + 0.5) / h
    pts = (origin + s[None, None, None, None, :] * u_axis + t[None, None, None, :, None] * v_axis
           + disp.to(dtype) * height)
    offset = obj.stacked_offsets()
    if offset is not None:  # rim vertices between texel centres
        offset = offset.to(dtype)
        pts = pts + (offset[:, :, 0:1] / w) * u_axis + (offset[:, :, 1:2] / h) * v_axis
    return torch.where(mask, pts, torch.full_like(pts, float("nan")))


def face_sampling(obj: ReliefObject) -> torch.Tensor:
    """How well each texel samples the surface, ``(Bf, 6, 1, H, W)`` in ``(0, 1]``.

    The cosine between the face's axis and the surface normal estimated from the
    displacement, ``1 / sqrt(1 + |grad z|^2)`` with ``z`` the depth in world units and the
    gradient per world unit across the face (the steepest valid one-sided difference along
    each of ``u`` and ``v``: texels beside a silhouette or a gap count as steep). 1 where the
    surface faces the face squarely, toward 0 at grazing walls, 0 at empty texels.
    :func:`render_object` prefers the best-sampled face where faces agree on the depth.

    Example:
        >>> faces = [ReliefTexture(torch.rand(1, 3, 4, 4), torch.full((1, 1, 4, 4), 0.3))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> float(face_sampling(obj).min())  # flat faces
        1.0
    """
    _, disp, _, mask = obj.stacked()
    dtype = disp.dtype
    half = obj.half_extents.to(dtype)
    axis = torch.tensor(_AXIS_OF_FACE, device=disp.device)
    full = 2 * half[:, axis]  # (Bh, 6)
    z = disp * full[:, :, None, None, None]
    _, S, T = face_axes(dtype, disp.device)
    h, w = obj.face_size
    du = (2 * (half[:, None, :] * S).norm(dim=-1) / w)[:, :, None, None, None]
    dv = (2 * (half[:, None, :] * T).norm(dim=-1) / h)[:, :, None, None, None]
    offset = obj.stacked_offsets()
    if offset is not None:
        # A rim vertex moved onto the silhouette (object_from_sdf) is where the face's ray
        # grazes the surface: the surface is edge-on to the face there (quality 0), and its
        # neighbours are silhouette texels as beside an empty one (the difference to the
        # tangent point says nothing of their own slope).
        mask = mask & (offset == 0).all(dim=2, keepdim=True)

    def steepest(dim: int, spacing: torch.Tensor) -> torch.Tensor:
        n = z.shape[dim] - 1
        slope = (z.narrow(dim, 1, n) - z.narrow(dim, 0, n)).abs() / spacing
        ok = mask.narrow(dim, 1, n) & mask.narrow(dim, 0, n)
        slope = torch.where(ok, slope, torch.zeros_like(slope))
        broken = (mask.narrow(dim, 1, n) ^ mask.narrow(dim, 0, n)).to(dtype)
        pad = [0, 0] * (z.ndim - 1 - dim)
        fwd = torch.nn.functional.pad(slope, pad + [0, 1])
        bwd = torch.nn.functional.pad(slope, pad + [1, 0])
        edge = torch.maximum(torch.nn.functional.pad(broken, pad + [0, 1]),
                             torch.nn.functional.pad(broken, pad + [1, 0]))
        # A texel beside an empty one is a silhouette texel: treat it as a 45-degree slope at
        # least, so a face's ragged rim never beats another face's interior.
        return torch.maximum(torch.maximum(fwd, bwd), edge)

    gu = steepest(4, du)
    gv = steepest(3, dv)
    quality = torch.rsqrt(1 + gu * gu + gv * gv)
    return torch.where(mask, quality, torch.zeros_like(quality))


def _camera_local(obj: ReliefObject, cam: Camera) -> torch.Tensor:
    """``(B, 3)`` camera centres in the box's local frame."""
    batch = V.check_batch("render_object", {"obj": obj.batch, "cam": cam.batch})
    center = V.broadcast_batch(cam.center.to(obj.center.dtype), batch)
    rel = center - V.broadcast_batch(obj.center, batch)
    rot = V.broadcast_batch(obj.rotation.to(obj.center.dtype), batch)
    return (rot.transpose(-1, -2) @ rel[..., None])[..., 0]


def visible_faces(obj: ReliefObject, cam: Camera) -> torch.Tensor:
    """``(B, 6)`` bool: True for the faces whose plane the camera is strictly in front of
    (outside the box beyond that face); at most three per camera, none for a camera inside
    or on the box.

    Example:
        >>> faces = [ReliefTexture(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> K = torch.tensor([[50., 0, 31.5], [0, 50., 31.5], [0, 0, 1]])
        >>> cam = Camera.look_at([4., 3., 0.], [0., 0, 0], [0., 0, 1], K, (64, 64))
        >>> visible_faces(obj, cam).tolist()
        [[True, False, True, False, False, False]]
    """
    local = _camera_local(obj, cam)
    half = V.broadcast_batch(obj.half_extents, local.shape[0]).to(local.dtype)
    axis = torch.tensor(_AXIS_OF_FACE, device=local.device)
    sign = torch.tensor(_SIGN_OF_FACE, dtype=local.dtype, device=local.device)
    return sign * local[:, axis] > half[:, axis]


def _camera_heights(obj: ReliefObject, cam: Camera) -> torch.Tensor:
    """``(B, 6)`` each camera's height in each face's (inward) frame, in units of the box's
    full extent along the face's axis: ``< 0`` outside the face's plane (a face it is in
    front of), ``(0, 1)`` between that plane and the opposite one, ``> 1`` beyond the
    opposite plane."""
    local = _camera_local(obj, cam)
    half = V.broadcast_batch(obj.half_extents, local.shape[0]).to(local.dtype)
    axis = torch.tensor(_AXIS_OF_FACE, device=local.device)
    sign = torch.tensor(_SIGN_OF_FACE, dtype=local.dtype, device=local.device)
    return (half[:, axis] - sign * local[:, axis]) / (2 * half[:, axis])


def _texel_normals(points: torch.Tensor, height: torch.Tensor) -> torch.Tensor:
    """Outward unit normals ``(B, 6, 3, H, W)`` of every face's height field, from central
    differences of its surface points ``(B, 6, 3, H, W)`` (NaN where empty); one-sided
    beside an empty texel, NaN where a texel has no valid neighbour along u or v.
    ``height``: ``(B, 6, 3)`` the faces' inward height vectors."""

    def derivative(dim: int) -> torch.Tensor:
        pad = [0, 0] * (points.ndim - 1 - dim)
        nan = float("nan")
        fwd = torch.nn.functional.pad(points.narrow(dim, 1, points.shape[dim] - 1)
                                      - points.narrow(dim, 0, points.shape[dim] - 1),
                                      pad + [0, 1], value=nan)
        bwd = torch.nn.functional.pad(points.narrow(dim, 1, points.shape[dim] - 1)
                                      - points.narrow(dim, 0, points.shape[dim] - 1),
                                      pad + [1, 0], value=nan)
        both = 0.5 * (fwd + bwd)
        one = torch.where(torch.isnan(fwd), bwd, fwd)
        return torch.where(torch.isnan(both), one, both)

    normal = torch.cross(derivative(4), derivative(3), dim=2)
    normal = normal / normal.norm(dim=2, keepdim=True).clamp_min(1e-300)
    # Outward: against the face's inward height (the surface faces the face that sees it).
    inward = (height[..., None, None] * normal).sum(2, keepdim=True)
    return torch.where(inward > 0, -normal, normal)


def _faces_holding(obj: ReliefObject, points: torch.Tensor, quality: torch.Tensor,
                   min_quality: float) -> torch.Tensor:
    """``(Bf, 6, 6, H, W)`` bool: whether face ``j`` also holds the surface point of texel
    ``(k, i, j')`` of face ``k`` (dims: object batch, k, j, H, W): the point projects onto a
    valid texel of face ``j`` sampled at least ``min_quality`` (:func:`face_sampling`), and
    nothing face ``j`` sees there lies more than two texels in front of it (the point is the
    first surface face ``j``'s inward ray meets, up to the reconstruction of steep slopes).
    The diagonal (``j = k``) is False."""
    _, disp, _, mask = obj.stacked()
    dtype = points.dtype
    h, w = obj.face_size
    bp = points.shape[0]
    center = V.broadcast_batch(obj.center.to(dtype), bp)
    rot = V.broadcast_batch(obj.rotation.to(dtype), bp)
    half = V.broadcast_batch(obj.half_extents.to(dtype), bp)
    # Box-local points scaled to [-1, 1]^3: (Bp, 6, H, W, 3)
    rel = points.permute(0, 1, 3, 4, 2) - center[:, None, None, None, :]
    local = (rel @ rot[:, None, None]) / half[:, None, None, None, :]
    M, S, T = face_axes(dtype, points.device)
    a = local @ S.T  # (Bp, 6k, H, W, 6j)
    b = local @ T.T
    depth_j = (1 - local @ M.T) / 2
    col = ((a + 1) / 2 * w - 0.5).round().long().clamp(0, w - 1)
    row = ((b + 1) / 2 * h - 0.5).round().long().clamp(0, h - 1)
    disp = V.broadcast_batch(disp, bp)[:, :, 0]  # (Bp, 6j, H, W)
    valid = V.broadcast_batch(mask, bp)[:, :, 0] & (V.broadcast_batch(quality, bp)[:, :, 0]
                                                     >= min_quality)
    flat = (torch.arange(6, device=points.device) * h)[None, None, None, None, :] + row
    flat = flat * w + col  # index into (6j, H, W)
    seen = disp.reshape(bp, 1, -1).expand(-1, 6, -1).gather(
        2, flat.reshape(bp, 6, -1)).reshape(flat.shape)
    ok = valid.reshape(bp, 1, -1).expand(-1, 6, -1).gather(
        2, flat.reshape(bp, 6, -1)).reshape(flat.shape)
    axis = torch.tensor(_AXIS_OF_FACE, device=points.device)
    full = 2 * half[:, axis]  # (Bp, 6j)
    texel = torch.maximum(2 * (half[:, None, :] * S).norm(dim=-1) / w,
                          2 * (half[:, None, :] * T).norm(dim=-1) / h)  # (Bp, 6j)
    slack = (2 * texel / full)[:, None, None, None, :]
    inside = (a.abs() <= 1) & (b.abs() <= 1)
    holds = ok & inside & (seen >= depth_j - slack) & torch.isfinite(depth_j)
    holds = holds & ~torch.eye(6, dtype=torch.bool, device=points.device)[None, :, None, None, :]
    return holds.permute(0, 1, 4, 2, 3)


def chosen_faces(obj: ReliefObject, cam: Camera, method: str = "mesh") -> torch.Tensor:
    """``(B, 6)`` bool: the faces :func:`render_object` draws for each camera.

    Every face the camera is in front of (:func:`visible_faces`), and every other face that
    holds surface the camera can see and those faces do not: a valid texel whose outward
    normal (estimated from the displacement) faces the camera and whose point no chosen
    front face holds with a sampling quality of at least ``_HOLD_QUALITY``
    (:func:`face_sampling`; a torus's inner wall below its equator, seen through the hole
    from above, is held only by the bottom face). Extra faces are drawn by ``"mesh"`` only
    (from inside their relief volume, or with ``cull="front"`` from beyond the opposite
    plane); the other methods draw the faces in front.

    The part that depends on the object alone (surface points, normals, which faces hold
    which texels) is computed once per object and cached (:func:`_face_choice_data`); per
    camera only the facing test runs.
    """
    front = visible_faces(obj, cam)
    batch = front.shape[0]
    if method != "mesh":
        # The pre-warp and the splat need the camera outside the relief volume, and only
        # the mesh can cull either side; the ray search is left as it was (measured worse
        # with the extra faces).
        return front
    points, normal, offset, sq_norm, holders = _face_choice_data(obj)
    eye = V.broadcast_batch(cam.center.to(points.dtype), batch)  # (B, 3)
    # Facing the camera, and not at a grazing angle (which covers few pixels and is where
    # every face's estimate of the normal is least sure): n . (e - p) > c |e - p|, with the
    # per-texel n . p and |p|^2 precomputed so a camera costs two matrix products. NaN
    # (empty texels) compares False.
    if points.shape[0] == 1:
        ahead = (normal[0] @ eye.T).T - offset  # (B, N)
        dist2 = (eye * eye).sum(-1, keepdim=True) - 2 * (points[0] @ eye.T).T + sq_norm
    else:
        ahead = (normal @ eye[:, :, None])[..., 0] - offset
        dist2 = (eye * eye).sum(-1, keepdim=True) - 2 * (points @ eye[:, :, None])[..., 0] \
            + sq_norm
    facing = (ahead > 0) & (ahead * ahead > _FACING_COSINE ** 2 * dist2)
    bits = (front.to(torch.uint8) << torch.arange(6, dtype=torch.uint8,
                                                   device=front.device)).sum(1, dtype=torch.uint8)
    covered = (holders & bits[:, None]) != 0  # (B, N)
    needed = (facing & ~covered).reshape(batch, 6, -1).any(dim=2)
    return front | needed


_OBJECT_CACHE = TensorCache(16)


def _cached(obj: ReliefObject, name: str, compute: Callable[[], object]):
    """``compute()`` for ``obj``, cached under ``name`` on the identity and in-place version
    of every tensor of the object's box and faces' geometry (displacements, masks, vertex
    offsets), so a render of a static object pays for it once and an edited or rebuilt
    object misses."""
    parts = [obj.center, obj.half_extents, obj.rotation]
    for face in obj.faces:
        parts += [face.displacement] + ([] if face.mask is None else [face.mask])
        parts += [] if face.offset is None else [face.offset]
    key = (name,) + tuple((id(t), t._version) for t in parts[1:])
    hit = _OBJECT_CACHE.get(parts[0], key)
    if hit is not None and all(ref() is t for ref, t in zip(hit[0], parts[1:], strict=True)):
        return hit[1]
    with torch.no_grad():
        value = compute()
    _OBJECT_CACHE.put(parts[0], (tuple(weakref.ref(t) for t in parts[1:]), value), key)
    return value


def _face_choice_data(obj: ReliefObject) -> tuple[torch.Tensor, ...]:
    """The camera-independent part of :func:`chosen_faces`, over the ``N = 6 H W`` texels of
    the faces in order: world surface points and outward unit normals ``(Bf, N, 3)`` (NaN
    where empty), ``n . p`` and ``|p|^2`` ``(Bf, N)``, and ``(Bf, N)`` uint8 codes whose bit
    ``j`` says that face ``j`` holds the texel's point (:func:`_faces_holding`); cached per
    object (:func:`_cached`)."""
    return _cached(obj, "face_choice", lambda: _compute_face_choice_data(obj))


def _compute_face_choice_data(obj: ReliefObject) -> tuple[torch.Tensor, ...]:
    """:func:`_face_choice_data` uncached."""
    points = face_points(obj)  # (Bf, 6, 3, H, W)
    quality = face_sampling(obj).to(points.dtype)
    normal = _texel_normals(points, _frame_tensors(obj)[3].to(points.dtype))
    offset = obj.stacked_offsets()
    if offset is not None:
        # A rim vertex on the silhouette is edge-on to its own face: it never calls for its
        # face (its neighbours do where the face sees surface others do not).
        rim = (offset != 0).any(dim=2, keepdim=True)
        normal = torch.where(rim, torch.full_like(normal, float("nan")), normal)
    held = _faces_holding(obj, points, quality, _HOLD_QUALITY)  # (Bf, 6k, 6j, H, W)
    weight = (1 << torch.arange(6, dtype=torch.uint8, device=held.device))
    holders = (held.to(torch.uint8) * weight[None, None, :, None, None]).sum(
        2, dtype=torch.uint8)
    bf = points.shape[0]
    points = points.permute(0, 1, 3, 4, 2).reshape(bf, -1, 3).contiguous()
    normal = normal.permute(0, 1, 3, 4, 2).reshape(bf, -1, 3).contiguous()
    value = (points, normal, (normal * points).sum(-1), (points * points).sum(-1),
             holders.reshape(bf, -1))
    return value


_HOLD_QUALITY = 0.2
_FACING_COSINE = 0.25


def _gather_batch(value, index: torch.Tensor, batch: int):
    """Index batched shading inputs (lights, cube maps, per-camera tensors) by camera."""
    if isinstance(value, (list, tuple)):
        return type(value)(_gather_batch(v, index, batch) for v in value)
    if isinstance(value, CubeMap):
        return CubeMap(value.faces[index]) if value.batch == batch and batch > 1 else value
    if isinstance(value, DirectionalLight):
        if batch > 1 and max(value.direction.shape[0], value.color.shape[0]) == batch:
            return DirectionalLight(V.broadcast_batch(value.direction, batch)[index],
                                    V.broadcast_batch(value.color, batch)[index])
        return value
    if isinstance(value, PointLight):
        if batch > 1 and max(value.position.shape[0], value.color.shape[0]) == batch:
            return PointLight(V.broadcast_batch(value.position, batch)[index],
                              V.broadcast_batch(value.color, batch)[index], value.attenuation)
        return value
    if isinstance(value, torch.Tensor) and batch > 1 and value.ndim >= 2 \
            and value.shape[0] == batch:
        return value[index]
    return value


def render_object(obj: ReliefObject, cam: Camera, method: str = "mesh", shading: str = "color",
                  env: CubeMap | None = None, eye: str = "per_pixel", lights=None,
                  margin: int | str = "auto", backend: str = "torch",
                  face_select: str = "sampling", **shading_options) -> RenderResult:
    """Render a :class:`ReliefObject`: the visible faces in one batched render, z-composited.

    For every camera, the faces whose plane it is in front of (:func:`visible_faces`, at most
    three) are stacked into the batch dimension of ONE :func:`reliefops.render` call (no loop
    over faces or cameras), each with its own frame (:func:`face_frames`), its mask (empty
    texels never drawn or stretched into) and ``margin="auto"`` (samples that pre-warp beyond
    the face's quad are kept, so silhouettes are not clipped); the per-face results are then
    z-composited per pixel.

    Two faces often see the same surface (a sphere's side is in the +X and the +Z face);
    their depths then differ only by reconstruction error, and a plain z-min would pick
    whichever face happens to reconstruct the surface slightly in front, often the one that
    sees it at a grazing angle (coarse, stretched texels). ``face_select="sampling"``
    (default) therefore takes, among the faces within one texel (the box's largest texel
    size, in camera z) of the nearest sample, the one that samples the surface best
    (:func:`face_sampling`, fetched per pixel at the source texel the render reports);
    ``"nearest"`` is the plain z-min (the lower face index wins exact ties).

    Convention:
        As :func:`reliefops.render`: OpenCV camera, ``depth`` camera z (``+inf`` empty),
        ``coords`` the source texel ``(u, v)`` in the winning face, ``face`` its index
        (0..5 for +X..-Z, -1 where empty). Batched over cameras; an object of batch 1
        broadcasts. Batched ``env`` / lights / per-camera tensors in ``shading_options``
        (leading dim ``B``) are indexed per camera.

    Args:
        obj: the object, batch ``B`` or 1.
        cam: camera(s), batch ``B`` or 1.
        method, shading, env, eye, lights, margin, backend, **shading_options: passed to
            :func:`reliefops.render` unchanged.
        face_select: ``"sampling"`` or ``"nearest"`` (see above).

    Returns:
        :class:`RenderResult` with ``color (B, C, h, w)``, ``depth``/``mask``/``face``
        ``(B, 1, h, w)``, ``coords (B, 2, h, w)`` and ``normal`` when render gives one.

    Raises:
        ReliefValueError: a camera inside (or on) the box: no face sees it from outside, and
            the box representation holds no view from within.

    Example:
        >>> import reliefops as ro
        >>> faces = [ReliefTexture(torch.rand(1, 3, 8, 8), torch.full((1, 1, 8, 8), 0.5))] * 6
        >>> obj = ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), faces)
        >>> K = torch.tensor([[40., 0, 31.5], [0, 40., 31.5], [0, 0, 1]])
        >>> cam = Camera.look_at([0., 0., 5.], [0., 0, 0], [0., -1, 0], K, (64, 64))
        >>> out = render_object(obj, cam)
        >>> float(out.depth[0, 0, 32, 32])  # the cube's middle slab, x_local = 0, seen at z 5 - 0
        5.0
    """
    from reliefops.render import render

    op = "render_object"
    if not isinstance(obj, ReliefObject):
        V.fail(op, "obj", "a ReliefObject", V._describe(obj), kind=V.ReliefTypeError)
    if not isinstance(cam, Camera):
        V.fail(op, "cam", "a reliefops.Camera", V._describe(cam), kind=V.ReliefTypeError)
    V.check_choice(op, "face_select", face_select, ("sampling", "nearest"))
    seen = visible_faces(obj, cam)  # (B, 6)
    batch = seen.shape[0]
    inside = ~seen.any(dim=1)
    if bool(inside.any()):
        b = int(inside.nonzero()[0, 0])
        local = _camera_local(obj, cam)[b]
        half = V.broadcast_batch(obj.half_extents, batch)[b]
        V.fail(op, "cam", "outside the object's box (the six faces hold the object as seen "
               "from outside)", f"camera {b} at box-local {[round(x, 4) for x in local.tolist()]}"
               f" inside the box of half extents {[round(x, 4) for x in half.tolist()]}",
               "move the camera out or enlarge the box")
    seen = chosen_faces(obj, cam, method)
    pairs = seen.nonzero()  # (N, 2): camera b, face k; row-major so faces stay sorted per camera
    cam_index, face_index = pairs[:, 0], pairs[:, 1]
    # A camera beyond the face's opposite plane is in front of the face's own (inward)
    # frame; every other camera is in front of the face rewritten about its opposite face.
    beyond = _camera_heights(obj, cam)[cam_index, face_index] > 1

    color, disp, normal, mask = obj.stacked()
    offset = obj.stacked_offsets()
    if offset is not None and method != "mesh":
        # Only the mesh draws vertices between texel centres: the other methods keep the rim
        # vertices within half a texel of their centre (those extend_rim=True would add)
        # where they are, at the silhouette's depth, and leave out the rest.
        mask = mask & (offset.abs() <= 0.5).all(dim=2, keepdim=True)
        offset = None
    tex_b = cam_index if color.shape[0] > 1 else torch.zeros_like(cam_index)
    off_b = None if offset is None else (cam_index if offset.shape[0] > 1
                                         else torch.zeros_like(cam_index))
    tex = ReliefTexture(color[tex_b, face_index], disp[tex_b, face_index],
                        None if normal is None else normal[tex_b, face_index],
                        mask[tex_b, face_index],
                        None if offset is None else offset[off_b, face_index])
    frames = _frame_tensors(obj)
    fr_b = cam_index if frames[0].shape[0] > 1 else torch.zeros_like(cam_index)
    origin, u_axis, v_axis, height = (x[fr_b, face_index].to(color.dtype) for x in frames)
    frame = ReliefFrame(origin, u_axis, v_axis, height)
    cams = cam.expand(batch)
    sub_cam = Camera(cams.K[cam_index], cams.R[cam_index], cams.t[cam_index], cam.size)
    options = {name: _gather_batch(value, cam_index, batch)
               for name, value in shading_options.items()}
    result = _render_back_faces(render, tex, frame, sub_cam, beyond, method=method,
                                shading=shading,
                                env=_gather_batch(env, cam_index, batch), eye=eye,
                                lights=_gather_batch(lights, cam_index, batch), margin=margin,
                                backend=backend, **options)
    tolerance, priority = 0.0, None
    if face_select == "sampling":
        from reliefops.ops.fetch import sample_texels

        # The sampling quality of the texel each pixel sees, fetched like colour at the
        # source coordinates the render reports (NaN -> 0 where empty).
        quality = _cached(obj, "sampling", lambda: face_sampling(obj)).to(color.dtype)
        q_b = cam_index if quality.shape[0] > 1 else torch.zeros_like(cam_index)
        priority = sample_texels(quality[q_b, face_index], result.coords)
        _, S, T = face_axes(obj.half_extents.dtype, obj.half_extents.device)
        h, w = obj.face_size
        texel = torch.maximum(2 * (obj.half_extents[:, None, :] * S).norm(dim=-1) / w,
                              2 * (obj.half_extents[:, None, :] * T).norm(dim=-1) / h)
        tolerance = float(texel.max())
    return _scatter_and_composite(result, cam_index, face_index, batch, priority, tolerance)


def _render_back_faces(render, tex: ReliefTexture, frame: ReliefFrame, cam: Camera,
                       beyond: torch.Tensor, **kwargs) -> RenderResult:
    """Render face textures (batch ``N``), each drawn from the side of the surface the
    object's outside is on.

    The faces' frames point inward; a camera outside a face's plane, or between it and the
    opposite plane, sees it from behind. Rewriting a face about its opposite face --
    ``origin' = origin + height``, ``height' = -height``, ``d' = 1 - d``, tangent normal z
    negated -- describes the same surface points with the camera in front (``h' > 0``) and
    the object's outward surfaces facing it, which is what :func:`reliefops.render` draws.
    A camera beyond the opposite plane (``beyond``, ``(N,)`` bool) is in front of the face's
    own frame (``h > 1``), but the surfaces it can see there (a torus's inner wall below the
    equator, seen from above through the hole) face away from that frame's viewer side: those
    items are drawn in their own frame with ``cull="front"`` (the triangles facing away), in
    a second batched call.
    """
    parts = []
    for group, own_frame in ((~beyond, False), (beyond, True)):
        index = group.nonzero()[:, 0]
        if index.numel() == 0:
            continue
        sub = ReliefTexture(tex.color[index], tex.displacement[index],
                            None if tex.normal is None else tex.normal[index], tex.mask[index],
                            None if tex.offset is None else tex.offset[index])
        sub_frame = ReliefFrame(frame.origin[index], frame.u_axis[index], frame.v_axis[index],
                                frame.height[index])
        sub_cam = Camera(cam.K[index] if cam.K.shape[0] > 1 else cam.K,
                         cam.R[index] if cam.R.shape[0] > 1 else cam.R,
                         cam.t[index] if cam.t.shape[0] > 1 else cam.t, cam.size)
        options = {name: _gather_batch(value, index, group.numel())
                   for name, value in kwargs.items()}
        if own_frame:
            parts.append((index, render(sub, sub_frame, sub_cam, cull="front", **options)))
            continue
        flipped_normal = None
        if sub.normal is not None:
            flipped_normal = sub.normal * torch.tensor(
                [1.0, 1.0, -1.0], dtype=sub.normal.dtype,
                device=sub.normal.device)[None, :, None, None]
        # the same (u, v) in the opposite face's frame: the lateral offsets carry over
        front_tex = ReliefTexture(sub.color, 1 - sub.displacement, flipped_normal, sub.mask,
                                  sub.offset)
        front_frame = ReliefFrame(sub_frame.origin + sub_frame.height, sub_frame.u_axis,
                                  sub_frame.v_axis, -sub_frame.height)
        parts.append((index, render(front_tex, front_frame, sub_cam, **options)))
    if len(parts) == 1:
        return parts[0][1]
    order = torch.argsort(torch.cat([index for index, _ in parts]))

    def merge(name):
        values = [getattr(result, name) for _, result in parts]
        if any(v is None for v in values):
            return None
        return torch.cat(values)[order]

    return RenderResult(color=merge("color"), depth=merge("depth"), mask=merge("mask"),
                        coords=merge("coords"), normal=merge("normal"))


def _scatter_and_composite(result: RenderResult, cam_index: torch.Tensor,
                           face_index: torch.Tensor, batch: int,
                           priority: torch.Tensor | None, tolerance: float) -> RenderResult:
    """Place the per-(camera, face) renders into ``(B, S, ...)`` slots (``S <= 3``: the faces
    each camera sees, in face order) and composite over the slots (see
    :func:`reliefops.ops.depth.zmin_stack` for ``priority`` and ``tolerance``)."""
    counts = torch.bincount(cam_index, minlength=batch)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(cam_index.numel(), device=cam_index.device) - starts[cam_index]
    slots = int(counts.max())

    def place(x: torch.Tensor | None, fill) -> torch.Tensor | None:
        if x is None:
            return None
        buf = torch.full((batch, slots, *x.shape[1:]), fill, dtype=x.dtype, device=x.device)
        buf[cam_index, slot] = x
        return buf

    size = result.mask.shape[-2:]
    face = torch.full((batch, slots, 1, *size), -1, dtype=torch.int64, device=result.mask.device)
    face[cam_index, slot] = face_index[:, None, None, None].expand(-1, 1, *size)
    return zmin_stack(place(result.color, 0), place(result.depth, math.inf),
                      place(result.mask, False), place(result.coords, math.nan),
                      place(result.normal, 0), face, priority=place(priority, 0),
                      tolerance=tolerance)


# -- making objects ---------------------------------------------------------------------------

def _box_tensors(op: str, center, half_extents, rotation, dtype) -> tuple[torch.Tensor, ...]:
    from reliefops.types import _as_tensor

    center = V.check_vec3(op, "center", _as_tensor(center, dtype))
    half = V.check_vec3(op, "half_extents", _as_tensor(half_extents, dtype))
    if rotation is None:
        rotation = torch.eye(3, dtype=center.dtype, device=center.device)
    rotation = V.check_mat3(op, "rotation", _as_tensor(rotation, dtype))
    for name, x in (("center", center), ("half_extents", half), ("rotation", rotation)):
        if x.shape[0] != 1:
            V.fail(op, name, "a single box ((3,) or (1, 3); (3, 3) for rotation)",
                   f"shape {tuple(x.shape)}", "build one object per call")
    if bool((half <= 0).any()):
        V.fail(op, "half_extents", "positive in every component", half.tolist())
    return center[0].to(dtype), half[0].to(dtype), rotation[0].to(dtype)


def _face_size(op: str, resolution) -> tuple[int, int]:
    if isinstance(resolution, int) and not isinstance(resolution, bool):
        resolution = (resolution, resolution)
    return V.check_size(op, "resolution", resolution)


def _face_rays(center, half, rotation, size) -> tuple[torch.Tensor, ...]:
    """World start points ``(6, H, W, 3)`` on the faces, inward unit directions ``(6, 3)`` and
    ray lengths ``(6,)`` (the box's full extent along each face's axis)."""
    h, w = size
    dtype, device = center.dtype, center.device
    s = (torch.arange(w, dtype=dtype, device=device) + 0.5) / w
    t = (torch.arange(h, dtype=dtype, device=device) + 0.5) / h
    dirs = face_directions(s[None, :], t[:, None])  # (6, 3, H, W)
    local = dirs.permute(0, 2, 3, 1) * half  # (6, H, W, 3)
    start = local @ rotation.T + center
    M, _, _ = face_axes(dtype, device)
    inward = -(M @ rotation.T)  # (6, 3)
    length = 2 * half[torch.tensor(_AXIS_OF_FACE, device=device)]
    return start, inward, length


def _call_field(op: str, name: str, fn: Callable, points: torch.Tensor, channels: int | None,
                ) -> torch.Tensor:
    """Evaluate a user callable on ``(N, 3)`` points and check its ``(N,)``/``(N, C)`` output."""
    out = fn(points)
    if not isinstance(out, torch.Tensor):
        out = torch.as_tensor(out)
    n = points.shape[0]
    if channels == 0:  # a scalar field
        if out.shape not in ((n,), (n, 1)):
            V.fail(op, name, f"a callable returning shape ({n},) for points of shape ({n}, 3)",
                   f"shape {tuple(out.shape)}")
        return out.reshape(n).to(points.dtype)
    if out.ndim != 2 or out.shape[0] != n:
        V.fail(op, name, f"a callable returning shape ({n}, C) for points of shape ({n}, 3)",
               f"shape {tuple(out.shape)}")
    return out.to(points.dtype)


def _sdf_first_hit(op: str, sdf: Callable, start: torch.Tensor, inward: torch.Tensor,
                   length: torch.Tensor, steps: int, bisections: int,
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth fraction of the first ``sdf <= 0`` along every face ray, and whether it hit.

    Dense sampling at ``steps + 1`` evenly spaced depths brackets the first crossing (any
    implicit function works, Lipschitz or not), then ``bisections`` halvings refine it.
    """
    faces, h, w, _ = start.shape
    origins = start.reshape(faces, h * w, 3)
    direction = (inward * length[:, None])[:, None, :]  # full-extent ray per face
    fractions = torch.linspace(0, 1, steps + 1, dtype=start.dtype, device=start.device)
    first = torch.full((faces * h * w,), steps + 1, dtype=torch.long, device=start.device)
    flat_origins = origins.reshape(-1, 3)
    flat_dirs = direction.expand(faces, h * w, 3).reshape(-1, 3)
    active = torch.arange(first.numel(), device=start.device)
    for lo in range(0, steps + 1, 8):
        # Only the rays whose crossing is not found yet are evaluated, a block of 8 depths
        # at a time (vectorised over rays and depths).
        if active.numel() == 0:
            break
        frac = fractions[lo:lo + 8]
        pts = (flat_origins[active, None, :]
               + frac[None, :, None] * flat_dirs[active, None, :])
        values = _call_field(op, "sdf", sdf, pts.reshape(-1, 3), 0).reshape(active.numel(), -1)
        inside = values <= 0
        has = inside.any(dim=-1)
        first[active[has]] = torch.argmax(inside[has].to(torch.uint8), dim=-1) + lo
        active = active[~has]
    first = first.reshape(faces, h * w)
    hit = first <= steps
    hi = fractions[first.clamp(max=steps)]
    lo_frac = fractions[(first - 1).clamp(min=0, max=steps)]
    lo_frac = torch.where(first == 0, hi, lo_frac)  # inside at the face itself: depth 0
    for _ in range(bisections):
        mid = 0.5 * (lo_frac + hi)
        pts = origins + mid[..., None] * direction
        inside = _call_field(op, "sdf", sdf, pts.reshape(-1, 3), 0).reshape(faces, h * w) <= 0
        hi = torch.where(inside, mid, hi)
        lo_frac = torch.where(inside, lo_frac, mid)
    depth = torch.where(hit, hi, torch.ones_like(hi))
    return depth.reshape(faces, h, w), hit.reshape(faces, h, w)


def _texel_spacing(half: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    """World size of a texel along ``u`` and along ``v`` for each face, ``(6,)`` each."""
    _, S, T = face_axes(half.dtype, half.device)
    h, w = size
    return (2 * (half * S).norm(dim=-1) / w, 2 * (half * T).norm(dim=-1) / h)


def _gradient(op: str, sdf: Callable, points: torch.Tensor, eps: float) -> torch.Tensor:
    """Central-difference gradient ``(N, 3)`` of the implicit function at ``points (N, 3)``."""
    steps = torch.eye(3, dtype=points.dtype, device=points.device) * eps
    probes = torch.cat([points + steps[a] for a in range(3)] + [points - steps[a]
                                                                   for a in range(3)])
    values = _call_field(op, "sdf", sdf, probes, 0).reshape(6, -1)
    return ((values[:3] - values[3:]) / (2 * eps)).T


def _distance(op: str, sdf: Callable, points: torch.Tensor, eps: float) -> torch.Tensor:
    """First-order distance estimate ``f / |grad f|`` (signed, negative inside) at ``(N, 3)``:
    exact for a true SDF, and a distance in world units for any smooth implicit function."""
    value = _call_field(op, "sdf", sdf, points, 0)
    grad = _gradient(op, sdf, points, eps).norm(dim=-1)
    return value / grad.clamp_min(1e-12)


def _extend_rim(op: str, sdf: Callable, start: torch.Tensor, direction: torch.Tensor,
                depth: torch.Tensor, hit: torch.Tensor, tolerance: torch.Tensor, steps: int,
                eps: float, slack: float = 0.002) -> tuple[torch.Tensor, torch.Tensor]:
    """Add the empty texels next to the silhouette whose ray grazes the surface.

    The renderer only draws cells whose four corners exist, so a face's surface stops at its
    last hit texel: up to one texel inside the true silhouette (as seen along the face's
    axis). An empty texel beside a hit whose ray passes within ``tolerance`` (half a texel)
    of the surface is given the depth of its closest approach (the first point of the ray
    within ``slack * tolerance`` of the closest distance), so its vertex lies within half a
    texel of the surface and the face's
    surface ends within half a texel of the true silhouette on either side instead of up to
    a whole texel inside it.
    """
    pad = torch.nn.functional.pad(hit[:, None].float(), (1, 1, 1, 1))[:, 0] > 0
    near = pad[:, :-2, 1:-1] | pad[:, 2:, 1:-1] | pad[:, 1:-1, :-2] | pad[:, 1:-1, 2:]
    cand = (~hit & near).nonzero(as_tuple=True)
    if cand[0].numel() == 0:
        return depth, hit
    origins = start[cand]  # (N, 3)
    dirs = direction[cand[0]]  # (N, 3): the full-extent ray of each texel's face
    tol = tolerance[cand[0]]
    fractions = torch.linspace(0, 1, steps + 1, dtype=start.dtype, device=start.device)
    pts = origins[:, None, :] + fractions[None, :, None] * dirs[:, None, :]
    dist = _distance(op, sdf, pts.reshape(-1, 3), eps).reshape(-1, steps + 1)
    # Near the closest approach, but the first such point along the ray: on a sphere that is
    # just before the tangent point; on a flat side wall (where the closest approach could be
    # anywhere along the wall) it is the wall's near edge.
    closest = dist.amin(dim=-1)
    grazing = closest <= tol
    level = closest + slack * tol
    near = dist <= level[:, None]
    first = torch.argmax(near.to(torch.uint8), dim=-1)
    hi = fractions[first]
    lo = fractions[(first - 1).clamp_min(0)]
    lo = torch.where(first == 0, hi, lo)
    for _ in range(30):  # bisect distance = level between the last far and first near sample
        mid = 0.5 * (lo + hi)
        ok = _distance(op, sdf, origins + mid[:, None] * dirs, eps) <= level
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    frac = hi
    depth = depth.clone()
    hit = hit.clone()
    index = tuple(c[grazing] for c in cand)
    depth[index] = frac[grazing]
    hit[index] = True
    return depth, hit


def _ray_hits(op: str, sdf: Callable, origins: torch.Tensor, dirs: torch.Tensor,
              fractions: torch.Tensor, block: int = 16) -> torch.Tensor:
    """Whether each ray ``origins + f dirs`` (``(N, 3)`` each, ``f`` the dense ``fractions``)
    has a sample with ``sdf <= 0``; a block of depths at a time, over the rays not yet found
    to hit (as :func:`_sdf_first_hit`)."""
    out = torch.zeros(origins.shape[0], dtype=torch.bool, device=origins.device)
    active = torch.arange(origins.shape[0], device=origins.device)
    for lo in range(0, fractions.numel(), block):
        if active.numel() == 0:
            break
        frac = fractions[lo:lo + block]
        pts = origins[active, None, :] + frac[None, :, None] * dirs[active, None, :]
        values = _call_field(op, "sdf", sdf, pts.reshape(-1, 3), 0).reshape(active.numel(), -1)
        has = (values <= 0).any(dim=-1)
        out[active[has]] = True
        active = active[~has]
    return out


def _surface_depth(op: str, sdf: Callable, origins: torch.Tensor, dirs: torch.Tensor,
                   tol: torch.Tensor, steps: int, eps: float, slack: float = 1e-4
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth fraction along rays ``(N, 3)`` where a rim vertex goes: the first point within
    ``slack * tol`` of the ray's closest approach to the surface (for a ray that meets the
    surface, of the surface itself: its first hit), and that closest distance
    (:func:`_extend_rim`'s rule, for rays anywhere, with the closest approach refined
    between the dense samples by a ternary search, so that a ray grazing a smooth surface
    gets its tangent point rather than a point up to half a sample before it)."""
    fractions = torch.linspace(0, 1, steps + 1, dtype=origins.dtype, device=origins.device)
    pts = origins[:, None, :] + fractions[None, :, None] * dirs[:, None, :]
    dist = _distance(op, sdf, pts.reshape(-1, 3), eps).reshape(-1, steps + 1)
    closest, at = dist.amin(dim=-1), dist.argmin(dim=-1)
    a = fractions[(at - 1).clamp_min(0)]
    b = fractions[(at + 1).clamp_max(steps)]
    for _ in range(40):
        m1, m2 = a + (b - a) / 3, b - (b - a) / 3
        f1 = _distance(op, sdf, origins + m1[:, None] * dirs, eps)
        f2 = _distance(op, sdf, origins + m2[:, None] * dirs, eps)
        b = torch.where(f1 < f2, m2, b)
        a = torch.where(f1 < f2, a, m1)
    best = 0.5 * (a + b)
    refined = _distance(op, sdf, origins + best[:, None] * dirs, eps)
    closest = torch.minimum(closest, refined)
    level = closest.clamp_min(0) + slack * tol
    near = dist <= level[:, None]
    # No dense sample that near (a ray grazing the surface between two samples): the
    # refined closest point is, and the crossing lies between the sample before it and it.
    sampled = near.any(dim=-1)
    first = torch.where(sampled, torch.argmax(near.to(torch.uint8), dim=-1), at)
    hi = torch.where(sampled, fractions[first], best)
    lo = fractions[(first - 1).clamp_min(0)]
    lo = torch.where(sampled & (first == 0), hi, lo)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        ok = _distance(op, sdf, origins + mid[:, None] * dirs, eps) <= level
        hi = torch.where(ok, mid, hi)
        lo = torch.where(ok, lo, mid)
    return hi, closest


def _subtexel_rim(op: str, sdf: Callable, start: torch.Tensor, direction: torch.Tensor,
                  steps_uv: tuple[torch.Tensor, torch.Tensor], depth: torch.Tensor,
                  hit: torch.Tensor, tolerance: torch.Tensor, steps: int, eps: float,
                  bisections: int = 12) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rim vertices on the silhouette, between texel centres.

    Every empty texel with a hit 4-neighbour becomes a rim vertex: along the grid line to
    each hit neighbour the silhouette (where the face's inward ray first meets the surface)
    is found by bisection; the vertex moves there (``offset``, texels, ``(6, 2, H, W)``, u
    first), or, with crossings along both ``u`` and ``v``, to the foot of the perpendicular
    on the line through the two crossings (the local silhouette). Its depth is the surface's
    (or the ray's closest approach's) at that position (:func:`_surface_depth`). A texel
    between hits on both sides of one axis keeps no offset along it and is kept only when
    its ray passes within ``tolerance`` of the surface (as :func:`_extend_rim`).

    Returns ``(depth, hit, offset)``.
    """
    faces, h, w = hit.shape
    dtype, device = start.dtype, start.device
    offset = torch.zeros(faces, 2, h, w, dtype=dtype, device=device)
    pad = torch.nn.functional.pad(hit[:, None].float(), (1, 1, 1, 1))[:, 0] > 0
    # neighbour hit along +u, -u, +v, -v
    nb = {(0, 1): pad[:, 1:-1, 2:], (0, -1): pad[:, 1:-1, :-2],
          (1, 1): pad[:, 2:, 1:-1], (1, -1): pad[:, :-2, 1:-1]}
    cand = ~hit & (nb[(0, 1)] | nb[(0, -1)] | nb[(1, 1)] | nb[(1, -1)])
    idx = cand.nonzero(as_tuple=True)
    if idx[0].numel() == 0:
        return depth, hit, offset
    n = idx[0].numel()
    origins = start[idx]  # (N, 3)
    dirs = direction[idx[0]]
    fractions = torch.linspace(0, 1, steps + 1, dtype=dtype, device=device)
    cross = torch.zeros(n, 2, dtype=dtype, device=device)  # signed crossing per axis
    has = torch.zeros(n, 2, dtype=torch.bool, device=device)
    pinched = torch.zeros(n, 2, dtype=torch.bool, device=device)
    for axis in (0, 1):
        plus, minus = nb[(axis, 1)][idx], nb[(axis, -1)][idx]
        pinched[:, axis] = plus & minus
        one = plus ^ minus
        sel = one.nonzero()[:, 0]
        if sel.numel() == 0:
            continue
        sign = torch.where(plus[sel], 1.0, -1.0).to(dtype)
        step = steps_uv[axis][idx[0][sel]] * sign[:, None]  # world step toward the hit
        o, d = origins[sel], dirs[sel]
        lo = torch.zeros(sel.numel(), dtype=dtype, device=device)  # a miss
        hi = torch.ones_like(lo)  # a hit
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            inside = _ray_hits(op, sdf, o + mid[:, None] * step, d, fractions)
            hi = torch.where(inside, mid, hi)
            lo = torch.where(inside, lo, mid)
        cross[sel, axis] = sign * lo  # the last miss: the vertex stays on the outside
        has[sel, axis] = True
    a, b = cross[:, 0], cross[:, 1]
    both = has[:, 0] & has[:, 1]
    norm = (a * a + b * b).clamp_min(1e-300)
    foot_u = torch.where(both, a * b * b / norm, a)
    foot_v = torch.where(both, a * a * b / norm, b)
    place = (origins + foot_u[:, None] * steps_uv[0][idx[0]]
             + foot_v[:, None] * steps_uv[1][idx[0]])
    tol = tolerance[idx[0]]
    frac, closest = _surface_depth(op, sdf, place, dirs, tol, steps, eps)
    keep = has.any(1) | (closest <= tol)
    sel = tuple(c[keep] for c in idx)
    depth = depth.clone()
    hit = hit.clone()
    depth[sel] = frac[keep]
    hit[sel] = True
    offset[sel[0], 0, sel[1], sel[2]] = foot_u[keep]
    offset[sel[0], 1, sel[1], sel[2]] = foot_v[keep]
    return depth, hit, offset


def _cut_gaps(op: str, sdf: Callable, points: torch.Tensor, depth: torch.Tensor,
              hit: torch.Tensor, tolerance: torch.Tensor, eps: float) -> torch.Tensor:
    """Mask the farther texel of neighbours whose connecting segment leaves the surface.

    A relief texture is a height field: the renderer joins neighbouring texels into one
    surface, which at a depth discontinuity (one part of the object hiding another along the
    face's axis) would be a wall through empty space, drawn over whatever lies behind it
    from oblique views. Where the segment between two neighbours' surface points runs more
    than ``tolerance`` outside the surface (distance estimate at 1/4, 1/2 or 3/4 of it), the
    pair is a gap, and the farther texel is masked (other faces see that part of the object).
    A steep but continuous surface (a sphere's rim) is kept: its chords run inside.
    """
    keep = hit.clone()
    for dim in (1, 2):  # neighbours along rows (v), then along columns (u)
        n = points.shape[dim] - 1
        p = points.narrow(dim, 0, n)
        q = points.narrow(dim, 1, n)
        both = hit.narrow(dim, 0, n) & hit.narrow(dim, 1, n)
        probes = torch.stack([p + frac * (q - p) for frac in (0.25, 0.5, 0.75)])
        sel = both.nonzero(as_tuple=True)
        worst = torch.full(both.shape, -math.inf, dtype=points.dtype, device=points.device)
        if sel[0].numel():
            dist = _distance(op, sdf, probes[(slice(None),) + sel].reshape(-1, 3), eps)
            worst[sel] = dist.reshape(3, -1).amax(0)
        gap = both & (worst > tolerance[dim - 1][:, None, None])
        d_p, d_q = depth.narrow(dim, 0, n), depth.narrow(dim, 1, n)
        far_is_q = d_q > d_p
        cut_p = torch.zeros_like(keep)
        cut_q = torch.zeros_like(keep)
        cut_p.narrow(dim, 0, n).copy_(gap & ~far_is_q)
        cut_q.narrow(dim, 1, n).copy_(gap & far_is_q)
        keep = keep & ~cut_p & ~cut_q
    return keep


def _tangent_normals(normal_world: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """World unit normals ``(6, H, W, 3)`` -> each face's tangent frame ``(6, 3, H, W)``."""
    M, S, T = face_axes(rotation.dtype, rotation.device)
    basis = torch.stack([S, T, -M], dim=1) @ rotation.T  # (6, 3 axes, 3 world): u, v, height dirs
    return torch.einsum("fhwc,fac->fahw", normal_world, basis)


def _faces_from_layers(depth, keep, color, normal, dtype, offset=None) -> list[ReliefTexture]:
    disp = torch.where(keep, depth, torch.ones_like(depth)).clamp(0, 1)[:, None]
    mask = keep[:, None]
    color = torch.where(mask, color, torch.zeros_like(color))
    if offset is not None:
        offset = torch.where(mask, offset, torch.zeros_like(offset)).clamp(-1, 1)
    faces = []
    for k in range(6):
        n = None if normal is None else torch.where(mask[k], normal[k],
                                                    torch.zeros_like(normal[k]))[None].to(dtype)
        o = None if offset is None else offset[k][None].to(dtype)
        faces.append(ReliefTexture(color[k][None].to(dtype), disp[k][None].to(dtype), n,
                                   mask[k][None], o))
    return faces


def object_from_sdf(sdf: Callable[[torch.Tensor], torch.Tensor], center, half_extents,
                    rotation=None, resolution: int | tuple[int, int] = 64,
                    color_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
                    normals: bool = False, steps: int | None = None, bisections: int = 30,
                    cut_gaps: bool = True, extend_rim: bool | str = "subtexel",
                    dtype: torch.dtype = torch.float32) -> ReliefObject:
    """Build a :class:`ReliefObject` from an implicit surface by orthographic depth rendering.

    Every texel of every face casts a ray inward along the face's axis (from the face to the
    opposite face); the displacement is the fraction of the way to the first point where
    ``sdf <= 0``, found by dense sampling (``steps + 1`` depths) and refined by
    ``bisections`` halvings. Rays that miss are empty (mask False, displacement 1, colour 0).
    Evaluation is in float64 and vectorised over all texels of all faces.

    Convention:
        ``sdf(points)`` takes world points ``(N, 3)`` (float64 tensor) and returns ``(N,)``,
        negative inside; it need not be a true distance: any smooth implicit function works
        (``cut_gaps`` and ``extend_rim`` measure distances as ``f / |grad f|``).
        ``color_fn(points) -> (N, C)`` gives the colour of world surface points (default:
        white, ``C = 3``). The object is the part of the surface inside the box: a surface
        that leaves the box is clipped by it (displacement 0 where it covers the face).

    Args:
        sdf: the implicit function.
        center, half_extents: ``(3,)`` box centre and half sizes (world units).
        rotation: ``(3, 3)`` box rotation (identity by default).
        resolution: texels per face side, int or ``(H, W)`` (all six faces share it).
        color_fn: optional colour of world points.
        normals: also store normal maps from the sdf's central-difference gradient.
        steps: dense samples per ray (default ``2 * max(H, W)``, half a texel apart for a
            cube); features thinner than ``1 / steps`` of the box may be missed.
        bisections: refinement halvings after the bracket.
        cut_gaps: mask the farther texel at depth discontinuities (a neighbour segment that
            leaves the surface by more than half a texel), so the renderer draws no walls
            through empty space.
        extend_rim: ``"subtexel"`` (default): every empty texel beside a hit becomes a rim
            vertex on the silhouette (found by bisection along the texel grid lines to its
            hit neighbours), carried as a lateral vertex offset (``ReliefTexture.offset``)
            that ``method="mesh"`` draws, so each face ends on its silhouette between texel
            centres. ``True``: the texels whose ray grazes the surface within half a texel
            are added at their centres, at the depth of closest approach (the face ends
            within half a texel of the silhouette on either side, no offsets). ``False``:
            the face ends at its last hit texel (up to a texel inside).
        dtype: dtype of the textures and box.

    Returns:
        A :class:`ReliefObject` of batch 1.

    Raises:
        ReliefValueError: bad box or resolution, an sdf returning the wrong shape, or a
            surface that no face ray meets (nothing inside the box).

    Example:
        >>> obj = object_from_sdf(lambda p: p.norm(dim=-1) - 0.8, [0., 0, 0], [1., 1, 1],
        ...                       resolution=16)
        >>> round(float(obj.faces[0].displacement[0, 0, 8, 8]), 2)  # (1 - 0.8) / 2, near centre
        0.1
    """
    op = "object_from_sdf"
    if not callable(sdf):
        V.fail(op, "sdf", "a callable mapping (N, 3) points to (N,) values", V._describe(sdf),
               kind=V.ReliefTypeError)
    center, half, rot = _box_tensors(op, center, half_extents, rotation, torch.float64)
    size = _face_size(op, resolution)
    steps = 2 * max(size) if steps is None else int(steps)
    if steps < 1:
        V.fail(op, "steps", "a positive int", repr(steps))
    start, inward, length = _face_rays(center, half, rot, size)
    depth, hit = _sdf_first_hit(op, sdf, start, inward, length, steps, bisections)
    if not bool(hit.any()):
        V.fail(op, "sdf", "a surface inside the box (no face ray meets sdf <= 0)",
               f"no hit in the box center={center.tolist()}, half_extents={half.tolist()}",
               "check the box encloses the object and the sign convention (negative inside)")
    direction = inward * length[:, None]  # (6, 3) full-extent inward rays
    spacing_u, spacing_v = _texel_spacing(half, size)
    eps = 1e-4 * float(half.min())
    if extend_rim not in (True, False, "subtexel"):
        V.fail(op, "extend_rim", '"subtexel", True or False', repr(extend_rim))
    offset = None
    if extend_rim == "subtexel":
        _, S, T = face_axes(torch.float64)
        step_u = (2 * half * S / size[1]) @ rot.T  # (6, 3) world step of one texel along u
        step_v = (2 * half * T / size[0]) @ rot.T
        depth, hit, offset = _subtexel_rim(op, sdf, start, direction, (step_u, step_v), depth,
                                           hit, 0.5 * torch.minimum(spacing_u, spacing_v),
                                           steps, eps)
        start = (start + offset[:, 0, :, :, None] * step_u[:, None, None, :]
                 + offset[:, 1, :, :, None] * step_v[:, None, None, :])
    elif extend_rim:
        depth, hit = _extend_rim(op, sdf, start, direction, depth, hit,
                                 0.5 * torch.minimum(spacing_u, spacing_v), steps, eps)
    points = start + depth[..., None] * direction[:, None, None, :]
    keep = hit
    if cut_gaps:
        keep = _cut_gaps(op, sdf, points, depth, hit, (1.0 * spacing_v, 1.0 * spacing_u), eps)
    flat = points.reshape(-1, 3)
    if color_fn is None:
        color = torch.ones(6, 3, *size, dtype=torch.float64)
    else:
        values = _call_field(op, "color_fn", color_fn, flat, None)
        color = values.reshape(6, *size, -1).permute(0, 3, 1, 2)
    normal = None
    if normals:
        grad = _gradient(op, sdf, flat, eps)
        grad = grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        normal = _tangent_normals(grad.reshape(6, *size, 3), rot)
    faces = _faces_from_layers(depth, keep, color, normal, dtype, offset)
    return ReliefObject(center.to(dtype), half.to(dtype), rot.to(dtype), faces)


def _rasterize_orthographic(uv: torch.Tensor, depth: torch.Tensor, size: tuple[int, int],
                            budget: int = 1 << 22
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Z-buffer orthographic rasterisation of triangles on ``L`` layers (faces).

    Args:
        uv: ``(L, F, 3, 2)`` vertex texel coordinates per layer (``u`` first; texel
            ``(i, j)`` centre at ``(j + 0.5, i + 0.5)``).
        depth: ``(L, F, 3)`` vertex depths (smaller = nearer).
        size: ``(H, W)``.

    Returns:
        ``(zbuf (L, H, W), triangle (L, H, W) int64 (-1 empty), barycentrics (L, H, W, 3))``.
        A texel centre on a shared edge counts for both triangles (a small epsilon), so closed
        meshes leave no cracks; the nearer triangle wins. Degenerate (edge-on) triangles are
        skipped.
    """
    layers, ntri = uv.shape[:2]
    h, w = size
    dtype, device = uv.dtype, uv.device
    umin, umax = uv[..., 0].amin(-1), uv[..., 0].amax(-1)
    vmin, vmax = uv[..., 1].amin(-1), uv[..., 1].amax(-1)
    j0 = torch.ceil(umin - 0.5).clamp(0, w).long()
    j1 = torch.floor(umax - 0.5).clamp(-1, w - 1).long()
    i0 = torch.ceil(vmin - 0.5).clamp(0, h).long()
    i1 = torch.floor(vmax - 0.5).clamp(-1, h - 1).long()
    bw = (j1 - j0 + 1).clamp_min(0).reshape(-1)
    bh = (i1 - i0 + 1).clamp_min(0).reshape(-1)
    e1 = uv[..., 1, :] - uv[..., 0, :]
    e2 = uv[..., 2, :] - uv[..., 0, :]
    area = (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]).reshape(-1)
    live = ((bw > 0) & (bh > 0) & (area.abs() > 1e-12)).nonzero()[:, 0]
    # Sort by bounding-box size so each chunk pads to boxes of similar size (work stays close
    # to the covered texels); a Python loop over chunks only, never over triangles.
    live = live[torch.argsort(bw[live] * bh[live])]
    flat_uv = uv.reshape(-1, 3, 2)
    flat_depth = depth.reshape(-1, 3)
    layer_of = torch.arange(layers, device=device).repeat_interleave(ntri)
    cand_key, cand_z, cand_tri, cand_bary = [], [], [], []
    start = 0
    while start < live.numel():
        # Exact padding of every prefix of this window: the running maxima of box sizes.
        window = live[start:start + (1 << 16)]
        run_w = torch.cummax(bw[window], 0).values
        run_h = torch.cummax(bh[window], 0).values
        cost = torch.arange(1, window.numel() + 1, device=device) * run_w * run_h
        count = max(1, int((cost <= budget).sum()))
        tri = live[start:start + count]
        mw, mh = int(bw[tri].max()), int(bh[tri].max())
        start += count
        oy, ox = torch.meshgrid(torch.arange(mh, device=device), torch.arange(mw, device=device),
                                indexing="ij")
        jj = j0.reshape(-1)[tri][:, None, None] + ox
        ii = i0.reshape(-1)[tri][:, None, None] + oy
        inbox = (ox < bw[tri][:, None, None]) & (oy < bh[tri][:, None, None])
        pu = jj.to(dtype) + 0.5
        pv = ii.to(dtype) + 0.5
        a, b, c = (flat_uv[tri, k][:, None, None, :] for k in range(3))
        ar = area[tri][:, None, None]
        # Edge functions give barycentrics directly (signed by the triangle's orientation).
        w0 = ((b[..., 0] - pu) * (c[..., 1] - pv) - (b[..., 1] - pv) * (c[..., 0] - pu)) / ar
        w1 = ((c[..., 0] - pu) * (a[..., 1] - pv) - (c[..., 1] - pv) * (a[..., 0] - pu)) / ar
        w2 = 1 - w0 - w1
        eps = 1e-9
        inside = inbox & (w0 >= -eps) & (w1 >= -eps) & (w2 >= -eps)
        sel = inside.nonzero(as_tuple=True)
        bary = torch.stack([w0[sel], w1[sel], w2[sel]], dim=-1)
        tri_sel = tri[sel[0]]
        z = (bary * flat_depth[tri_sel]).sum(-1)
        key = (layer_of[tri_sel] * h + ii[sel]) * w + jj[sel]
        cand_key.append(key)
        cand_z.append(z)
        cand_tri.append(tri_sel % ntri)
        cand_bary.append(bary)
    zbuf = torch.full((layers * h * w,), math.inf, dtype=dtype, device=device)
    tri_buf = torch.full((layers * h * w,), -1, dtype=torch.long, device=device)
    bary_buf = torch.zeros(layers * h * w, 3, dtype=dtype, device=device)
    if cand_key:
        key = torch.cat(cand_key)
        z = torch.cat(cand_z)
        zbuf.scatter_reduce_(0, key, z, reduce="amin")
        win = z == zbuf[key]  # exact: the same arithmetic produced both
        tri_buf[key[win]] = torch.cat(cand_tri)[win]
        bary_buf[key[win]] = torch.cat(cand_bary)[win]
    return (zbuf.reshape(layers, h, w), tri_buf.reshape(layers, h, w),
            bary_buf.reshape(layers, h, w, 3))


def object_from_mesh(vertices, faces_idx, vertex_colors=None, center=None, half_extents=None,
                     rotation=None, resolution: int | tuple[int, int] = 64,
                     color_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
                     normals: bool = False, padding: float = 0.02, max_slope: float | None = 16.0,
                     dtype: torch.dtype = torch.float32) -> ReliefObject:
    """Build a :class:`ReliefObject` from a triangle mesh by orthographic rasterisation.

    Each face of the box is an orthographic depth camera looking inward; a vectorised
    z-buffer rasteriser (torch, no extra dependency) finds the nearest triangle at every texel
    centre and interpolates its vertex attributes barycentrically (exact for an orthographic
    view). Texels no triangle covers are empty.

    Convention:
        ``vertices`` ``(V, 3)`` world positions, ``faces_idx`` ``(F, 3)`` integer vertex
        indices (any winding: both sides are rasterised, the nearer wins). Colour: from
        ``vertex_colors`` ``(V, C)`` interpolated, else ``color_fn(points (N, 3)) -> (N, C)``
        of the world surface point, else white. The default box is the mesh's axis-aligned
        bounding box grown by ``padding`` (fraction of its largest side) on every side.

    Args:
        vertices, faces_idx: the mesh (NumPy arrays or tensors).
        vertex_colors: optional ``(V, C)`` per-vertex colours.
        center, half_extents, rotation: the box (default: padded bounding box, identity).
        resolution: texels per face side, int or ``(H, W)``.
        color_fn: optional colour of world points (used when ``vertex_colors`` is None).
        normals: also store normal maps (area-weighted vertex normals, interpolated,
            oriented to face the face's viewer).
        padding: bounding-box growth of the default box.
        max_slope: mask the farther texel of neighbours whose depth jump exceeds
            ``max_slope`` times their spacing (about 86 degrees for 16), so the renderer draws
            no walls through empty space at depth discontinuities; None keeps every texel.
        dtype: dtype of the textures and box.

    Returns:
        A :class:`ReliefObject` of batch 1.

    Example:
        >>> v = torch.tensor([[-1., -1, 0], [1, -1, 0], [0, 1, 0]])
        >>> obj = object_from_mesh(v, torch.tensor([[0, 1, 2]]), resolution=8,
        ...                        half_extents=[1., 1, 1], center=[0., 0, 0])
        >>> int(obj.faces[4].mask.sum()) > 0   # seen from +Z
        True
    """
    op = "object_from_mesh"
    verts = torch.as_tensor(vertices)
    tris = torch.as_tensor(faces_idx)
    if verts.ndim != 2 or verts.shape[-1] != 3 or verts.shape[0] < 3:
        V.fail(op, "vertices", "of shape (V, 3) with V >= 3", f"shape {tuple(verts.shape)}")
    if tris.ndim != 2 or tris.shape[-1] != 3 or tris.shape[0] < 1:
        V.fail(op, "faces_idx", "of shape (F, 3) with F >= 1", f"shape {tuple(tris.shape)}")
    if tris.is_floating_point() or tris.dtype == torch.bool:
        V.fail(op, "faces_idx", "an integer array", f"dtype {tris.dtype}",
               "use faces.astype(int)", V.ReliefTypeError)
    tris = tris.long()
    if int(tris.min()) < 0 or int(tris.max()) >= verts.shape[0]:
        V.fail(op, "faces_idx", f"indices in [0, {verts.shape[0] - 1}]",
               f"range [{int(tris.min())}, {int(tris.max())}]")
    verts = verts.to(torch.float64)
    V.check_finite(op, "vertices", verts)
    if center is None or half_extents is None:
        lo, hi = verts.amin(0), verts.amax(0)
        grow = padding * float((hi - lo).max())
        center = (lo + hi) / 2 if center is None else center
        half_extents = (hi - lo) / 2 + grow if half_extents is None else half_extents
    center, half, rot = _box_tensors(op, center, half_extents, rotation, torch.float64)
    size = _face_size(op, resolution)
    h, w = size
    local = (verts - center) @ rot / half  # box-local, scaled to [-1, 1]^3
    M, S, T = face_axes(torch.float64)
    a = local @ S.T  # (V, 6)
    b = local @ T.T
    dep = (1 - local @ M.T) / 2  # inward depth fraction, 0 on the face
    uv = torch.stack([(a + 1) / 2 * w, (b + 1) / 2 * h], dim=-1)  # (V, 6, 2)
    tri_uv = uv[tris].permute(2, 0, 1, 3)  # (6, F, 3, 2)
    tri_depth = dep[tris].permute(2, 0, 1)  # (6, F, 3)
    zbuf, tri_buf, bary = _rasterize_orthographic(tri_uv, tri_depth, size)
    hit = (tri_buf >= 0) & (zbuf >= 0) & (zbuf <= 1)
    depth = torch.where(hit, zbuf, torch.ones_like(zbuf))
    safe_tri = tri_buf.clamp_min(0)
    corner = tris[safe_tri]  # (6, H, W, 3) vertex ids
    points = (bary[..., None] * verts[corner]).sum(-2)
    if vertex_colors is not None:
        vc = torch.as_tensor(vertex_colors).to(torch.float64)
        if vc.ndim != 2 or vc.shape[0] != verts.shape[0]:
            V.fail(op, "vertex_colors", f"of shape ({verts.shape[0]}, C)",
                   f"shape {tuple(vc.shape)}")
        color = (bary[..., None] * vc[corner]).sum(-2).permute(0, 3, 1, 2)
    elif color_fn is not None:
        values = _call_field(op, "color_fn", color_fn, points.reshape(-1, 3), None)
        color = values.reshape(6, h, w, -1).permute(0, 3, 1, 2)
    else:
        color = torch.ones(6, 3, h, w, dtype=torch.float64)
    keep = hit
    if max_slope is not None:
        # Depth jumps in world units against the texel spacing of the face.
        axis = torch.tensor(_AXIS_OF_FACE)
        full = (2 * half[axis])[:, None, None]
        world_depth = depth * full
        for dim, spacing in ((1, 2 * half / h), (2, 2 * half / w)):
            sp = torch.stack([spacing[(ax + 1) % 3].minimum(spacing[(ax + 2) % 3])
                              for ax in _AXIS_OF_FACE])[:, None, None]
            n = depth.shape[dim] - 1
            zp, zq = world_depth.narrow(dim, 0, n), world_depth.narrow(dim, 1, n)
            both = hit.narrow(dim, 0, n) & hit.narrow(dim, 1, n)
            gap = both & ((zq - zp).abs() > max_slope * sp)
            cut = torch.zeros_like(keep)
            cut.narrow(dim, 0, n).logical_or_(gap & (zp > zq))
            cut.narrow(dim, 1, n).logical_or_(gap & (zq > zp))
            keep = keep & ~cut
    normal = None
    if normals:
        p0, p1, p2 = (verts[tris[:, k]] for k in range(3))
        face_n = torch.cross(p1 - p0, p2 - p0, dim=-1)  # area-weighted
        vert_n = torch.zeros_like(verts).index_add_(0, tris.reshape(-1),
                                                    face_n.repeat_interleave(3, dim=0))
        n = (bary[..., None] * vert_n[corner]).sum(-2)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        tangent = _tangent_normals(n, rot)
        # Orient toward the face's viewer (tangent z along the inward height must be <= 0).
        normal = torch.where(tangent[:, 2:3] > 0, -tangent, tangent)
    if not bool(keep.any()):
        V.fail(op, "vertices", "a mesh with triangles inside the box",
               "no texel covered", "check center/half_extents")
    faces = _faces_from_layers(depth, keep, color, normal, dtype)
    return ReliefObject(center.to(dtype), half.to(dtype), rot.to(dtype), faces)
