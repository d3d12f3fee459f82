"""Which engine runs a call, and why: the one place that knows the compiled kernels exist.

Every stage of the pipeline has a torch reference in :mod:`reliefops.ops`: it runs on any
device, in any floating dtype, and is differentiable.  On the CPU some stages also have a
compiled twin (numba) that does the same work in one pass over the texels, several times
faster:

=============  ===========================================  ==============================
stage          what the compiled engine does                module
=============  ===========================================  ==============================
visibility     ``render``'s fragments for ``"mesh"`` and     :mod:`.mesh_cpu`,
               ``"splat"`` (project, rasterise or splat,     :mod:`.splat_cpu`,
               z-test, write the fetch's sampling grid),     :mod:`.raymarch_cpu`
               and for ``"raymarch"`` (the reference's
               first crossing, crossing-free stretches
               proven and skipped)
color_batch    the same, with the colour fetched by the      :mod:`.mesh_cpu`,
               kernel itself: the mesh and splat kernels     :mod:`.splat_cpu`,
               as they finish each pixel, the ray-march at   :mod:`.raymarch_cpu`
               each hit (bilinear at the texel, as
               ``grid_sample``; any batch)
reflect        cube-map reflection: the mesh and splat       :mod:`.shade_cpu`
               kernels fetch the world normals (and the
               albedo where blended) as they fetch colour,
               then one pass shades them
grid_mesh      :func:`reliefops.ops.raster.rasterize_grid_   :mod:`.mesh_cpu`
               mesh`'s visibility (offset maps, warps)
warp_frame     :func:`reliefops.warp_frame`'s mesh of an     :mod:`.warp_cpu`
               RGB-D frame, fused with its tear rule (it
               hands a frame with a vertex behind the
               near plane back to the torch path, which
               clips it)
warp_color     the same, with the colour fetched bilinearly  :mod:`.warp_cpu`
               by the kernel at the source pixel each
               target pixel sees (``grid_sample``'s
               result; not where the colour needs a
               gradient)
env_lookup     the filtered cube-map lookup of an image of   :mod:`.envmap_cpu`
               directions (footprint from the neighbours,
               anisotropic trilinear on the mip atlas)
=============  ===========================================  ==============================

:func:`select` is the only function that decides between them: the callers ask it and run
what it answers.  A compiled engine runs where it computes the same public result as the
reference (tests/test_engine_matrix.py holds the two against each other over handedness,
side, margin, batch, dtype and masks): on CPU tensors, with numba installed, where no input
of the stage asks for a gradient the kernel cannot give (it returns NumPy arrays), and for
the options the kernel implements.  Everything else runs the torch reference.

Forcing an engine, for tests and benchmarks: ``with reliefops.engines.forced("torch"):``
(or ``"compiled"``, which raises a ``ValueError`` naming the condition where a compiled
engine cannot run the call; see :func:`select`), or the environment variable
``RELIEFOPS_ENGINE`` set to ``torch``, ``compiled`` or ``auto`` (the default).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch

from reliefops import _validation as V
from reliefops.engines._numba import AVAILABLE

__all__ = ["ENGINES", "STAGES", "Choice", "compiled_on_threads", "forced", "select"]

ENGINES = ("torch", "compiled")
STAGES = ("visibility", "color_batch", "reflect", "grid_mesh", "warp_frame", "warp_color",
          "env_lookup")
# The render methods with a compiled visibility engine (the others are torch only).
COMPILED_METHODS = ("mesh", "splat", "raymarch")
# The methods whose compiled kernel also fetches colour (stage "color_batch", fused onto
# it) and reflects (stage "reflect": the rasterisers, on the sampling grid they write).
FUSED_METHODS = {"color_batch": ("mesh", "splat", "raymarch"), "reflect": ("mesh", "splat")}

# What the forced() blocks around the call set, outermost first: (engine, the stages it
# applies to, or None for all).
_FORCED: contextvars.ContextVar[tuple[tuple[str, tuple[str, ...] | None], ...]] = (
    contextvars.ContextVar("reliefops_engine", default=()))


@dataclass(frozen=True)
class Choice:
    """The engine :func:`select` picked: ``engine`` (``"torch"`` or ``"compiled"``) and
    ``reason``, one sentence saying why (for logs, benchmarks and error messages)."""

    engine: str
    reason: str

    @property
    def compiled(self) -> bool:
        return self.engine == "compiled"


@contextlib.contextmanager
def forced(engine: str, stages: tuple[str, ...] | None = None) -> Iterator[None]:
    """Run ``stages`` (default: every stage) with ``engine`` inside the block
    (``"torch"``, ``"compiled"`` or ``"auto"``); it overrides ``RELIEFOPS_ENGINE``.  Blocks
    nest: a stage takes the engine of the innermost block that names it (or names every
    stage), so an inner block for some stages leaves the outer block's choice for the
    others.

    Example:
        >>> import reliefops as ro
        >>> with ro.engines.forced("torch"):
        ...     ro.engines.select("grid_mesh", device="cpu").engine
        'torch'
        >>> with ro.engines.forced("torch", stages=("reflect",)):
        ...     ro.engines.select("grid_mesh", device="cpu").engine
        'compiled'
        >>> with ro.engines.forced("torch"), ro.engines.forced("auto", stages=("reflect",)):
        ...     ro.engines.select("grid_mesh", device="cpu").engine
        'torch'
    """
    V.check_choice("engines.forced", "engine", engine, (*ENGINES, "auto"))
    if stages is not None:
        stages = tuple(stages)
        for stage in stages:
            V.check_choice("engines.forced", "stages", stage, STAGES)
    token = _FORCED.set((*_FORCED.get(), (engine, stages)))
    try:
        yield
    finally:
        _FORCED.reset(token)


def _forced_engine(stage: str) -> str:
    for engine, stages in reversed(_FORCED.get()):  # the innermost block naming the stage
        if stages is None or stage in stages:
            return engine
    engine = os.environ.get("RELIEFOPS_ENGINE", "auto") or "auto"
    V.check_choice("engines.select", "RELIEFOPS_ENGINE", engine, (*ENGINES, "auto"))
    return engine


# The stages fused onto a compiled visibility engine (an optimisation of its output, not a
# stage of their own): forcing "compiled" falls back to torch where they cannot run.
_FUSED_STAGES = ("color_batch", "reflect", "warp_color")


def _refusal(stage: str, *, device: str, method: str | None, needs_grad: bool,
             margin: int | str, batch: int, shading: str, backend: str,
             kernel_options: bool) -> str | None:
    """Why the compiled engine of ``stage`` does not run this call, or None where it does.
    The conditions, in order (the first that holds is the reason)."""
    if not AVAILABLE:
        return "numba is not installed"
    if device != "cpu":
        return f"the tensors are on {device}, the compiled kernels run on the CPU"
    if needs_grad:
        return ("an input asks for a gradient the compiled kernel does not give (it returns "
                "arrays)")
    if stage in ("visibility", "color_batch", "reflect") and method not in COMPILED_METHODS:
        return f"method={method!r} has no compiled engine (only {COMPILED_METHODS})"
    if stage in ("color_batch", "reflect") and method not in FUSED_METHODS[stage]:
        return (f"method={method!r} has no fused {stage} kernel (only "
                f"{FUSED_METHODS[stage]}); "
                "its fragments are fetched by the torch fetch")
    if stage == "color_batch":
        if shading != "color":
            return f'shading={shading!r} (the fused fetch is for shading="color")'
        if backend != "torch":
            return f"backend={backend!r} (the fused fetch is grid_sample's)"
        if margin != "auto":
            return "a margin (the fused fetch writes the unmasked view)"
    if stage == "reflect":
        if shading != "reflect":
            return f"shading={shading!r} (the kernel is the cube-map reflection)"
        if backend != "torch":
            return f"backend={backend!r} (the kernels fetch the normals as grid_sample does)"
        if margin != "auto":
            return "a margin (the kernels fetch the normals into the unmasked view)"
        if not kernel_options:
            return ("options the kernel does not implement (lights, tensor or extra "
                    "shading options, or an environment on another device or dtype)")
    return None


def select(stage: str, *, device="cpu", method: str | None = None, needs_grad: bool = False,
           margin: int | str = "auto", batch: int = 1, shading: str = "color",
           backend: str = "torch", kernel_options: bool = True,
           engine: str = "auto") -> Choice:
    """Which engine runs ``stage`` of a call.

    Args:
        stage: one of :data:`STAGES` (see the module's table).
        device: the device of the call's tensors (a ``torch.device`` or its type name).
        method: the render method (stages ``"visibility"``, ``"color_batch"``,
            ``"reflect"``).
        needs_grad: whether an input the stage differentiates asks for a gradient (for
            ``"visibility"``: the displacement, frame or camera; for ``"color_batch"``, also
            the colour; for ``"reflect"``, also the environment and normals; for
            ``"warp_color"``, the colour; for ``"env_lookup"``, the faces and directions).
        margin: ``render``'s margin.
        batch: the number of views.
        shading: ``render``'s shading.
        backend: ``render``'s fetch backend.
        kernel_options: for ``"reflect"``: whether the call's shading options are the ones
            the kernel implements (computed by the caller from its options).
        engine: the engine the call asks for (an op's own ``engine=`` argument):
            ``"auto"``, or ``"torch"`` / ``"compiled"`` (``"numba"``, its older name), which
            act as :func:`forced` does, for this call only.

    Returns:
        :class:`Choice`.  ``forced("torch")`` always gives the torch engine.
        ``forced("compiled")`` gives the compiled one wherever it can compute the call (a
        refusal for speed alone is overridden), raises a ``ValueError`` naming why where a
        stage's compiled engine cannot, and leaves the stages fused onto the visibility
        kernel (``"color_batch"``, ``"reflect"``, ``"warp_color"``) to torch where they
        cannot run.

    Example:
        >>> select("visibility", device="cpu", method="two_pass").engine
        'torch'
    """
    V.check_choice("engines.select", "stage", stage, STAGES)
    device = getattr(device, "type", device)
    V.check_choice("engines.select", "engine", engine, (*ENGINES, "auto", "numba"))
    engine = "compiled" if engine == "numba" else engine
    force = _forced_engine(stage) if engine == "auto" else engine
    if force == "torch":
        return Choice("torch", "the torch engine is forced")
    why = _refusal(stage, device=str(device), method=method, needs_grad=needs_grad,
                   margin=margin, batch=batch, shading=shading, backend=backend,
                   kernel_options=kernel_options)
    if why is None:
        return Choice("compiled", "CPU tensors, numba installed, nothing the kernel lacks")
    if force == "compiled":
        if stage not in _FUSED_STAGES:
            V.fail("engines.select", "engine", f"a call the compiled {stage} engine can run",
                   why, 'leave the engine on "auto" (engines.forced("auto")) for this call')
    return Choice("torch", why)


def compiled_on_threads(device, method, tensors) -> bool:
    """Whether a render call runs compiled kernels on several threads: more than one torch
    thread, ``device`` the CPU (a ``torch.device`` or its type name), numba installed, a
    ``method`` with a compiled engine, and none of ``tensors`` (None entries skipped) asking
    for a gradient.  ``render`` and ``render_object`` then run their torch ops on one thread
    while the kernels keep the caller's count
    (:func:`reliefops.engines._threads.kernels_keep_threads`).

    Example:
        >>> import reliefops as ro
        >>> ro.engines.compiled_on_threads("cuda", "mesh", [])
        False
        >>> ro.engines.compiled_on_threads("cpu", "two_pass", [])
        False
    """
    if (not isinstance(method, str) or torch.get_num_threads() <= 1
            or getattr(device, "type", device) != "cpu" or not AVAILABLE
            or method not in COMPILED_METHODS):
        return False
    if not torch.is_grad_enabled():
        return True
    return not any(x is not None and x.requires_grad for x in tensors)
