"""Per-pixel depth conversions and z-compositing of relief renders with polygon scenes.

The relief renderer writes exact camera-space depth (``RenderResult.depth``: camera ``z`` in
OpenCV's convention, +z forward, ``+inf`` where empty), so compositing is a per-pixel z-min.
This module converts that depth to and from the depth a rasteriser stores (OpenGL window depth
in ``[0, 1]`` and NDC depth in ``[-1, 1]``) and z-tests relief renders against a polygon scene's
colour and depth images or against each other.

Convention:
    - Camera depth ``z`` is the camera-space z of the visible point (OpenCV: ``x_cam = R X + t``,
      +z forward), in world units, ``+inf`` where nothing is seen. It is *not* the distance
      along the ray.
    - Window depth is OpenGL's default depth buffer (``glDepthRange(0, 1)``, perspective
      projection with ``near``/``far`` planes): ``w = far / (far - near) * (1 - near / z)``,
      0 at ``z = near``, 1 at ``z = far``, hyperbolic in between. A cleared buffer holds 1.
    - NDC depth is ``2 w - 1`` in ``[-1, 1]`` (what the projection matrix writes before the
      viewport transform).
    - Images are ``(B, C, h, w)``; depth images ``(B, 1, h, w)``; a batch of 1 broadcasts.
    - In a z-test the nearer sample wins; on an exact tie the scene (the image already in the
      buffer) wins, as with OpenGL's ``GL_LESS``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from reliefops import _validation as V
from reliefops.types import RenderResult

__all__ = [
    "window_depth",
    "camera_depth_from_window",
    "ndc_depth",
    "camera_depth_from_ndc",
    "composite",
    "composite_results",
    "zmin_stack",
]


def _near_far(op: str, near: float | torch.Tensor, far: float | torch.Tensor,
              like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate the clip planes and return them as tensors broadcastable against ``like``.

    Floats, 0-d tensors and ``(B,)`` tensors are accepted; ``(B,)`` becomes ``(B, 1, 1, 1)``.
    """
    out = []
    for name, value in (("near", near), ("far", far)):
        if isinstance(value, bool) or not isinstance(value, (int, float, torch.Tensor)):
            V.fail(op, name, "a float, a 0-d tensor or a (B,) tensor", V._describe(value),
                   kind=V.ReliefTypeError)
        if isinstance(value, torch.Tensor):
            V.check_tensor(op, name, value)  # not a meta tensor
            if value.is_complex():
                V.fail(op, name, "a real clip plane", f"dtype {value.dtype}",
                       kind=V.ReliefTypeError)
        t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
        if t.ndim == 1:
            batch = like.shape[0] if like.ndim else 1
            if t.shape[0] not in (1, batch):
                V.fail(op, name, f"a float, a 0-d tensor or a (B,) tensor with B = {batch} "
                       "(the depth's batch) or 1", f"shape {tuple(t.shape)}")
            t = t.reshape(-1, *([1] * (like.ndim - 1))) if like.ndim > 1 else t
        elif t.ndim != 0:
            V.fail(op, name, "a float, a 0-d tensor or a (B,) tensor", f"shape {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
            V.fail(op, name, "finite and > 0 (a perspective clip plane in camera z)",
                   f"{value!r}")
        out.append(t)
    n, f = out
    if bool((f <= n).any()):
        V.fail(op, "far", "greater than `near`", f"near={near!r}, far={far!r}")
    return n, f


def window_depth(z: torch.Tensor, near: float | torch.Tensor,
                 far: float | torch.Tensor) -> torch.Tensor:
    """OpenGL window depth ``[0, 1]`` of camera-space depth ``z`` (standard perspective mapping).

    ``w = far / (far - near) * (1 - near / z)``; equivalently ``w = (ndc + 1) / 2`` with
    ``ndc = (far + near) / (far - near) - 2 far near / ((far - near) z)``.

    Convention:
        ``z`` is camera z (OpenCV, +z forward; OpenGL's eye-space z is ``-z``). ``z = near``
        gives 0, ``z = far`` gives 1. Finite ``z`` outside ``[near, far]`` follows the same
        formula (values outside ``[0, 1]``, as before clipping; ``z <= 0`` behind the camera is
        returned as computed, ``-inf`` at ``z = 0``). ``z = +inf`` (empty) gives exactly 1,
        the value of a cleared depth buffer.

    Args:
        z: camera depth, any shape (typically ``(B, 1, h, w)``), float.
        near: near clip plane (> 0): float, 0-d or ``(B,)`` tensor.
        far: far clip plane (> near), same forms.

    Returns:
        Window depth, the shape, dtype and device of ``z``.

    Example:
        >>> z = torch.tensor([1.0, 10.0, float("inf")])
        >>> window_depth(z, near=1.0, far=10.0)
        tensor([0., 1., 1.])
    """
    op = "window_depth"
    z = V.check_tensor(op, "z", z)
    V.check_float_image(op, "z", z)
    n, f = _near_far(op, near, far, z)
    w = f / (f - n) * (1 - n / z)
    # +inf (nothing there) is the cleared buffer; the formula alone would give far/(far-near).
    return torch.where(torch.isposinf(z), torch.ones_like(w), w)


def camera_depth_from_window(window: torch.Tensor, near: float | torch.Tensor,
                             far: float | torch.Tensor, far_is_empty: bool = True) -> torch.Tensor:
    """Camera depth ``z`` from OpenGL window depth (the inverse of :func:`window_depth`).

    ``z = far near / (far - w (far - near))``.

    Convention:
        ``w`` in ``[0, 1]`` (``glReadPixels(..., GL_DEPTH_COMPONENT, GL_FLOAT, ...)``). With
        ``far_is_empty=True`` (default) ``w >= 1`` -- the cleared buffer and anything at the
        far plane -- becomes ``+inf`` (empty), the convention of :class:`RenderResult`; with
        ``False``, ``w = 1`` maps to ``far`` and ``w > 1`` is returned as computed.
        NaN stays NaN. OpenGL buffers are bottom-up: flip rows (``torch.flip(z, [-2])``) to
        get OpenCV's top-down images.

    Args:
        window: window depth, any shape, float.
        near: near clip plane (> 0): float, 0-d or ``(B,)`` tensor.
        far: far clip plane (> near), same forms.
        far_is_empty: map ``w >= 1`` to ``+inf``.

    Returns:
        Camera depth, the shape, dtype and device of ``window``.

    Example:
        >>> camera_depth_from_window(torch.tensor([0.0, 0.5, 1.0]), near=1.0, far=3.0)
        tensor([1.0000, 1.5000,    inf])
    """
    op = "camera_depth_from_window"
    window = V.check_tensor(op, "window", window)
    V.check_float_image(op, "window", window)
    n, f = _near_far(op, near, far, window)
    V.check_bool(op, "far_is_empty", far_is_empty)
    z = f * n / (f - window * (f - n))
    if far_is_empty:
        z = torch.where(window >= 1, torch.full_like(z, float("inf")), z)
    return z


def ndc_depth(z: torch.Tensor, near: float | torch.Tensor,
              far: float | torch.Tensor) -> torch.Tensor:
    """OpenGL NDC depth ``[-1, 1]`` of camera depth ``z``: ``2 * window_depth(z) - 1``.

    ``ndc = (far + near) / (far - near) - 2 far near / ((far - near) z)``.

    Convention:
        As :func:`window_depth`: ``z = near`` gives -1, ``z = far`` gives 1, ``z = +inf``
        (empty) gives exactly 1.

    Example:
        >>> ndc_depth(torch.tensor([1.0, 10.0]), near=1.0, far=10.0)
        tensor([-1.,  1.])
    """
    return 2 * window_depth(z, near, far) - 1


def camera_depth_from_ndc(ndc: torch.Tensor, near: float | torch.Tensor,
                          far: float | torch.Tensor, far_is_empty: bool = True) -> torch.Tensor:
    """Camera depth from NDC depth, the inverse of :func:`ndc_depth` (``ndc >= 1`` -> ``+inf``
    when ``far_is_empty``).

    Example:
        >>> camera_depth_from_ndc(torch.tensor([-1.0, 1.0]), near=1.0, far=10.0)
        tensor([1., inf])
    """
    ndc = V.check_tensor("camera_depth_from_ndc", "ndc", ndc)
    V.check_float_image("camera_depth_from_ndc", "ndc", ndc)
    return camera_depth_from_window((ndc + 1) / 2, near, far, far_is_empty)


# -- compositing -----------------------------------------------------------------------------

def _check_result(op: str, arg: str, r: object) -> RenderResult:
    if not isinstance(r, RenderResult):
        V.fail(op, arg, "a reliefops.RenderResult", type(r).__name__, kind=V.ReliefTypeError)
    return r  # type: ignore[return-value]


def _empty_like_coords(coords: torch.Tensor) -> torch.Tensor:
    return torch.full_like(coords, float("nan"))


def composite(result: RenderResult, scene_color: torch.Tensor,
              scene_depth: torch.Tensor) -> RenderResult:
    """Z-test a relief render against a polygon scene's colour and camera-depth images.

    Per pixel, the relief wins where ``result.depth < scene_depth`` (strictly nearer; the scene
    wins ties, like ``GL_LESS`` with the scene already in the buffer). Because
    ``result.depth`` is the exact depth of the visible relief point, relief that pierces
    scene geometry is cut exactly where the two surfaces cross.

    Convention:
        ``scene_depth`` is camera-space z (OpenCV: +z forward) in the same units and camera as
        ``result``, ``+inf`` where the scene is empty. Feed it from:

        - a NumPy/OpenCV RGB-D frame ``color_hwc`` (uint8) and ``depth_hw`` (e.g. uint16
          millimetres, 0 = no data)::

              color = torch.from_numpy(color_hwc).permute(2, 0, 1)[None].float() / 255
              z = torch.from_numpy(depth_hw.astype(np.float32))[None, None] / 1000
              z = torch.where(z > 0, z, torch.full_like(z, float("inf")))

          (OpenCV loads BGR: reorder channels to match the relief's colour.)
        - an OpenGL depth buffer ``buf`` (``h x w`` window depth, bottom-up) drawn with the
          same intrinsics and ``near``/``far``::

              z = camera_depth_from_window(torch.flip(buf, [-2]), near, far)

    Args:
        result: the relief render, ``color (B, C, h, w)``, ``depth``/``mask (B, 1, h, w)``.
        scene_color: ``(B, C, h, w)`` float scene colour (same ``C``, ``h``, ``w``).
        scene_depth: ``(B, 1, h, w)`` float camera z of the scene, ``+inf`` where empty
            (NaN counts as empty).

    Returns:
        A :class:`RenderResult` of the common batch: ``color`` the winner's colour (the
        scene's where it wins, 0 where both are empty; where the relief wins, its colour
        over the scene's, ``color + (1 - alpha) * scene_color``, which is the relief's own
        colour for a point-sampled render, alpha 1, and blends an antialiased
        ``render(samples=S)`` silhouette, whose colour is premultiplied by its coverage),
        ``depth`` the z-min, ``mask`` True where anything (relief or scene) is seen,
        ``coords``/``normal``/``face`` the relief's where the relief wins and NaN / 0 / -1
        elsewhere. Where the relief won:
        ``torch.isfinite(out.coords[:, :1])``.

    Example:
        >>> r = RenderResult(torch.ones(1, 3, 2, 2), torch.full((1, 1, 2, 2), 2.0),
        ...                  torch.ones(1, 1, 2, 2, dtype=torch.bool), torch.zeros(1, 2, 2, 2))
        >>> out = composite(r, torch.zeros(1, 3, 2, 2), torch.tensor([[[[1.0, 3.0], [3.0, 1.0]]]]))
        >>> out.depth[0, 0]
        tensor([[1., 2.],
                [2., 1.]])
    """
    op = "composite"
    result = _check_result(op, "result", result)
    color = V.check_image(op, "scene_color", scene_color)
    depth = V.check_image(op, "scene_depth", scene_depth, channels=1)
    if color.shape[1] != result.color.shape[1]:
        V.fail(op, "scene_color", f"with {result.color.shape[1]} channels like `result.color`",
               f"shape {tuple(color.shape)}")
    size = tuple(result.color.shape[-2:])
    for name, img in (("scene_color", color), ("scene_depth", depth)):
        if tuple(img.shape[-2:]) != size:
            V.fail(op, name, f"of image size {size} like the render (same camera)",
                   f"shape {tuple(img.shape)}")
    batch = V.check_batch(op, {"result": result.color.shape[0], "scene_color": color.shape[0],
                               "scene_depth": depth.shape[0]})
    dtype = result.color.dtype
    color = V.broadcast_batch(color.to(dtype), batch)
    depth = depth.to(result.depth.dtype)
    depth = torch.where(torch.isnan(depth), torch.full_like(depth, float("inf")), depth)
    depth = V.broadcast_batch(depth, batch)
    rel_depth = V.broadcast_batch(torch.where(result.mask, result.depth,
                                              torch.full_like(result.depth, float("inf"))), batch)
    relief_wins = rel_depth < depth  # (B,1,h,w); empty relief (+inf) never wins
    mask = relief_wins | torch.isfinite(depth)
    scene_seen = torch.where(torch.isfinite(depth), color, torch.zeros_like(color))
    # An antialiased relief (alpha < 1 on its silhouette) lies over the scene: its colour is
    # premultiplied by the coverage, so "over" adds the scene through the uncovered part.
    # Point-sampled renders have alpha 0 or 1 and give the z-test's colour exactly.
    alpha = V.broadcast_batch(result.alpha.to(dtype), batch)
    over = V.broadcast_batch(result.color, batch) + (1 - alpha) * scene_seen
    out_color = torch.where(relief_wins, over, scene_seen)
    out_depth = torch.minimum(rel_depth, depth)
    coords = torch.where(relief_wins, V.broadcast_batch(result.coords, batch),
                         _empty_like_coords(V.broadcast_batch(result.coords, batch)))
    normal = None
    if result.normal is not None:
        n = V.broadcast_batch(result.normal, batch)
        normal = torch.where(relief_wins, n, torch.zeros_like(n))
    face = None
    if result.face is not None:
        fc = V.broadcast_batch(result.face, batch)
        face = torch.where(relief_wins, fc, torch.full_like(fc, -1))
    return RenderResult(out_color, out_depth, mask, coords, normal, face)


def _first_argmax(score: torch.Tensor) -> torch.Tensor:
    """``score.argmax(dim=-1)`` (the first maximum: the lowest index wins exact ties) for a
    short last dim, as a running comparison: ``argmax`` over a last dim of a few entries
    costs ~80 ns per row on CPU (5 ms for a 256x256 view of six faces), these elementwise
    passes a few microseconds each."""
    best = torch.zeros(score.shape[:-1], dtype=torch.long, device=score.device)
    best_score = score[..., 0]
    for n in range(1, score.shape[-1]):
        candidate = score[..., n]
        better = candidate > best_score
        best_score = torch.where(better, candidate, best_score)
        best = torch.where(better, torch.full_like(best, n), best)
    return best


def zmin_stack(color: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor,
               coords: torch.Tensor, normal: torch.Tensor | None = None,
               face: torch.Tensor | None = None, priority: torch.Tensor | None = None,
               tolerance: torch.Tensor | float = 0.0) -> RenderResult:
    """Z-min over dim 1 of stacked renders ``(B, N, C, h, w)``; the lowest index wins ties.

    With ``priority`` (``(B, N, 1, h, w)``), every sample within ``tolerance`` (camera-z
    units; a float or ``(B, 1, 1, 1, 1)``) of the nearest one is a candidate and the candidate
    of highest priority wins (then the lowest index): samples of one surface from several
    renders compete on quality rather than on reconstruction noise in depth. ``tolerance=0``
    is the plain z-min. The returned depth is the winner's.

    ``face`` (``(B, N, 1, h, w)`` int64) is gathered like the other fields; when it is None
    the index ``n`` of the winning render is *not* recorded (``face`` stays None).
    Empty samples (``mask`` False) never win; where all are empty the result is empty
    (colour 0, depth ``+inf``, coords NaN, normal 0, face -1).
    """
    inf = torch.full_like(depth, float("inf"))
    depth = torch.where(mask, depth, inf)
    # Reductions over a short leading stack dim are slow on CPU when strided: reduce over a
    # contiguous last dim instead.
    depth_last = depth.movedim(1, -1).contiguous()
    nearest, best = depth_last.min(dim=-1)  # first minimum on ties
    if priority is not None:
        candidate = mask.movedim(1, -1) & (depth_last <= nearest[..., None] + tolerance)
        lowest = torch.full_like(depth_last, float("-inf"))
        score = torch.where(candidate, priority.movedim(1, -1).to(depth.dtype), lowest)
        best = _first_argmax(score)
    best = best[:, None]  # (B, 1, C=1, h, w) index into the stack dim
    any_mask = mask.any(dim=1)

    def pick(x: torch.Tensor) -> torch.Tensor:
        index = best.expand(-1, -1, x.shape[2], -1, -1)
        return torch.gather(x, 1, index)[:, 0]

    out_depth = torch.where(any_mask, pick(depth), torch.full_like(depth[:, 0], float("inf")))
    out_color = torch.where(any_mask, pick(color), torch.zeros_like(color[:, 0]))
    out_coords = torch.where(any_mask, pick(coords), torch.full_like(coords[:, 0], float("nan")))
    out_normal = None
    if normal is not None:
        out_normal = torch.where(any_mask, pick(normal), torch.zeros_like(normal[:, 0]))
    out_face = None
    if face is not None:
        out_face = torch.where(any_mask, pick(face), torch.full_like(face[:, 0], -1))
    return RenderResult(out_color, out_depth, any_mask, out_coords, out_normal, out_face)


def composite_results(results: Sequence[RenderResult]) -> RenderResult:
    """Z-min composite of several relief renders of the same camera(s).

    Per pixel the nearest non-empty sample wins; on an exact tie the earlier result in
    ``results`` wins.

    Args:
        results: a non-empty sequence of :class:`RenderResult`, each ``(B_i, C, h, w)`` with
            the same ``C``, ``h``, ``w`` and dtype; batches equal or 1 (broadcast).

    Returns:
        A :class:`RenderResult`: the winner's colour, depth, coords (NaN where empty), normal
        (only if every input has one; else None) and face (only if every input has one;
        else None); ``mask`` is the union of the masks.

    Example:
        >>> a = RenderResult(torch.ones(1, 3, 1, 2), torch.tensor([[[[1.0, 5.0]]]]),
        ...                  torch.ones(1, 1, 1, 2, dtype=torch.bool), torch.zeros(1, 2, 1, 2))
        >>> b = RenderResult(torch.zeros(1, 3, 1, 2), torch.tensor([[[[2.0, 3.0]]]]),
        ...                  torch.ones(1, 1, 1, 2, dtype=torch.bool), torch.ones(1, 2, 1, 2))
        >>> composite_results([a, b]).color[0, 0]
        tensor([[1., 0.]])
    """
    op = "composite_results"
    if isinstance(results, RenderResult) or not isinstance(results, Sequence) or not results:
        V.fail(op, "results", "a non-empty list of RenderResult", V._describe(results),
               kind=V.ReliefTypeError)
    results = [_check_result(op, f"results[{i}]", r) for i, r in enumerate(results)]
    ref = results[0].color
    for i, r in enumerate(results):
        if tuple(r.color.shape[1:]) != tuple(ref.shape[1:]):
            expected = (f"of shape (B, {ref.shape[1]}, {ref.shape[2]}, {ref.shape[3]}) "
                        "like results[0]")
            V.fail(op, f"results[{i}].color", expected, f"shape {tuple(r.color.shape)}")
        if r.color.dtype != ref.dtype:
            V.fail(op, f"results[{i}].color", f"of dtype {ref.dtype} like results[0]",
                   f"dtype {r.color.dtype}", kind=V.ReliefTypeError)
    batch = V.check_batch(op, {f"results[{i}]": r.color.shape[0] for i, r in enumerate(results)})

    def stack(name: str) -> torch.Tensor:
        return torch.stack([V.broadcast_batch(getattr(r, name), batch) for r in results], dim=1)

    normal = stack("normal") if all(r.normal is not None for r in results) else None
    face = stack("face") if all(r.face is not None for r in results) else None
    return zmin_stack(stack("color"), stack("depth"), stack("mask"), stack("coords"),
                      normal, face)
