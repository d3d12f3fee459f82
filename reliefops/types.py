"""The data of reliefops: relief textures, frames, cameras, cube maps, lights and results.

All are dataclasses of tensors, validated on construction (see :mod:`reliefops._validation`).
They carry no behaviour beyond convenience constructors and conversions; the work is done by
the pure functions in :mod:`reliefops.ops`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import cv2
import numpy as np
import torch

from reliefops import _cubemap, _cubemip
from reliefops import _validation as V

__all__ = [
    "ReliefTexture",
    "ReliefFrame",
    "Camera",
    "CubeMap",
    "DirectionalLight",
    "PointLight",
    "RenderResult",
]


def _trusted(cls, *values):
    """Build a dataclass from already-validated values without re-validating them.

    ``expand`` and ``to`` of a validated object cannot make it invalid, and re-running the
    checks (determinants, norms, host syncs) on every internal broadcast would dominate the
    cost of a small render.
    """
    obj = object.__new__(cls)
    for f, value in zip(fields(cls), values, strict=True):
        object.__setattr__(obj, f.name, value)
    return obj


def _common_batch(sizes: list[int]) -> int:
    """The batch a set of (validated, broadcast-compatible) batch sizes has: the size that is
    not 1, else 1.  Not ``max``: a batch of 0 broadcasts a batch of 1 to 0."""
    others = [int(s) for s in sizes if s != 1]
    return others[0] if others else 1


def _as_tensor(x, dtype=None) -> torch.Tensor:
    """Sequences and NumPy arrays become tensors; tensors pass through untouched."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, (list, tuple)) or hasattr(x, "__array__"):
        try:
            t = torch.as_tensor(x)
        except (TypeError, ValueError, RuntimeError):
            return x  # strings, None, ragged lists: the caller's check_tensor names it
        if t.is_complex():
            return t  # never cast silently to real: the caller's dtype check names it
        if not t.is_floating_point():
            t = t.to(dtype or torch.get_default_dtype())
        return t
    return x


def _opencv_vectors(op: str, arg: str, value) -> np.ndarray:
    """OpenCV's ``rvec`` / ``tvec`` (NumPy or torch; ``(3,)``, ``(3, 1)`` or ``(B, 3)``) as a
    float64 ``(B, 3)`` array."""
    V.check_real(op, arg, value, "a vector of 3 real floats")
    try:
        array = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value,
                           dtype=np.float64)
    except (TypeError, ValueError, RuntimeError):
        V.fail(op, arg, "a vector of 3 floats (NumPy or torch; (3,), (3, 1) or (B, 3))",
               V._describe(value), kind=V.ReliefTypeError)
    if array.size == 0 or array.size % 3:
        V.fail(op, arg, "of shape (3,), (3, 1) or (B, 3)", f"shape {array.shape}")
    return array.reshape(-1, 3)


@dataclass
class ReliefTexture:
    """A relief texture: per-texel colour and displacement, optional normals and mask.

    Args:
        color: ``(B, C, H, W)`` float texel colours (any channel count).
        displacement: ``(B, 1, H, W)`` heights in ``[0, 1]`` above the base plane, as a
            fraction of the frame's ``height`` vector.
        normal: optional ``(B, 3, H, W)`` tangent-frame unit normals (x along ``u_axis``,
            y along ``v_axis``, z along ``height``); normalised on use.
        mask: optional ``(B, 1, H, W)`` bool, False where the texel is empty (never drawn,
            never stretched into).
        offset: optional ``(B, 2, H, W)`` lateral vertex offsets in texels (``u`` first), each
            in ``[-1, 1]``: ``method="mesh"`` places the vertex of texel ``(u, v)`` at
            ``(u + offset_u, v + offset_v)`` (its displacement and attributes unchanged), so a
            rim can end between texel centres (:func:`reliefops.objects.object_from_sdf`
            puts a face's rim vertices on the silhouette). The other methods ignore it.

    Texel ``(row i, col j)`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)``.

    Example:
        >>> tex = ReliefTexture(torch.rand(1, 3, 8, 8), torch.zeros(1, 1, 8, 8))
        >>> tex.size
        (8, 8)
    """

    color: torch.Tensor
    displacement: torch.Tensor
    normal: torch.Tensor | None = None
    mask: torch.Tensor | None = None
    offset: torch.Tensor | None = None

    def __post_init__(self) -> None:
        op = "ReliefTexture"
        color = V.check_image(op, "color", self.color)
        # an empty texture has no texel to draw; every op would fail deep inside
        V.check_nonempty_image(op, "color", color)
        V.check_finite(op, "color", color)
        disp = V.check_image(op, "displacement", self.displacement, channels=1)
        V.check_same_size(op, "displacement", disp, color)
        V.check_finite(op, "displacement", disp)
        if disp.numel():
            lo, hi = float(disp.detach().min()), float(disp.detach().max())
            if lo < 0.0 or hi > 1.0:
                V.fail(op, "displacement", "in [0, 1] (a fraction of the frame's `height`)",
                       f"values in [{lo:.4g}, {hi:.4g}]",
                       "normalise it, e.g. d / d.max(), and scale the frame's `height` instead")
        sizes = {"color": color.shape[0], "displacement": disp.shape[0]}
        if self.normal is not None:
            normal = V.check_image(op, "normal", self.normal, channels=3)
            V.check_same_size(op, "normal", normal, color)
            V.check_finite(op, "normal", normal)
            sizes["normal"] = normal.shape[0]
        if self.mask is not None:
            mask = V.check_image(op, "mask", self.mask, channels=1, float_only=False)
            if mask.dtype != torch.bool:
                V.fail(op, "mask", "a bool tensor", f"dtype {mask.dtype}",
                       "use mask > 0.5", V.ReliefTypeError)
            V.check_same_size(op, "mask", mask, color)
            sizes["mask"] = mask.shape[0]
        if self.offset is not None:
            offset = V.check_image(op, "offset", self.offset, channels=2)
            V.check_same_size(op, "offset", offset, color)
            V.check_finite(op, "offset", offset)
            if offset.numel() and float(offset.abs().max()) > 1.0:
                V.fail(op, "offset", "within [-1, 1] texels (a vertex stays within its cells)",
                       f"max |offset| {float(offset.abs().max()):.4g}")
            sizes["offset"] = offset.shape[0]
        V.check_batch(op, sizes)
        # Every op takes its dtype from the texture and mixes the fields in one computation:
        # a float64 displacement under float32 colour would silently change the output dtype.
        for name in ("displacement", "normal", "mask", "offset"):
            value = getattr(self, name)
            if value is None:
                continue
            if name != "mask" and value.dtype != color.dtype:
                V.fail(op, name, f"of the same dtype as `color` ({color.dtype})",
                       f"dtype {value.dtype}", f"cast it with .to({color.dtype})",
                       V.ReliefTypeError)
            if value.device != color.device:
                V.fail(op, name, f"on the same device as `color` ({color.device})",
                       f"device {value.device}", f"move it with .to({str(color.device)!r})")

    @property
    def batch(self) -> int:
        """The batch size (the fields' common batch size; a field of batch 1 broadcasts)."""
        sizes = [self.color.shape[0], self.displacement.shape[0]]
        sizes += [t.shape[0] for t in (self.normal, self.mask, self.offset) if t is not None]
        return _common_batch(sizes)

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` in texels."""
        return int(self.color.shape[-2]), int(self.color.shape[-1])

    @property
    def dtype(self) -> torch.dtype:
        return self.color.dtype

    @property
    def device(self) -> torch.device:
        return self.color.device

    def to(self, *args, **kwargs) -> ReliefTexture:
        """Move/cast every tensor like ``Tensor.to`` (the mask keeps its bool dtype).

        Raises:
            ReliefValueError: a device that is not available here (``"cuda"`` without
                CUDA) or ``"meta"``.
            ReliefTypeError: a dtype other than float32 / float64.
        """
        V.check_move_target("ReliefTexture.to", args, kwargs)

        def move(t, keep_dtype=False):
            if t is None:
                return None
            if keep_dtype:
                moved = t.to(*args, **kwargs)
                return moved.to(torch.bool)
            return t.to(*args, **kwargs)
        return _trusted(ReliefTexture, move(self.color), move(self.displacement),
                        move(self.normal), move(self.mask, keep_dtype=True), move(self.offset))

    def repeat_interleave(self, repeats: int) -> ReliefTexture:
        """Every batch item ``repeats`` times in a row (item ``b`` at ``b * repeats + k``); a
        batch of 1 stays 1 (it broadcasts)."""
        return _trusted(ReliefTexture, *(V.repeat_batch(getattr(self, f.name), repeats)
                                         for f in fields(self)))


@dataclass
class ReliefFrame:
    """Places a relief texture in the world.

    ``X(u, v, d) = origin + (u / W) * u_axis + (v / H) * v_axis + d * height``, with
    ``(u, v)`` in texels and ``d`` the displacement in ``[0, 1]``.  Each field is ``(B, 3)``
    or ``(3,)`` (broadcast).  The front side is the side ``height`` points to.

    Example:
        >>> frame = ReliefFrame(torch.zeros(3), torch.tensor([1., 0, 0]),
        ...                     torch.tensor([0., 1, 0]), torch.tensor([0., 0, -0.2]))
        >>> frame.batch
        1
    """

    origin: torch.Tensor
    u_axis: torch.Tensor
    v_axis: torch.Tensor
    height: torch.Tensor

    def __post_init__(self) -> None:
        op = "ReliefFrame"
        vecs = {}
        for f in fields(self):
            value = _as_tensor(getattr(self, f.name))
            vecs[f.name] = V.check_vec3(op, f.name, value)
            object.__setattr__(self, f.name, vecs[f.name])
        V.check_batch(op, {n: v.shape[0] for n, v in vecs.items()})
        u, v, h = (vecs[n].double() for n in ("u_axis", "v_axis", "height"))
        for name, vec in (("u_axis", u), ("v_axis", v), ("height", h)):
            if bool((vec.norm(dim=-1) == 0).any()):
                V.fail(op, name, "a non-zero vector", vec.tolist())
        normal = torch.cross(u, v, dim=-1)
        sin_uv = normal.norm(dim=-1) / (u.norm(dim=-1) * v.norm(dim=-1))
        if bool((sin_uv < 1e-6).any()):
            V.fail(op, "u_axis, v_axis", "non-parallel (they span the base plane)",
                   f"|sin(angle)| = {sin_uv.min().item():.3g}")
        sin_h = (normal * h).sum(-1).abs() / (normal.norm(dim=-1) * h.norm(dim=-1))
        if bool((sin_h < 1e-6).any()):
            V.fail(op, "height", "out of the base plane (normally perpendicular to it)",
                   f"|cos(angle to the normal)| = {sin_h.min().item():.3g}")

    @property
    def batch(self) -> int:
        return _common_batch([self.origin.shape[0], self.u_axis.shape[0],
                              self.v_axis.shape[0], self.height.shape[0]])

    def expand(self, batch: int) -> ReliefFrame:
        """The frame with every field broadcast to ``(batch, 3)``."""
        return _trusted(ReliefFrame, *(V.broadcast_batch(getattr(self, f.name), batch)
                                       for f in fields(self)))

    def to(self, *args, **kwargs) -> ReliefFrame:
        """Move/cast every field like ``Tensor.to`` (checked as :meth:`ReliefTexture.to`)."""
        V.check_move_target("ReliefFrame.to", args, kwargs)
        return _trusted(ReliefFrame, *(getattr(self, f.name).to(*args, **kwargs)
                                       for f in fields(self)))

    def repeat_interleave(self, repeats: int) -> ReliefFrame:
        """Every batch item ``repeats`` times in a row; a batch of 1 stays 1."""
        return _trusted(ReliefFrame, *(V.repeat_batch(getattr(self, f.name), repeats)
                                       for f in fields(self)))

    @property
    def normal(self) -> torch.Tensor:
        """``(B, 3)`` unit normal of the base plane on the front side (along ``height``)."""
        n = torch.cross(self.u_axis, self.v_axis, dim=-1)
        n = n / n.norm(dim=-1, keepdim=True)
        sign = torch.sign((n * self.height).sum(-1, keepdim=True))
        return n * sign

    @staticmethod
    def from_quad(center, size, height_scale=0.2, rotation=None) -> ReliefFrame:
        """An axis-aligned (or rotated) quad: ``size = (width, height)`` in world units.

        The quad lies in the world ``z = center_z`` plane with ``u`` along +x, ``v`` along +y,
        and the relief rising toward ``-z`` scaled by ``height_scale``; ``rotation``
        (``(3, 3)``) rotates the three axes about ``center``.

        Raises:
            ReliefTypeError: ``center`` / ``rotation`` not tensors or sequences of floats,
                ``size`` not a pair, ``height_scale`` not a number.
            ReliefValueError: wrong shapes, non-finite values, a zero width, height or
                ``height_scale``.
        """
        op = "ReliefFrame.from_quad"
        center = V.check_vec3(op, "center", _as_tensor(center, torch.float32))
        dtype, device = center.dtype, center.device
        if isinstance(size, (torch.Tensor, np.ndarray)) and size.ndim == 1:
            size = size.tolist()
        if not isinstance(size, (tuple, list)) or len(size) != 2:
            V.fail(op, "size", "a (width, height) pair of finite non-zero numbers (world "
                   "units)", V._describe(size), kind=V.ReliefTypeError)
        width, heightw = (V.check_finite_float(op, "size", s, nonzero=True) for s in size)
        scale = V.check_finite_float(op, "height_scale", height_scale, nonzero=True)
        u = torch.tensor([width, 0.0, 0.0], dtype=dtype, device=device)
        v = torch.tensor([0.0, heightw, 0.0], dtype=dtype, device=device)
        f = torch.tensor([0.0, 0.0, -scale], dtype=dtype, device=device)
        if center.shape[0] == 1:
            center = center[0]  # a single quad keeps the (3,) fields it always had
        if rotation is not None:
            rotation = V.check_mat3(op, "rotation", _as_tensor(rotation)).to(dtype=dtype,
                                                                             device=device)
            if rotation.shape[0] == 1:
                rotation = rotation[0]
            u, v, f = rotation @ u, rotation @ v, rotation @ f
        return ReliefFrame(center - 0.5 * u - 0.5 * v, u, v, f)


@dataclass
class Camera:
    """A pinhole camera in OpenCV's convention.

    ``x_cam = R @ X + t``, ``pixel = K @ x_cam / z``; +z forward, +y down, pixel centres at
    integer coordinates.  ``K``, ``R`` are ``(B, 3, 3)`` (or ``(3, 3)``), ``t`` is ``(B, 3)``
    (or ``(3,)``), ``size`` is the image's ``(height, width)``.

    Example:
        >>> K = torch.tensor([[100., 0, 63.5], [0, 100., 63.5], [0, 0, 1]])
        >>> cam = Camera.look_at([0., 0, -3], [0., 0, 0], [0., -1, 0], K, size=(128, 128))
        >>> cam.center + 0.0  # + 0.0 turns the -0.0 of R^T t into 0.0
        tensor([[ 0.,  0., -3.]])
    """

    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    size: tuple[int, int]

    def __post_init__(self) -> None:
        op = "Camera"
        K = V.check_intrinsics(op, "K", _as_tensor(self.K))
        R = V.check_mat3(op, "R", _as_tensor(self.R))
        t = V.check_vec3(op, "t", _as_tensor(self.t))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "size", V.check_size(op, "size", self.size))
        V.check_batch(op, {"K": K.shape[0], "R": R.shape[0], "t": t.shape[0]})
        Rd = R.detach().double()  # a check, not part of a gradient
        eye = torch.eye(3, dtype=torch.float64)
        # An empty batch (B = 0) has nothing to check; amax of an empty tensor would raise.
        err = (Rd @ Rd.transpose(-1, -2) - eye).abs().amax() if Rd.numel() else Rd.new_zeros(())
        det_r = torch.linalg.det(Rd)
        if float(err) > 1e-3 or bool((det_r < 0).any()):
            V.fail(op, "R", "a rotation matrix (orthonormal, det +1)",
                   f"|R R^T - I| = {float(err):.3g} and det(R) = {float(det_r.min()):.3g}")

    @property
    def batch(self) -> int:
        return _common_batch([self.K.shape[0], self.R.shape[0], self.t.shape[0]])

    @property
    def center(self) -> torch.Tensor:
        """``(B, 3)`` camera centre in world coordinates, ``C = -R^T t``."""
        return -(self.R.transpose(-1, -2) @ self.t[..., None])[..., 0]

    @property
    def forward(self) -> torch.Tensor:
        """``(B, 3)`` viewing axis (camera +z) in world coordinates."""
        return self.R[:, 2, :]

    def expand(self, batch: int) -> Camera:
        return _trusted(Camera, V.broadcast_batch(self.K, batch), V.broadcast_batch(self.R, batch),
                        V.broadcast_batch(self.t, batch), self.size)

    def to(self, *args, **kwargs) -> Camera:
        """Move/cast ``K``, ``R``, ``t`` like ``Tensor.to`` (checked as
        :meth:`ReliefTexture.to`)."""
        V.check_move_target("Camera.to", args, kwargs)
        return _trusted(Camera, self.K.to(*args, **kwargs), self.R.to(*args, **kwargs),
                        self.t.to(*args, **kwargs), self.size)

    def with_principal_offset(self, offsets: torch.Tensor) -> Camera:
        """The cameras with the principal point moved by ``-offsets`` ``(B, 2)`` pixels
        (``x`` first): each sees the image point ``(x + ox, y + oy)`` at its pixel
        ``(x, y)``.  Still a valid camera, so it is not validated again."""
        shift = torch.zeros_like(self.K)
        shift[:, :2, 2] = offsets.to(self.K.dtype)
        return _trusted(Camera, self.K - shift, self.R, self.t, self.size)

    def repeat_interleave(self, repeats: int) -> Camera:
        """Every batch item ``repeats`` times in a row; a batch of 1 stays 1."""
        return _trusted(Camera, V.repeat_batch(self.K, repeats), V.repeat_batch(self.R, repeats),
                        V.repeat_batch(self.t, repeats), self.size)

    def with_size(self, size: tuple[int, int]) -> Camera:
        return replace(self, size=size)

    @staticmethod
    def look_at(eye, target, up, K, size) -> Camera:
        """A camera at ``eye`` looking at ``target``; ``up`` is the world direction that
        appears up in the image (image +y is down, so the camera's y axis is ``-up``).

        Each of ``eye``, ``target``, ``up`` is ``(B, 3)`` or ``(3,)``; ``K`` is ``(B, 3, 3)``
        or ``(3, 3)``.
        """
        op = "Camera.look_at"
        eye = V.check_vec3(op, "eye", _as_tensor(eye))
        target = V.check_vec3(op, "target", _as_tensor(target))
        up = V.check_vec3(op, "up", _as_tensor(up))
        K = V.check_mat3(op, "K", _as_tensor(K))
        batch = V.check_batch(op, {"eye": eye.shape[0], "target": target.shape[0],
                                   "up": up.shape[0], "K": K.shape[0]})
        dtype = torch.promote_types(eye.dtype, K.dtype)
        eye, target, up = (V.broadcast_batch(x, batch).to(dtype) for x in (eye, target, up))
        forward = target - eye
        if bool((forward.norm(dim=-1) == 0).any()):
            V.fail(op, "target", "different from `eye`", "target == eye")
        forward = forward / forward.norm(dim=-1, keepdim=True)
        right = torch.cross(forward, up, dim=-1)
        if bool((right.norm(dim=-1) < 1e-9 * up.norm(dim=-1).clamp_min(1e-300)).any()):
            V.fail(op, "up", "not parallel to the viewing direction", up.tolist())
        right = right / right.norm(dim=-1, keepdim=True)
        down = torch.cross(forward, right, dim=-1)
        R = torch.stack([right, down, forward], dim=-2)
        t = -(R @ eye[..., None])[..., 0]
        return Camera(K.to(dtype), R, t, size)

    # -- interop ---------------------------------------------------------------------------
    @staticmethod
    def from_opencv(K, rvec, tvec, size) -> Camera:
        """From OpenCV's ``K``, Rodrigues ``rvec`` and ``tvec`` (NumPy or torch; ``(3,)``,
        ``(3, 1)`` or batched ``(B, 3)``)."""
        op = "Camera.from_opencv"
        rv = _opencv_vectors(op, "rvec", rvec)
        tv = _opencv_vectors(op, "tvec", tvec)
        if not np.isfinite(rv).all():
            V.fail(op, "rvec", "finite", f"{int((~np.isfinite(rv)).sum())} non-finite value(s)")
        Rs = np.stack([cv2.Rodrigues(r)[0] for r in rv])  # tiny per-camera loop at the boundary
        Kt = V.check_tensor(op, "K", _as_tensor(K))
        if Kt.is_complex():
            V.fail(op, "K", "a real (float or integer) matrix", f"dtype {Kt.dtype}",
                   kind=V.ReliefTypeError)
        dtype = Kt.dtype if Kt.is_floating_point() else torch.float64
        return Camera(Kt.to(dtype), torch.from_numpy(Rs).to(dtype),
                      torch.from_numpy(tv).to(dtype), size)

    def to_opencv(self):
        """``(K, rvec, tvec)`` as NumPy float64 arrays, ``(B,3,3)``, ``(B,3)``, ``(B,3)``."""
        Rs = self.R.detach().cpu().double().numpy()
        rvecs = np.stack([cv2.Rodrigues(R)[0].reshape(3) for R in Rs])
        return (self.K.detach().cpu().double().numpy(), rvecs,
                self.t.detach().cpu().double().numpy())

    @staticmethod
    def from_kornia(camera) -> Camera:
        """From a ``kornia.geometry.camera.PinholeCamera`` (4x4 intrinsics/extrinsics)."""
        K = camera.intrinsics[:, :3, :3]
        E = camera.extrinsics
        size = (int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0]))
        return Camera(K, E[:, :3, :3], E[:, :3, 3], size)

    def to_kornia(self):
        """A ``kornia.geometry.camera.PinholeCamera`` with the same intrinsics and pose."""
        # Imported here, not at the top: kornia adds ~0.3 s to `import reliefops`, and only
        # this conversion needs it.
        from kornia.geometry.camera import PinholeCamera

        batch = self.batch
        cam = self.expand(batch)
        intr = torch.eye(4, dtype=cam.K.dtype, device=cam.K.device).repeat(batch, 1, 1)
        intr[:, :3, :3] = cam.K
        extr = torch.eye(4, dtype=cam.R.dtype, device=cam.R.device).repeat(batch, 1, 1)
        extr[:, :3, :3] = cam.R
        extr[:, :3, 3] = cam.t
        h, w = self.size
        return PinholeCamera(intr, extr, torch.full((batch,), float(h), dtype=cam.K.dtype),
                             torch.full((batch,), float(w), dtype=cam.K.dtype))


@dataclass
class CubeMap:
    """An environment as a cube map: ``faces`` is ``(B, 6, C, S, S)``.

    Faces in OpenGL order +X, -X, +Y, -Y, +Z, -Z with OpenGL's per-face ``(s, t)``
    orientation; row 0 of a face is ``t = 0``.  See :mod:`reliefops.ops.cubemap`.
    """

    faces: torch.Tensor

    def __post_init__(self) -> None:
        faces = _cubemap.check_faces("CubeMap", "faces", self.faces)
        # once here, not in check_faces: the ops that take faces run on validated cube maps
        V.check_finite("CubeMap", "faces", faces)

    @property
    def batch(self) -> int:
        return int(self.faces.shape[0])

    @property
    def face_size(self) -> int:
        return int(self.faces.shape[-1])

    def sample(self, directions: torch.Tensor) -> torch.Tensor:
        """Colours seen along world ``directions`` ``(B, 3, h, w)`` -> ``(B, C, h, w)``,
        bilinear and seamless across face edges; zero directions give zeros."""
        return _cubemap.sample_cubemap(self.faces, directions)

    @staticmethod
    def from_latlong(image: torch.Tensor, face_size: int | None = None,
                     rotation: torch.Tensor | None = None) -> CubeMap:
        """From a lat-long ``(B, C, Hl, 2 Hl)`` map in OpenImageIO's y-up convention.

        ``rotation`` (optional ``(3, 3)`` or ``(B, 3, 3)``) places the map in the world,
        ``world = R @ map direction``; build it with
        :func:`reliefops.environment_rotation`, e.g. ``environment_rotation(up=(0, -1,
        0))`` to show a sky-up map's sky toward world ``-y``."""
        return CubeMap(_cubemap.latlong_to_cubemap(image, face_size, rotation))

    def rotated(self, rotation: torch.Tensor) -> CubeMap:
        """This environment turned by ``rotation`` ``(3, 3)`` or ``(B, 3, 3)``: what it
        showed along ``e`` it shows along ``R e`` (one bilinear resampling; see
        :func:`reliefops.ops.cubemap.rotate_cubemap`).  A batch of rotations gives a batch
        of cube maps."""
        return _trusted(CubeMap, _cubemap.rotate_cubemap(self.faces, rotation))

    def prefiltered(self, roughness: float, face_size: int | None = None) -> CubeMap:
        """This environment as a rough mirror reflects it: convolved with the Phong lobe of
        ``roughness`` in ``[0, 1]`` (:func:`reliefops.ops.cubemap.prefilter_cubemap`;
        ``render(..., roughness=r)`` does this itself and caches it)."""
        return _trusted(CubeMap, _cubemip.prefilter_cubemap(self.faces, roughness, face_size))

    def to_latlong(self, height: int | None = None) -> torch.Tensor:
        """The lat-long ``(B, C, height, 2 height)`` map (OpenImageIO's y-up convention)."""
        return _cubemap.cubemap_to_latlong(self.faces, height)

    def to(self, *args, **kwargs) -> CubeMap:
        """Move/cast the faces like ``Tensor.to`` (checked as :meth:`ReliefTexture.to`)."""
        V.check_move_target("CubeMap.to", args, kwargs)
        return CubeMap(self.faces.to(*args, **kwargs))

    def repeat_interleave(self, repeats: int) -> CubeMap:
        """Every batch item ``repeats`` times in a row; a batch of 1 stays 1."""
        return _trusted(CubeMap, V.repeat_batch(self.faces, repeats))


@dataclass
class DirectionalLight:
    """A light at infinity: ``direction`` ``(B, 3)`` points from the surface toward the
    light (normalised on use), ``color`` ``(B, 3)`` its radiance; Lambert is
    ``albedo * color * max(0, N . direction)``."""

    direction: torch.Tensor
    color: torch.Tensor

    def __post_init__(self) -> None:
        op = "DirectionalLight"
        d = V.check_vec3(op, "direction", _as_tensor(self.direction))
        c = V.check_vec3(op, "color", _as_tensor(self.color))
        if bool((d.norm(dim=-1) == 0).any()):
            V.fail(op, "direction", "a non-zero vector", d.tolist())
        V.check_batch(op, {"direction": d.shape[0], "color": c.shape[0]})
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "color", c)


@dataclass
class PointLight:
    """A point light at world ``position`` ``(B, 3)`` with ``color`` ``(B, 3)``; its
    intensity falls off as ``1 / (1 + attenuation * distance^2)`` (0: no falloff)."""

    position: torch.Tensor
    color: torch.Tensor
    attenuation: float = 0.0

    def __post_init__(self) -> None:
        op = "PointLight"
        p = V.check_vec3(op, "position", _as_tensor(self.position))
        c = V.check_vec3(op, "color", _as_tensor(self.color))
        V.check_batch(op, {"position": p.shape[0], "color": c.shape[0]})
        if not (V.check_finite_float(op, "attenuation", self.attenuation) >= 0):
            V.fail(op, "attenuation", ">= 0", repr(self.attenuation))
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "color", c)


@dataclass
class RenderResult:
    """What :func:`reliefops.render` returns.

    Attributes:
        color: ``(B, C, h, w)``, 0 where empty.
        depth: ``(B, 1, h, w)`` camera-space z, ``+inf`` where empty.
        mask: ``(B, 1, h, w)`` bool, True where relief is seen.
        coords: ``(B, 2, h, w)`` source texel ``(u, v)`` seen at each pixel, NaN where empty
            (:func:`reliefops.warp_frame`: the source pixel ``(x, y)``, OpenCV's convention).
        normal: optional ``(B, 3, h, w)`` world-space unit normals, 0 where empty.
        face: optional ``(B, 1, h, w)`` int64 face index for objects (-1 where empty).
        filled: optional ``(B, 1, h, w)`` bool, True where an op filled a hole on request
            (:func:`reliefops.warp_frame` with ``fill``); those pixels are False in ``mask``.
        coverage: optional ``(B, 1, h, w)`` float in ``[0, 1]``, the fraction of a pixel's
            sub-pixel samples that drew relief (``render(samples=S)``); read it as
            :attr:`alpha`.
    """

    color: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    coords: torch.Tensor
    normal: torch.Tensor | None = None
    face: torch.Tensor | None = None
    filled: torch.Tensor | None = None
    coverage: torch.Tensor | None = None

    @property
    def alpha(self) -> torch.Tensor:
        """``(B, 1, h, w)`` coverage in ``[0, 1]``: the sub-pixel samples' coverage of an
        antialiased render, else the mask as a float."""
        if self.coverage is not None:
            return self.coverage
        return self.mask.to(self.color.dtype)
