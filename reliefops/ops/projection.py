"""The view of a relief texture from a camera: the set-up every visibility engine shares.

One function, :func:`relief_projection`, computes what the mesh and splat engines need before they
touch a texel: the projection of texel space to homogeneous pixels, the camera's height
above the base plane, which side it sees, the front-face sign of the warped grid and the
near plane.  It is written once over the array namespace of its inputs (torch tensors,
differentiable in the frame and the camera, or NumPy arrays).  The compiled kernels' set-up
runs its compiled restatement, :func:`compiled_projection`
(:func:`reliefops.engines.projection_cpu.relief_view`): as NumPy ops it was some thirty
small ops, which right after a render cost a tenth of the kernel's time; as one compiled
call it is a few microseconds.  The restatement keeps this function's products, sums,
thresholds and decisions, and tests/engines/test_projection_cpu.py holds it to this
function in float64 torch, to a few ulps, over random frames and cameras.

Convention:
    Texel ``(u, v)`` with displacement ``d`` is the world point
    ``X = origin + (u / W) u_axis + (v / H) v_axis + d height`` (``u`` first, texels; OpenCV
    cameras ``x_cam = R X + t``, ``K``'s last row ``[0, 0, 1]``).  Its homogeneous pixel is
    ``K x_cam = c0 + u c1 + v c2 + d c3``, whose third component is the camera ``z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from reliefops.engines import projection_cpu

__all__ = ["ReliefProjection", "relief_projection", "compiled_projection", "NEAR_FRACTION"]

# The near plane, as a fraction of the frame's shortest u_axis: vertices nearer the camera
# than this have no pixel (a relative 1e-6 of the texture's size: far below any texel).
NEAR_FRACTION = 1e-6
# A camera within this fraction of `height` of the base plane is in it: rounding puts a
# camera placed exactly in the plane at |h| ~ 1e-17, on either side.
IN_PLANE_HEIGHT = 1e-9


@dataclass
class ReliefProjection:
    """What :func:`relief_projection` returns; arrays of the inputs' kind, batch ``B``.

    Attributes:
        coeffs: ``(B, 4, 3)`` rows ``c0, c1, c2, c3``: the homogeneous pixel of texel
            ``(u, v)`` at displacement ``d`` is ``c0 + u c1 + v c2 + d c3``.
        height: ``(B,)`` the camera's height ``h`` above the base plane, in units of the
            frame's ``height`` vector (``h > 0``: on the side it points to).
        in_front: ``(B,)`` bool, the camera strictly on the viewed side (``h * side > 1e-9``).
        front: ``(B,)`` +1 or -1, the sign of the signed area of the triangles the mesh
            draws (the flat quad's orientation in the view, times ``cull``), 0 where the
            camera does not see the viewed side.
        depth_rate: ``(B, 3)`` ``q`` with ``q . (x, y, 1)`` the rate at which the ray of
            pixel ``(x, y)`` (at unit camera depth) changes height, in units of ``height``:
            the point of displacement ``d`` on that ray is at camera depth
            ``(d - h) / (q . p)`` (computed on first use: only the splat needs it).
        near: the near plane (camera ``z``).
    """

    coeffs: object
    height: object
    in_front: object
    front: object
    near: float
    # what depth_rate is computed from: K, R and n = (a x b) / ((a x b) . f)
    _rate_inputs: tuple = ()
    _depth_rate: object = None

    @property
    def depth_rate(self):
        if self._depth_rate is None:
            K, R, normal, batch = self._rate_inputs
            xp = torch if isinstance(K, torch.Tensor) else np
            # q = n R^T K^-1: the third row of the basis' inverse, through the camera
            rate = _apply(xp.linalg.inv(K).swapaxes(-1, -2), _apply(R, normal))
            self._depth_rate = _to_batch(rate, batch, xp)
        return self._depth_rate


def _cross(a, b, xp):
    # np.cross and torch.linalg.cross differ in signature (and np.cross is slow on (B, 3)):
    # a x b = a[1:] b[2:] - ... as two products of rolled copies (two ops, not nine)
    a1, b1 = a[..., [1, 2, 0]], b[..., [1, 2, 0]]
    a2, b2 = a[..., [2, 0, 1]], b[..., [2, 0, 1]]
    return a1 * b2 - a2 * b1


def _apply(matrix, vector):
    """Batched ``matrix @ vector``, batch 1 broadcasting."""
    return (matrix @ vector[..., None])[..., 0]


def relief_projection(origin, u_axis, v_axis, height, K, R, t, tex_size: tuple[int, int],
                      side: int = 1, cull: float = 1.0, batch: int | None = None
                      ) -> ReliefProjection:
    """The projection of a relief texture's frame into a camera, and its visibility set-up.

    Args:
        origin, u_axis, v_axis, height: the frame's ``(B, 3)`` (or ``(1, 3)``) vectors.
        K, R, t: the camera's ``(B, 3, 3)``, ``(B, 3, 3)``, ``(B, 3)`` (batch 1 broadcasts).
        tex_size: ``(H, W)`` of the texture in texels.
        side: +1 (the camera on the side ``height`` points to) or -1.
        cull: +1 (draw the triangles facing the viewer) or -1 (those facing away).
        batch: the call's batch, where it is larger than the frame's and camera's (a batch
            of textures seen in one frame by one camera); default: theirs.

    All arrays are torch tensors or all NumPy arrays; the result is of the same kind and
    dtype (call it in float64: the side and front decisions compare with 1e-9).

    Returns:
        :class:`ReliefProjection`.

    Example:
        >>> import torch
        >>> view = relief_projection(torch.zeros(1, 3), torch.tensor([[1., 0, 0]]),
        ...                    torch.tensor([[0., 1, 0]]), torch.tensor([[0., 0, -1]]),
        ...                    torch.eye(3)[None], torch.eye(3)[None],
        ...                    torch.tensor([[0., 0, 2]]), (4, 4))
        >>> view.height, view.front
        (tensor([2.]), tensor([1.]))
    """
    xp = torch if isinstance(origin, torch.Tensor) else np
    rows, cols = tex_size
    KR = K @ R
    # c1, c2, c3 = K R (u_axis / W), K R (v_axis / H), K R height: one product with the basis
    basis = xp.stack([u_axis / cols, v_axis / rows, height], -1)  # columns a, b, f
    c0 = _apply(KR, origin) + _apply(K, t)
    coeffs = xp.concatenate([c0[:, None], (KR @ basis).swapaxes(-1, -2)], 1)  # (B, 4, 3)
    center = -_apply(R.swapaxes(-1, -2), t)
    batch = max(coeffs.shape[0], center.shape[0], batch or 0)
    # h = (a x b).(C - O) / (a x b).f: the camera centre C = -R^T t in the frame's basis.
    a_x_b = _cross(u_axis, v_axis, xp)
    facing = (a_x_b * height).sum(-1)
    safe_facing = xp.where(facing != 0, facing, xp.ones_like(facing))
    h = _to_batch((a_x_b * (center - origin)).sum(-1) / safe_facing, batch, xp)
    in_front = h * side > IN_PLANE_HEIGHT
    # Front-facing triangles keep the orientation of the flat quad seen from the viewer's
    # side: the sign of (a x b).f decides how the texel grid's handedness maps to the view.
    flat_sign = _to_batch(-xp.sign(facing) * (side * cull), batch, xp)
    front = xp.where(in_front, flat_sign, xp.zeros_like(flat_sign))
    # The near plane is a threshold (a decision, not a value with a gradient): detached, so
    # a frame that asks for a gradient does not warn on the conversion to a float.
    lengths = xp.sqrt((u_axis * u_axis).sum(-1))
    if xp is torch:
        lengths = lengths.detach()
    near = NEAR_FRACTION * float(lengths.min()) if batch else 0.0
    return ReliefProjection(coeffs=_to_batch(coeffs, batch, xp), height=h, in_front=in_front,
                            front=front, near=near,
                            _rate_inputs=(K, R, a_x_b / safe_facing[..., None], batch))


def compiled_projection(origin, u_axis, v_axis, height, K, R, t, tex_size: tuple[int, int],
                        side: int = 1, cull=1.0, batch: int | None = None
                        ) -> ReliefProjection:
    """:func:`relief_projection` of NumPy arrays (any float dtype, read as float64) by its
    compiled restatement, :func:`reliefops.engines.projection_cpu.relief_view`: the compiled
    kernels' set-up, one call of microseconds.  ``cull`` may be one value per view.  The
    result holds float64 NumPy arrays, its ``depth_rate`` computed with the rest.

    Example:
        >>> import numpy as np
        >>> view = compiled_projection(np.zeros((1, 3)), np.array([[1., 0, 0]]),
        ...                            np.array([[0., 1, 0]]), np.array([[0., 0, -1]]),
        ...                            np.eye(3)[None], np.eye(3)[None],
        ...                            np.array([[0., 0, 2]]), (4, 4))
        >>> view.height, view.front
        (array([2.]), array([1.]))
    """
    coeffs, h, in_front, front, near, depth_rate = projection_cpu.relief_view(
        origin, u_axis, v_axis, height, K, R, t, tex_size, side, cull, batch,
        IN_PLANE_HEIGHT, NEAR_FRACTION)
    return ReliefProjection(coeffs=coeffs, height=h, in_front=in_front, front=front,
                            near=near, _depth_rate=depth_rate)


def _to_batch(x, batch: int, xp):
    """``x`` broadcast to ``batch`` items (a view; no copy where it has them already)."""
    return x if x.shape[0] == batch else xp.broadcast_to(x, (batch, *x.shape[1:]))
