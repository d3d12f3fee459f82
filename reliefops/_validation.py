"""Input validation for every reliefops op, in one place.

Every check raises :class:`ReliefValueError` (a ``ValueError``) or :class:`ReliefTypeError`
(a ``TypeError``) whose message names the op, the argument, what was expected, the fix
where one is obvious, and ends with ``but got X`` (torchvision v2 style).  Ops call these
helpers at their top; nothing else in the package validates inputs.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "ReliefValueError",
    "ReliefTypeError",
    "fail",
    "check_tensor",
    "check_image",
    "check_float_image",
    "check_vec3",
    "check_mat3",
    "check_batch",
    "broadcast_batch",
    "check_choice",
    "check_finite",
    "check_size",
    "check_unit_float",
    "check_same_size",
    "check_nonempty_image",
    "check_move_target",
    "check_finite_float",
    "check_path",
]


class ReliefValueError(ValueError):
    """A reliefops argument has the wrong shape, range or value."""


class ReliefTypeError(TypeError):
    """A reliefops argument has the wrong type or dtype."""


def fail(op: str, arg: str, expected: str, got: object, fix: str | None = None,
         kind: type[Exception] = ReliefValueError) -> None:
    """Raise a uniform error: ``op: `arg` must be <expected>[; fix], but got <got>``."""
    message = f"{op}: `{arg}` must be {expected}"
    if fix:
        message += f" ({fix})"
    got = str(got)
    if not got.isprintable():  # a tensor's repr, a name with a newline: keep one line
        got = " ".join(got.split())
        got = "".join(c if c.isprintable() else repr(c)[1:-1] for c in got)
    message += f", but got {got[:300]}"
    raise kind(message)


def _describe(x: object) -> str:
    if isinstance(x, torch.Tensor):
        return f"a {x.dtype} tensor of shape {tuple(x.shape)}"
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # NumPy (or array-like): not its values
        return f"a {type(x).__name__} of shape {tuple(x.shape)} and dtype {x.dtype}"
    return f"{type(x).__name__} {x!r}"[:200]


def check_tensor(op: str, arg: str, x: object) -> torch.Tensor:
    """``x`` must be a torch tensor that holds data (not on the ``meta`` device)."""
    if not isinstance(x, torch.Tensor):
        fail(op, arg, "a torch.Tensor", _describe(x),
             "convert NumPy arrays with torch.from_numpy or reliefops.io", ReliefTypeError)
    if x.is_meta:  # type: ignore[union-attr]
        # meta tensors have shapes but no values: nothing to validate or render
        fail(op, arg, "a tensor with data (on 'cpu' or 'cuda')", "a tensor on device 'meta'",
             "build it on a real device, e.g. torch.zeros(..., device='cpu')")
    return x  # type: ignore[return-value]


def check_nonempty_image(op: str, arg: str, x: torch.Tensor) -> None:
    """A ``(B, C, H, W)`` image with ``C, H, W >= 1`` (an empty batch ``B = 0`` is fine:
    it gives empty outputs)."""
    if min(x.shape[1:], default=0) < 1:
        fail(op, arg, "non-empty: at least 1 channel and 1 x 1 texels (B, C >= 1, H >= 1, "
             "W >= 1)", f"shape {tuple(x.shape)}")


def check_move_target(op: str, args: tuple, kwargs: dict) -> None:
    """The arguments of a ``.to(...)`` of a reliefops type: a device that exists here and a
    float dtype (float32 or float64), checked before any tensor moves."""
    device = kwargs.get("device")
    dtype = kwargs.get("dtype")
    for value in args:
        if isinstance(value, torch.dtype):
            dtype = value
        elif isinstance(value, torch.Tensor):
            device, dtype = value.device, value.dtype
        elif isinstance(value, (str, torch.device, int)) and not isinstance(value, bool):
            device = value
    if device is not None:
        try:
            device = torch.device(device)
        except (RuntimeError, TypeError, ValueError):
            fail(op, "device", "a torch device such as 'cpu' or 'cuda'", repr(device))
        if device.type == "meta":
            fail(op, "device", "a device that holds data ('cpu' or an available 'cuda')",
                 "'meta'", "meta tensors have no values to validate or render")
        if device.type == "cuda" and not torch.cuda.is_available():
            fail(op, "device", "an available device", repr(str(device)),
                 "this torch build or machine has no CUDA device; use 'cpu'")
        if device.type not in ("cpu", "cuda"):
            backend = getattr(torch, device.type, None)
            available = getattr(backend, "is_available", None)
            if available is None or not available():
                fail(op, "device", "an available device ('cpu' or 'cuda')",
                     repr(str(device)), "use 'cpu'")
    if dtype is not None and dtype not in (torch.float32, torch.float64):
        fail(op, "dtype", "torch.float32 or torch.float64", repr(dtype),
             "reliefops computes in float32 or float64", ReliefTypeError)


def check_instance(op: str, arg: str, value: object, cls: type, what: str,
                   fix: str | None = None):
    """``value`` is a ``cls`` (named ``what`` in the message), else ReliefTypeError."""
    if not isinstance(value, cls):
        fail(op, arg, what, _describe(value), fix, ReliefTypeError)
    return value


def check_bool(op: str, arg: str, value: object) -> bool:
    """``value`` is True or False (not a tensor, whose truth value may be ambiguous)."""
    if not isinstance(value, bool):
        fail(op, arg, "True or False", _describe(value), kind=ReliefTypeError)
    return value


def check_real(op: str, arg: str, value: object, expected: str) -> None:
    """``value`` (a tensor, an array or a nested sequence) is not complex: converting it to a
    float would drop its imaginary part with no more than a warning.

    A tensor is asked directly: ``np.iscomplexobj`` would convert it to an array first, which
    fails on meta tensors and on tensors that require grad."""
    if isinstance(value, torch.Tensor):
        complex_values = check_tensor(op, arg, value).is_complex()
    else:
        try:
            complex_values = bool(np.iscomplexobj(value))
        except (TypeError, ValueError):  # ragged lists and the like: the caller's check
            complex_values = False
    if complex_values:
        fail(op, arg, expected, _describe(value), kind=ReliefTypeError)


def check_finite_float(op: str, arg: str, value, nonzero: bool = False) -> float:
    """A finite real number (optionally non-zero), returned as a float."""
    if isinstance(value, (bool, str, bytes)) or (
            isinstance(value, torch.Tensor) and value.numel() != 1):
        fail(op, arg, "a real number", _describe(value), kind=ReliefTypeError)
    try:
        number = float(value)
    except (TypeError, ValueError):
        fail(op, arg, "a real number", _describe(value), kind=ReliefTypeError)
    if not math.isfinite(number) or (nonzero and number == 0.0):
        fail(op, arg, "a finite non-zero number" if nonzero else "a finite number",
             repr(value))
    return number


def check_float_image(op: str, arg: str, x: torch.Tensor) -> None:
    """Floating dtype (float32 or float64); integer images are rejected with the fix."""
    if not x.is_floating_point():
        fail(op, arg, "a float32 or float64 tensor",
             f"dtype {x.dtype}",
             "convert with x.float() / 255 for 8-bit images", ReliefTypeError)
    if x.dtype not in (torch.float32, torch.float64):
        # Half precision cannot hold texel coordinates or the z-test keys exactly enough.
        fail(op, arg, "a float32 or float64 tensor", f"dtype {x.dtype}",
             "convert with x.float()", ReliefTypeError)


def check_image(op: str, arg: str, x: object, channels: int | None = None,
                float_only: bool = True) -> torch.Tensor:
    """A ``(B, C, H, W)`` tensor, optionally with ``C == channels``."""
    x = check_tensor(op, arg, x)
    expected = f"(B, {channels if channels is not None else 'C'}, H, W)"
    if x.ndim != 4:
        fail(op, arg, f"a 4-D tensor of shape {expected}", f"shape {tuple(x.shape)}",
             "add a batch dimension with x[None]" if x.ndim == 3 else None)
    if channels is not None and x.shape[1] != channels:
        fail(op, arg, f"of shape {expected}", f"shape {tuple(x.shape)}")
    if float_only:
        check_float_image(op, arg, x)
    return x


def check_finite(op: str, arg: str, x: torch.Tensor) -> None:
    """No NaN or infinity."""
    if x.numel() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        fail(op, arg, "finite", f"{bad} non-finite value(s)",
             "replace NaN/inf, e.g. with torch.nan_to_num")


def check_vec3(op: str, arg: str, x: object, finite: bool = True) -> torch.Tensor:
    """A ``(B, 3)`` or ``(3,)`` tensor; returns it as ``(B, 3)``."""
    x = check_tensor(op, arg, x)
    shape = tuple(x.shape)  # as given, before the batch dimension is added
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[-1] != 3:
        fail(op, arg, "of shape (B, 3) or (3,)", f"shape {shape}")
    check_float_image(op, arg, x)
    if finite:
        check_finite(op, arg, x)
    return x


def check_mat3(op: str, arg: str, x: object) -> torch.Tensor:
    """A ``(B, 3, 3)`` or ``(3, 3)`` tensor; returns it as ``(B, 3, 3)``."""
    x = check_tensor(op, arg, x)
    shape = tuple(x.shape)  # as given, before the batch dimension is added
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or tuple(x.shape[-2:]) != (3, 3):
        fail(op, arg, "of shape (B, 3, 3) or (3, 3)", f"shape {shape}")
    check_float_image(op, arg, x)
    check_finite(op, arg, x)
    return x


def check_batch(op: str, named_sizes: dict[str, int]) -> int:
    """All batch sizes must agree, except 1 which broadcasts; returns the common size."""
    sizes = {n: s for n, s in named_sizes.items() if s != 1}
    distinct = set(sizes.values())
    if len(distinct) > 1:
        listing = ", ".join(f"{n}={s}" for n, s in named_sizes.items())
        fail(op, "batch sizes", "equal or 1 (a batch of 1 broadcasts against N)", listing)
    return distinct.pop() if distinct else 1


def broadcast_batch(x: torch.Tensor, batch: int) -> torch.Tensor:
    """Expand a leading batch of 1 to ``batch`` (a view, no copy)."""
    if x.shape[0] == batch:
        return x
    return x.expand(batch, *x.shape[1:])


def repeat_batch(x: torch.Tensor | None, repeats: int) -> torch.Tensor | None:
    """Each batch item of ``x`` ``repeats`` times in a row (item ``b`` at ``b * repeats +
    k``); None, and a batch of 1 (it broadcasts), stay as they are."""
    if x is None or x.shape[0] == 1:
        return x
    return x.repeat_interleave(repeats, dim=0)


def check_choice(op: str, arg: str, value: object, choices: Sequence[object]) -> None:
    """``value`` must be one of ``choices``."""
    # `in` would compare a tensor or an array elementwise (ambiguous truth values)
    if not isinstance(value, (str, int, float, type(None))) or value not in choices:
        # (the message built only here: every op checks its choices on every call)
        expected = "one of " + ", ".join(repr(c) for c in choices)
        fail(op, arg, expected, repr(value) if isinstance(value, (str, int, float, type(None)))
             else _describe(value))


def check_size(op: str, arg: str, size: object) -> tuple[int, int]:
    """An image size ``(height, width)`` of positive finite integers (``inf``, NaN, ``2.5``,
    booleans and strings are refused)."""
    try:
        values = tuple(size)  # type: ignore[arg-type]
        ok = len(values) == 2 and not any(isinstance(s, (bool, str, bytes)) for s in values)
        if ok:
            # float() first: int(inf) raises OverflowError, float(inf) is finite-checked
            ok = all(math.isfinite(float(s)) and float(s) == int(s) for s in values)
        if ok:
            h, w = (int(s) for s in values)
            ok = h > 0 and w > 0
    except (TypeError, ValueError, OverflowError, RuntimeError):  # inf, NaN, tensors
        ok = False
    if not ok:
        fail(op, arg, "a (height, width) pair of positive integers", repr(size))
    return h, w


def check_positive_int(op: str, arg: str, value: object) -> int:
    """A positive Python (or NumPy) integer, not a bool; returns it as an ``int``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        fail(op, arg, "a positive int", repr(value), kind=ReliefTypeError)
    if int(value) < 1:
        fail(op, arg, "a positive int", repr(value))
    return int(value)


def check_unit_float(op: str, arg: str, value) -> None:
    """A float in ``[0, 1]``, or a tensor (checked where it is broadcast)."""
    if isinstance(value, torch.Tensor):
        return
    try:
        value = float(value)
    except (TypeError, ValueError):
        fail(op, arg, "a float in [0, 1] or a tensor", repr(value), kind=ReliefTypeError)
    if not 0.0 <= value <= 1.0:
        fail(op, arg, "in [0, 1]", repr(value))


def check_same_size(op: str, arg: str, value: torch.Tensor, like: torch.Tensor,
                    like_arg: str = "color") -> None:
    """``value``'s spatial size ``(H, W)`` (its last two dims) is ``like``'s."""
    if tuple(value.shape[-2:]) != tuple(like.shape[-2:]):
        fail(op, arg, f"of spatial size {tuple(like.shape[-2:])} like `{like_arg}`",
             f"shape {tuple(value.shape)}")


def _host_float64(x: torch.Tensor):
    """``x`` as a float64 NumPy array where it is on the CPU (small matrices: NumPy's checks
    cost a fraction of torch's per-op dispatch), else None."""
    if x.device.type != "cpu":
        return None
    return x.detach().numpy().astype(np.float64, copy=False)


# Up to this many matrices, the CPU checks of check_intrinsics, check_rigid and
# check_rotation run on Python floats: each NumPy call on a 3x3 costs 3-9 us, and a call's
# checks took about 50 us, a tenth of a small compiled op.  Larger batches go to NumPy
# (tests/test_validation_errors.py holds the two paths to the same verdicts).
_SMALL_BATCH = 8


def _small_host_lists(x: torch.Tensor):
    """``x`` ``(B, n, n)`` as nested Python floats where it is on the CPU and ``B <=
    _SMALL_BATCH``, else None."""
    if x.device.type != "cpu" or x.shape[0] > _SMALL_BATCH:
        return None
    return x.detach().tolist()


def _count_nonfinite(matrices) -> int:
    # a finite sum has finite terms (the count is taken only where it is not: a NaN, an
    # inf, or finite terms whose sum overflows)
    if math.isfinite(sum(sum(row) for m in matrices for row in m)):
        return 0
    return sum(not math.isfinite(value) for m in matrices for row in m for value in row)


def _det3(m) -> float:
    """The determinant of a 3x3 nested list (of its upper-left 3x3)."""
    (a, b, c), (d, e, f), (g, h, i) = m[0][:3], m[1][:3], m[2][:3]
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def check_intrinsics(op: str, arg: str, K) -> torch.Tensor:
    """A ``(B, 3, 3)`` (or ``(3, 3)``) invertible pinhole intrinsic matrix with last row
    ``[0, 0, 1]``; returned batched."""
    K = check_tensor(op, arg, K)
    shape = tuple(K.shape)  # as given, before the batch dimension is added
    if K.ndim == 2:
        K = K[None]
    if K.ndim != 3 or tuple(K.shape[-2:]) != (3, 3):
        fail(op, arg, "of shape (B, 3, 3) or (3, 3)", f"shape {shape}")
    check_float_image(op, arg, K)
    small = _small_host_lists(K)
    Kd = None if small is not None else _host_float64(K)
    if small is not None:  # a few matrices on the CPU: Python floats
        nonfinite = _count_nonfinite(small)
        if nonfinite:
            fail(op, arg, "finite", f"{nonfinite} non-finite value(s)",
                 "replace NaN/inf, e.g. with torch.nan_to_num")
        dets = [_det3(m) for m in small]
        ratios = [abs(det) / max(abs(m[0][0]), abs(m[0][1]), abs(m[1][0]), abs(m[1][1]),
                                 1e-300) ** 2 for det, m in zip(dets, small, strict=True)]
        singular = any(ratio < 1e-9 for ratio in ratios)
        det_min = min(abs(det) for det in dets) if singular else 0.0
        last_row_ok = all(m[2] == [0.0, 0.0, 1.0] for m in small)
        last_row = small[0][2] if small else None
    elif Kd is None:  # on an accelerator: the same checks in torch
        check_finite(op, arg, K)
        Kd = K.detach().double()
        det = torch.linalg.det(Kd)
        scale = Kd[:, :2, :2].abs().amax(dim=(-1, -2)).clamp_min(1e-300)
        singular = Kd.numel() and bool(((det.abs() / scale**2) < 1e-9).any())
        det_min = det.abs().min().item() if singular else 0.0
        last_row_ok = not (bool((Kd[:, 2, :2] != 0).any()) or bool((Kd[:, 2, 2] != 1).any()))
        last_row = Kd[0, 2].tolist() if not last_row_ok else None
    else:
        finite = np.isfinite(Kd)
        if not finite.all():
            fail(op, arg, "finite", f"{int((~finite).sum())} non-finite value(s)",
                 "replace NaN/inf, e.g. with torch.nan_to_num")
        det = np.linalg.det(Kd) if Kd.size else np.zeros(0)
        scale = np.maximum(np.abs(Kd[:, :2, :2]).max(axis=(-1, -2), initial=0.0), 1e-300)
        singular = bool(((np.abs(det) / scale**2) < 1e-9).any())
        det_min = float(np.abs(det).min()) if singular else 0.0
        last_row_ok = not ((Kd[:, 2, :2] != 0).any() or (Kd[:, 2, 2] != 1).any())
        last_row = Kd[0, 2].tolist() if not last_row_ok else None
    if singular:
        fail(op, arg, "an invertible intrinsic matrix (fx, fy non-zero, last row 0 0 1)",
             f"det({arg}) = {det_min:.3g}")
    if not last_row_ok:
        fail(op, arg, "an intrinsic matrix with last row [0, 0, 1]",
             f"last row {last_row}", f"divide {arg} by {arg}[2, 2]")
    return K


def check_rigid(op: str, arg: str, T) -> torch.Tensor:
    """A ``(B, 4, 4)`` (or ``(4, 4)``) finite rigid transform ``[[R, t], [0, 0, 0, 1]]``
    with ``R`` a rotation (float32: ``|R R^T - I| <= 1e-4``, float64: ``1e-8``); returned
    batched."""
    T = check_tensor(op, arg, T)
    shape = tuple(T.shape)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or tuple(T.shape[-2:]) != (4, 4):
        fail(op, arg, "of shape (B, 4, 4) or (4, 4)", f"shape {shape}")
    check_float_image(op, arg, T)
    small = _small_host_lists(T)
    if small is not None:  # a few matrices on the CPU: Python floats
        nonfinite = _count_nonfinite(small)
        if nonfinite:
            fail(op, arg, "finite", f"{nonfinite} non-finite value(s)",
                 "replace NaN/inf, e.g. with torch.nan_to_num")
        if not small:
            return T
        for m in small:
            if m[3] != [0.0, 0.0, 0.0, 1.0]:
                fail(op, arg, "a rigid transform [[R, t], [0, 0, 0, 1]]", f"last row {m[3]}")
        _check_orthonormal(op, arg, small, T.dtype, "R ",
                           "scaling and mirroring are not camera motions")
        return T
    Td = _host_float64(T)
    if Td is None:  # on an accelerator: the same checks in torch
        check_finite(op, arg, T)
        if not T.numel():
            return T
        Td = T.detach().double()
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=Td.device)
        bottom_ok = not bool((Td[:, 3] != bottom).any())
    else:
        finite = np.isfinite(Td)
        if not finite.all():
            fail(op, arg, "finite", f"{int((~finite).sum())} non-finite value(s)",
                 "replace NaN/inf, e.g. with torch.nan_to_num")
        if not T.numel():
            return T
        bottom_ok = not (Td[:, 3] != np.array([0.0, 0.0, 0.0, 1.0])).any()
    if not bottom_ok:
        fail(op, arg, "a rigid transform [[R, t], [0, 0, 0, 1]]",
             f"last row {Td[0, 3].tolist()}")
    _check_orthonormal(op, arg, Td[:, :3, :3], T.dtype, "R ",
                       "scaling and mirroring are not camera motions")
    return T


def _orthonormality(R) -> tuple[float, float]:
    """``|R R^T - I|`` (its largest entry) and the smallest ``det(R)`` of a batch of 3x3
    matrices (of the upper-left 3x3 of each): nested Python floats (a few on the CPU), a
    float64 NumPy array (more on the CPU: a fraction of torch's per-op cost) or a float64
    tensor."""
    if isinstance(R, list):
        err, det_min = 0.0, math.inf
        for m in R:
            (a, b, c), (d, e, f), (g, h, i) = m[0][:3], m[1][:3], m[2][:3]
            err = max(err, abs(a * a + b * b + c * c - 1.0), abs(d * d + e * e + f * f - 1.0),
                      abs(g * g + h * h + i * i - 1.0), abs(a * d + b * e + c * f),
                      abs(a * g + b * h + c * i), abs(d * g + e * h + f * i))
            det_min = min(det_min, _det3(m))
        return err, det_min
    if isinstance(R, np.ndarray):
        return (float(np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max()),
                float(np.linalg.det(R).min()))
    eye = torch.eye(3, dtype=torch.float64, device=R.device)
    return (float((R @ R.transpose(-1, -2) - eye).abs().amax()),
            float(torch.linalg.det(R).min()))


def _check_orthonormal(op: str, arg: str, R, dtype: torch.dtype, name: str,
                       why: str) -> None:
    err, det_min = _orthonormality(R)
    tol = 1e-4 if dtype == torch.float32 else 1e-8
    if err > tol or det_min <= 0:
        fail(op, arg, f"{'rigid: ' if name else 'a rotation: '}{name}orthonormal with "
             f"det({name.strip() or 'R'}) = +1 (|R R^T - I| <= {tol:g})",
             f"|R R^T - I| = {err:.3g} and det(R) = {det_min:.4g}",
             f"orthonormalise {name.strip() or 'it'} (e.g. by its SVD U V^T); {why}")


def check_rotation(op: str, arg: str, R) -> torch.Tensor:
    """A ``(B, 3, 3)`` (or ``(3, 3)``) finite rotation matrix (orthonormal, ``det = +1``,
    to the tolerances of :func:`check_rigid`); returned batched."""
    R = check_mat3(op, arg, R)
    if R.numel():
        small = _small_host_lists(R)
        _check_orthonormal(op, arg, R.detach().double() if small is None else small, R.dtype,
                           "", "a mirrored environment is not a rotation")
    return R


def check_optional_positive(op: str, arg: str, value) -> float | None:
    """None, or a finite float > 0 (returned as a float)."""
    if value is None:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        fail(op, arg, "a float > 0 or None", repr(value), kind=ReliefTypeError)
    if not value > 0 or not math.isfinite(value):
        fail(op, arg, "a finite float > 0 or None", repr(value))
    return value


def check_angle(op: str, arg: str, value) -> float | None:
    """None, or an angle in ``[0, 90)`` degrees (returned as a float; 0 gives None: no
    angle test)."""
    if value is None:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        fail(op, arg, "a float in [0, 90) (degrees) or None", repr(value),
             kind=ReliefTypeError)
    if not 0.0 <= value < 90.0:
        fail(op, arg, "in [0, 90) degrees", repr(value))
    return None if value == 0.0 else value


def check_path(op: str, arg: str, path: object) -> Path:
    """A file-system path: ``str``, ``bytes`` (decoded with :func:`os.fsdecode`, as the OS
    does) or an :class:`os.PathLike`; returned as a :class:`~pathlib.Path`.

    Raises:
        ReliefTypeError: anything else (None, a number, an open file object).
        ReliefValueError: an empty path, or a NUL character (no file system allows one).
    """
    if isinstance(path, os.PathLike):
        path = os.fspath(path)
    if isinstance(path, bytes):
        path = os.fsdecode(path)
    if not isinstance(path, str):
        fail(op, arg, "a path (str, bytes or os.PathLike)", _describe(path),
             "pass the file's name, e.g. 'texture.exr'", ReliefTypeError)
    if not path:
        fail(op, arg, "a non-empty path", repr(path))
    if "\0" in path:
        fail(op, arg, "a path without NUL characters", repr(path))
    return Path(path)
