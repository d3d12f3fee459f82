"""The box of a relief object and its geometry (Oliveira et al. 2000, section 4).

A :class:`ReliefObject` is a box (``center``, ``half_extents``, ``rotation``) with one relief
texture per face. Each face stores the object's surface as seen orthographically from that
face: its displacement is the depth *inward* from the face, as a fraction of the box's full
extent along that axis. This module holds the type, the face layout and the geometry the
renderer and the builders share (frames, surface points, sampling quality, the faces a
camera is in front of); :mod:`reliefops.objects.rendering` draws objects and
:mod:`reliefops.objects.builders` makes them.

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

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from reliefops import _validation as V
from reliefops.engines import object_cpu
from reliefops.ops.cubemap import FACE_BASIS, FACE_NAMES
from reliefops.types import Camera, ReliefFrame, ReliefTexture, _as_tensor

__all__ = [
    "FACE_NAMES",
    "ReliefObject",
    "face_axes",
    "face_directions",
    "face_frames",
    "face_points",
    "face_sampling",
    "visible_faces",
]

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

    def repeat_interleave(self, repeats: int) -> ReliefObject:
        """Every batch item ``repeats`` times in a row (item ``b`` at ``b * repeats + k``);
        a batch of 1 stays 1."""
        if self.batch == 1:
            return self
        return ReliefObject(V.repeat_batch(self.center, repeats),
                            V.repeat_batch(self.half_extents, repeats),
                            V.repeat_batch(self.rotation, repeats),
                            [face.repeat_interleave(repeats) for face in self.faces])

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


def _camera_in_box_cpu(obj: ReliefObject, cam: Camera, batch: int):
    """:func:`reliefops.engines.object_cpu.camera_in_box` of CPU tensors (detached):
    ``(eyes (Bc, 3), local (B, 3), heights (B, 6))`` float64 NumPy arrays, or None where the
    tensors are not all on the CPU or numba is missing."""
    tensors = (cam.R, cam.t, obj.center, obj.rotation, obj.half_extents)
    if not (object_cpu.AVAILABLE and all(x.device.type == "cpu" for x in tensors)):
        return None
    arrays = [x.detach() if x.dtype in (torch.float32, torch.float64) else x.detach().double()
              for x in tensors]
    return object_cpu.camera_in_box(*(x.numpy() for x in arrays), batch)


def _camera_local(obj: ReliefObject, cam: Camera) -> torch.Tensor:
    """``(B, 3)`` float64 camera centres in the box's local frame, ``R_box^T (C - c)`` with
    ``C = -R^T t``, computed in float64 from the values given (detached: the faces a camera
    sees are decisions, with no gradient).

    On the CPU one compiled call (:func:`_camera_in_box_cpu`): these few 3-vector products,
    as torch or NumPy ops, cost a render of an object more than its composite did (each
    small op's dispatch, with the render's kernels between calls, took 15-100 us)."""
    batch = V.check_batch("render_object", {"obj": obj.batch, "cam": cam.batch})
    compiled = _camera_in_box_cpu(obj, cam, batch)
    if compiled is not None:
        return torch.from_numpy(compiled[1])
    R, t, center, rotation = (x.detach().to(torch.float64)
                              for x in (cam.R, cam.t, obj.center, obj.rotation))
    eye = -(R.transpose(-1, -2) @ t[..., None])[..., 0]
    rel = V.broadcast_batch(eye, batch) - V.broadcast_batch(center, batch)
    return (V.broadcast_batch(rotation, batch).transpose(-1, -2) @ rel[..., None])[..., 0]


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
    # h < 0 exactly when sign * local > half: half - sign * local of two distinct floats
    # keeps the sign of the exact difference, and 2 half > 0
    return _camera_heights(obj, cam) < 0


def _camera_heights(obj: ReliefObject, cam: Camera) -> torch.Tensor:
    """``(B, 6)`` each camera's height in each face's (inward) frame, in units of the box's
    full extent along the face's axis: ``< 0`` outside the face's plane (a face it is in
    front of), ``(0, 1)`` between that plane and the opposite one, ``> 1`` beyond the
    opposite plane; float64 (see :func:`_camera_local`).  On the CPU one compiled call
    (:func:`reliefops.engines.object_cpu.camera_in_box`)."""
    compiled = _camera_in_box_cpu(
        obj, cam, V.check_batch("render_object", {"obj": obj.batch, "cam": cam.batch}))
    if compiled is not None:
        return torch.from_numpy(compiled[2])
    local = _camera_local(obj, cam)
    half = V.broadcast_batch(obj.half_extents.detach(), local.shape[0]).to(local.dtype)
    axis = torch.tensor(_AXIS_OF_FACE, device=local.device)
    sign = torch.tensor(_SIGN_OF_FACE, dtype=local.dtype, device=local.device)
    return (half[:, axis] - sign * local[:, axis]) / (2 * half[:, axis])
