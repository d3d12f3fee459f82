"""One generic kernel checker for every reliefops op (in the spirit of torchvision's v2 tests).

Each op is registered once in :data:`CASES` as a :class:`KernelCase`: the callable, and a
factory that builds its inputs for a given batch of *shared* inputs (textures, images, offset
maps) and of *view* inputs (cameras, camera centres, sample coordinates).  The same checks
then run on every case (see ``tests/test_kernel_checker.py``):

- :func:`check_no_mutation`: the op leaves every input tensor bit-identical (compared with a
  deep clone taken before the call);
- :func:`check_dtype_device`: float outputs have the inputs' dtype (float32 and float64),
  bool outputs stay bool, and everything stays on the inputs' device;
- :func:`check_batched_equals_looped`: the batched call equals the per-item calls, both for
  B shared inputs with B views and for one shared input broadcast over N views;
- :func:`check_empty_batch`: B = 0 (and one shared input with 0 views) gives empty outputs
  whose trailing shapes match a batch of one;
- :func:`check_empty_semantics`: where nothing is seen, colour is 0, depth is +inf, coords
  are NaN, offsets and displacement are 0, and there is no NaN anywhere else.

To register a new op, append a :class:`KernelCase` to :data:`CASES` (or call
:func:`register`); ``requires`` names a module that must exist (the case is skipped with a
clear reason until it lands).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
import torch

import reliefops as ro
from reliefops import fragments
from reliefops.ops import fetch as fetch_ops
from reliefops.ops import prewarp as prewarp_ops
from reliefops.ops.raster import rasterize_grid_mesh

__all__ = [
    "float32_default_dtype",
    "KernelCase",
    "CASES",
    "register",
    "case_ids",
    "leaves",
    "take",
    "clone_tree",
    "check_no_mutation",
    "check_dtype_device",
    "check_batched_equals_looped",
    "check_empty_batch",
    "check_empty_semantics",
    "skip_reason",
    "scene_texture",
    "scene_frame",
    "scene_cameras",
]

@pytest.fixture(autouse=True)
def float32_default_dtype():
    """Run a test under torch's float32 default dtype and restore the previous one.

    Some test modules set ``torch.set_default_dtype(torch.float64)`` at import; pytest
    imports every module before running any test, so without this a test's untyped
    ``torch.rand`` depends on which files were collected.  Import it into a test module
    (``from tests.checker import float32_default_dtype``) to make it autouse there.
    """
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    yield
    torch.set_default_dtype(previous)


# --------------------------------------------------------------------------------------
# Small scenes shared by the factories: tiny sizes so the whole checker runs in seconds.
TEX_SIZE = (12, 16)  # (H, W)
VIEW_SIZE = (20, 24)  # (h, w)


def scene_texture(batch: int, dtype: torch.dtype, device: torch.device | str = "cpu",
                  channels: int = 3, seed: int = 0, mask: bool = False) -> ro.ReliefTexture:
    """A relief with a smooth bump and a sharp block (walls), different per batch item."""
    gen = torch.Generator().manual_seed(seed)
    height, width = TEX_SIZE
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                            torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    items = []
    for b in range(batch):
        cx, cy = 5.0 + 2.0 * b, 6.0 - 0.5 * b
        disp = 0.6 * torch.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / 8.0)
        disp[2:5, 10 + b % 3:13 + b % 3] = 0.8 - 0.05 * b
        items.append(disp)
    disp = (torch.stack(items)[:, None] if batch else torch.zeros(0, 1, height, width,
                                                                 dtype=torch.float64))
    color = torch.rand(batch, channels, height, width, generator=gen, dtype=torch.float64)
    texel_mask = None
    if mask:
        texel_mask = torch.ones(batch, 1, height, width, dtype=torch.bool)
        texel_mask[:, :, -3:, :4] = False
        texel_mask = texel_mask.to(device)
    return ro.ReliefTexture(color.to(device, dtype), disp.clamp(0, 1).to(device, dtype),
                            mask=texel_mask)


def _rotation(axis, angle: float) -> torch.Tensor:
    """Rodrigues rotation matrix ``(3, 3)`` float64 about ``axis`` by ``angle`` radians."""
    axis = torch.as_tensor(axis, dtype=torch.float64)
    x, y, z = (axis / axis.norm()).tolist()
    skew = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)
    return (torch.eye(3, dtype=torch.float64) + math.sin(angle) * skew
            + (1 - math.cos(angle)) * skew @ skew)


def scene_frame(batch: int, dtype: torch.dtype, device: torch.device | str = "cpu"
                ) -> ro.ReliefFrame:
    """Quads tilted off the world axes, one per batch item; ``batch = 0`` gives one frame
    (it broadcasts against an empty batch)."""
    frames = [ro.ReliefFrame.from_quad(torch.tensor([0.05 * b, 0.0, 0.0], dtype=torch.float64),
                                       (1.2, 0.9), 0.25,
                                       rotation=_rotation([0.3, 1.0, 0.4], 0.3 + 0.1 * b))
              for b in range(max(batch, 1))]
    return ro.ReliefFrame(*(torch.cat([getattr(fr, f.name) for fr in frames]).to(device, dtype)
                            for f in dataclasses.fields(ro.ReliefFrame)))


def scene_cameras(batch: int, dtype: torch.dtype, device: torch.device | str = "cpu",
                  size: tuple[int, int] = VIEW_SIZE) -> ro.Camera:
    """Cameras in front of the quads (``h > 0``), oblique enough to see walls and leave
    empty pixels around the quad, different per batch item."""
    eyes = torch.tensor([[0.6, -0.5, -1.7], [-0.5, 0.3, -1.5], [0.2, 0.7, -2.0],
                         [-0.7, -0.6, -1.6]], dtype=torch.float64)
    eye = eyes[torch.arange(batch) % len(eyes)]
    height, width = size
    K = torch.tensor([[22.0, 0.0, (width - 1) / 2], [0.0, 21.0, (height - 1) / 2],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam = ro.Camera.look_at(eye, torch.zeros(3, dtype=torch.float64),
                            torch.tensor([0.1, -1.0, 0.0], dtype=torch.float64), K, size)
    return cam.to(device=device, dtype=dtype)


# --------------------------------------------------------------------------------------
# Tree utilities over inputs/outputs made of tensors, dataclasses, dicts and sequences.

def _is_dataclass_instance(x: Any) -> bool:
    return dataclasses.is_dataclass(x) and not isinstance(x, type)


def leaves(tree: Any, prefix: str = "out") -> list[tuple[str, Any]]:
    """Flatten to ``(path, leaf)`` pairs; tensors and plain values (ints, tuples of ints)
    are leaves, ``None`` is dropped."""
    if tree is None:
        return []
    if isinstance(tree, torch.Tensor):
        return [(prefix, tree)]
    if _is_dataclass_instance(tree):
        out = []
        for f in dataclasses.fields(tree):
            out += leaves(getattr(tree, f.name), f"{prefix}.{f.name}")
        return out
    if isinstance(tree, dict):
        out = []
        for k, v in tree.items():
            out += leaves(v, f"{prefix}[{k!r}]")
        return out
    if isinstance(tree, (list, tuple)) and any(
            isinstance(x, torch.Tensor) or _is_dataclass_instance(x) for x in tree):
        out = []
        for i, v in enumerate(tree):
            out += leaves(v, f"{prefix}[{i}]")
        return out
    return [(prefix, tree)]


def _map_tensors(tree: Any, fn: Callable[[torch.Tensor], Any]) -> Any:
    if isinstance(tree, torch.Tensor):
        return fn(tree)
    if _is_dataclass_instance(tree):
        changes = {f.name: _map_tensors(getattr(tree, f.name), fn)
                   for f in dataclasses.fields(tree)}
        return dataclasses.replace(tree, **changes)
    if isinstance(tree, dict):
        return {k: _map_tensors(v, fn) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_map_tensors(v, fn) for v in tree]
    if isinstance(tree, tuple):
        return tuple(_map_tensors(v, fn) for v in tree)
    return tree


def clone_tree(tree: Any) -> Any:
    """A deep copy with every tensor cloned."""
    return _map_tensors(tree, lambda t: t.clone())


def take(tree: Any, index: int, batch: int) -> Any:
    """Item ``index`` of every batched tensor (leading size ``batch``), kept as a batch of 1;
    tensors with a leading size of 1 are shared (broadcast) and pass through."""
    def pick(t: torch.Tensor) -> torch.Tensor:
        if t.ndim >= 1 and t.shape[0] == batch and batch != 1:
            return t[index:index + 1]
        return t
    return _map_tensors(tree, pick)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bit-identical values (NaN equal to NaN), same shape and dtype."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.is_floating_point():
        both_nan = torch.isnan(a) & torch.isnan(b)
        return bool(((a == b) | both_nan).all())
    return bool(torch.equal(a, b))


# --------------------------------------------------------------------------------------
@dataclass
class KernelCase:
    """One op under the checker.

    Attributes:
        name: the test id.
        fn: called as ``fn(**inputs)``.
        make: ``make(n_shared, n_view, dtype, device) -> dict`` of inputs; shared inputs
            (textures, images, offset maps, frames) get batch ``n_shared``, view inputs
            (cameras, centres, coordinates) ``n_view``.  ``n_shared = 1`` with ``n_view = N``
            is the broadcast case.
        semantics: optional ``semantics(output)`` asserting the empty-region rules; the
            default asserts no NaN in any float output.
        empty_batch_error: a regex if an empty batch is *documented* to raise instead.
        requires: a module that must exist (skip with a reason until it lands).
        atol: tolerance of batched vs looped; None: float rounding only (a batched matmul
            may round differently from a single one), see ``_ROUNDING``.
    """

    name: str
    fn: Callable[..., Any]
    make: Callable[[int, int, torch.dtype, Any], dict]
    semantics: Callable[[Any], None] | None = None
    empty_batch_error: str | None = None
    requires: str | None = None
    atol: float | None = None
    tags: tuple[str, ...] = field(default_factory=tuple)


CASES: list[KernelCase] = []

# Batched vs looped may differ by float rounding only (batched einsum/matmul kernels round
# differently); anything larger is a batching bug.  Masks and integer outputs must be equal.
_ROUNDING = {torch.float32: 2e-6, torch.float64: 1e-12}


def register(case: KernelCase) -> KernelCase:
    CASES.append(case)
    return case


def case_ids(cases: list[KernelCase]) -> list[str]:
    return [c.name for c in cases]


def skip_reason(case: KernelCase) -> str | None:
    """Why ``case`` cannot run yet (its module is missing), or None."""
    if case.requires is not None and importlib.util.find_spec(case.requires) is None:
        return f"{case.requires} does not exist yet (method not implemented)"
    return None


# --------------------------------------------------------------------------------------
# Empty-region rules.

def no_nan(output: Any) -> None:
    for path, leaf in leaves(output):
        if isinstance(leaf, torch.Tensor) and leaf.is_floating_point():
            assert not bool(torch.isnan(leaf).any()), f"{path} has NaN"


def render_semantics(out: ro.RenderResult) -> None:
    """DESIGN.md: colour 0 where empty, depth +inf, coords NaN; finite where seen."""
    mask = out.mask
    assert mask.dtype == torch.bool
    empty = ~mask
    assert bool(empty.any()) and bool(mask.any()), "the scene should have both (test design)"
    assert not bool(torch.isnan(out.color).any()), "color has NaN"
    assert not bool(torch.isnan(out.depth).any()), "depth has NaN"
    assert bool((out.color * empty == 0).all()), "color is not 0 where empty"
    assert bool(torch.isposinf(out.depth[empty]).all()), "depth is not +inf where empty"
    assert bool(torch.isnan(out.coords.expand(-1, 2, -1, -1)[empty.expand(-1, 2, -1, -1)]).all()
                ), "coords are not NaN where empty"
    assert bool(torch.isfinite(out.depth[mask]).all()) and bool((out.depth[mask] > 0).all())
    assert bool(torch.isfinite(out.coords[mask.expand(-1, 2, -1, -1)]).all())


def surface_semantics(out: dict) -> None:
    render_semantics(ro.RenderResult(torch.zeros_like(out["depth"]), out["depth"], out["mask"],
                                     out["coords"]))
    assert bool((out["displacement"][~out["mask"]] == 0).all())
    assert bool(torch.isfinite(out["rays"]).all())


def offset_map_semantics(om: prewarp_ops.OffsetMap) -> None:
    no_nan(om)
    empty = ~om.mask
    assert bool(om.mask.any()), "the offset map should cover something (test design)"
    assert bool((om.offsets * empty == 0).all()), "offsets are not 0 where empty"
    assert bool((om.displacement[empty] == 0).all()), "displacement is not 0 where empty"
    src = om.source()
    assert bool(torch.isnan(src[empty.expand(-1, 2, -1, -1)]).all())


def sampled_offset_semantics(out: tuple) -> None:
    source, displacement, mask = out
    empty = ~mask
    assert bool(mask.any()) and bool(empty.any()), "both covered and empty (test design)"
    assert bool(torch.isnan(source[empty.expand(-1, 2, -1, -1)]).all())
    assert bool(torch.isfinite(source[mask.expand(-1, 2, -1, -1)]).all())
    assert not bool(torch.isnan(displacement).any())
    assert bool((displacement[empty] == 0).all())


def texel_fetch_semantics(out: torch.Tensor) -> None:
    no_nan(out)
    # The factories put NaN coordinates in the first row: they must fetch exactly 0.
    assert bool((out[:, :, 0, :3] == 0).all()), "NaN coordinates must fetch 0"


# --------------------------------------------------------------------------------------
# Factories.

def _centres(cam: ro.Camera) -> torch.Tensor:
    return cam.center


def make_frame_and_centre(n_shared, n_view, dtype, device):
    return {"frame": scene_frame(n_shared, dtype, device),
            "camera_center": _centres(scene_cameras(n_view, dtype, device)),
            "tex_size": TEX_SIZE}


def make_prewarp_coordinates(n_shared, n_view, dtype, device):
    tex = scene_texture(n_shared, dtype, device)
    frame = scene_frame(1, dtype, device)
    k = prewarp_ops.prewarp_constants(frame, _centres(scene_cameras(n_view, dtype, device)),
                                      TEX_SIZE)
    if n_view:
        # One item with its eye *inside* the relief volume (1 + k3 d <= 0 for the block).
        k = k.clone()
        k[-1, 2] = -1.0 / 0.5
    return {"displacement": tex.displacement, "constants": k}


def make_offset_map(n_shared, n_view, dtype, device, method="mesh", margin=0):
    return {"tex": scene_texture(n_shared, dtype, device, mask=True),
            "frame": scene_frame(n_shared, dtype, device),
            "camera_center": _centres(scene_cameras(n_view, dtype, device)),
            "method": method, "margin": margin}


def make_sample_texels(n_shared, n_view, dtype, device, backend="torch", channels=3):
    gen = torch.Generator().manual_seed(3)
    image = torch.rand(n_shared, channels, 7, 9, generator=gen, dtype=torch.float64)
    coords = torch.rand(n_view, 2, 5, 6, generator=gen, dtype=torch.float64)
    coords = coords * torch.tensor([13.0, 11.0], dtype=torch.float64)[:, None, None] - 2.0
    coords[:, :, 0, :3] = float("nan")
    return {"image": image.to(device, dtype), "coords": coords.to(device, dtype),
            "backend": backend}


def _offset_map_for(n_shared, n_view, dtype, device, margin=2):
    """An offset map with batch max(n_shared, n_view) when views differ, else n_shared."""
    inputs = make_offset_map(n_shared, n_view, dtype, device, margin=margin)
    return prewarp_ops.offset_map(**inputs)


def make_fetch_offset(n_shared, n_view, dtype, device, backend="torch"):
    # The texture is shared, the offset map follows the views.
    tex = scene_texture(n_shared, dtype, device)
    om = _offset_map_for(1, n_view, dtype, device)
    return {"image": tex.color, "offset_map": om, "backend": backend}


def make_sample_offset_map(n_shared, n_view, dtype, device):
    om = _offset_map_for(n_shared, n_shared, dtype, device)
    gen = torch.Generator().manual_seed(5)
    positions = torch.rand(n_view, 2, 6, 7, generator=gen, dtype=torch.float64)
    positions = positions * torch.tensor([24.0, 20.0], dtype=torch.float64)[:, None, None] - 4.0
    return {"offset_map": om, "positions": positions.to(device, dtype)}


def make_render(n_shared, n_view, dtype, device, method="mesh", backend="torch", margin="auto"):
    return {"tex": scene_texture(n_shared, dtype, device, mask=True),
            "frame": scene_frame(1, dtype, device),
            "cam": scene_cameras(n_view, dtype, device),
            "method": method, "backend": backend, "margin": margin}


def make_raster(n_shared, n_view, dtype, device):
    """A warped 6x7 vertex grid per view (the rasteriser has no shared input)."""
    gen = torch.Generator().manual_seed(7)
    ys, xs = torch.meshgrid(torch.arange(6, dtype=torch.float64),
                            torch.arange(7, dtype=torch.float64), indexing="ij")
    grid = torch.stack([xs * 2.1 + 0.7, ys * 1.9 + 0.4])[None].repeat(n_view, 1, 1, 1)
    grid = grid + 0.3 * torch.rand(grid.shape, generator=gen, dtype=torch.float64)
    weight = 0.5 + torch.rand(n_view, 1, 6, 7, generator=gen, dtype=torch.float64)
    valid = torch.ones(n_view, 1, 6, 7, dtype=torch.bool)
    valid[:, :, 0, 0] = False
    attributes = torch.cat([grid, weight], 1)
    return {"positions": grid.to(device, dtype), "weight": weight.to(device, dtype),
            "valid": valid.to(device), "attributes": attributes.to(device, dtype),
            "size": (14, 17), "front_sign": torch.ones(n_view, dtype=dtype, device=device)}


def _bind(factory, **kw):
    def make(n_shared, n_view, dtype, device):
        return factory(n_shared, n_view, dtype, device, **kw)
    return make


register(KernelCase("frame_coordinates", prewarp_ops.frame_coordinates, make_frame_and_centre))
register(KernelCase("prewarp_constants", prewarp_ops.prewarp_constants, make_frame_and_centre))
register(KernelCase("prewarp_coordinates", prewarp_ops.prewarp_coordinates,
                    make_prewarp_coordinates))
for _engine in ("torch", "numba"):
    register(KernelCase(f"rasterize_grid_mesh-{_engine}",
                        lambda _engine=_engine, **kw: rasterize_grid_mesh(**kw, engine=_engine),
                        make_raster, requires="numba" if _engine == "numba" else None))
_METHOD_MODULES = {"mesh": None, "two_pass": "reliefops.ops._two_pass",
                   "splat": "reliefops.ops._splat"}
for _method, _module in _METHOD_MODULES.items():
    for _margin in (0, 3):
        register(KernelCase(f"offset_map-{_method}-margin{_margin}", prewarp_ops.offset_map,
                            _bind(make_offset_map, method=_method, margin=_margin),
                            semantics=offset_map_semantics, requires=_module))
# Both backends must give the per-item results up to float rounding (the opencv backend
# remaps every batch item on its own: stacking items into one tall image once made item i
# round at row ~i * pitch, 2e-4 off at B = 100).
_ATOL = {"torch": None, "opencv": None}
for _backend in fetch_ops.BACKENDS:
    for _channels in (1, 3, 4, 5):
        register(KernelCase(f"sample_texels-{_backend}-C{_channels}", fetch_ops.sample_texels,
                            _bind(make_sample_texels, backend=_backend, channels=_channels),
                            semantics=texel_fetch_semantics, atol=_ATOL[_backend]))
    register(KernelCase(f"fetch_offset-{_backend}", fetch_ops.fetch_offset,
                        _bind(make_fetch_offset, backend=_backend), atol=_ATOL[_backend]))
register(KernelCase("sample_offset_map", fetch_ops.sample_offset_map, make_sample_offset_map,
                    semantics=sampled_offset_semantics))
# render's methods: the offset-map methods plus the per-pixel ray search, each by every
# visibility engine registered for it (reliefops.fragments.ENGINES), forced: a new engine
# gets every check by being registered.


def _forced(fn: Callable, engine: str) -> Callable:
    def run(**kwargs):
        tex = kwargs.get("tex")
        if engine == "compiled" and tex is not None and tex.device.type != "cpu":
            pytest.skip("the compiled engines run on the CPU")
        with ro.engines.forced(engine):
            return fn(**kwargs)
    return run


_RENDER_METHODS = {**_METHOD_MODULES, "raymarch": None}
for (_method, _engine) in sorted(fragments.ENGINES):
    _module = _RENDER_METHODS[_method]
    _requires = "numba" if _engine == "compiled" else _module
    register(KernelCase(f"visible_surface-{_method}-{_engine}",
                        _forced(ro.visible_surface, _engine),
                        lambda n, m, dt, dev, _method=_method: {
                            k: v for k, v in make_render(n, m, dt, dev, method=_method).items()
                            if k != "backend"},
                        semantics=surface_semantics, requires=_requires))
    for _backend in fetch_ops.BACKENDS:
        register(KernelCase(f"render-{_method}-{_engine}-{_backend}",
                            _forced(ro.render, _engine),
                            _bind(make_render, method=_method, backend=_backend),
                            semantics=render_semantics, requires=_requires,
                            atol=_ATOL[_backend]))
for _method in ("mesh", "splat"):  # drawn in the view, then clipped to the margin
    register(KernelCase(f"render-{_method}-torch-margin0", ro.render,
                        _bind(make_render, method=_method, margin=0),
                        semantics=render_semantics))


# --------------------------------------------------------------------------------------
# The checks.

def _call(case: KernelCase, inputs: dict) -> Any:
    return case.fn(**inputs)


def check_no_mutation(case: KernelCase, dtype: torch.dtype, device="cpu") -> None:
    inputs = case.make(2, 2, dtype, device)
    before = clone_tree(inputs)
    _call(case, inputs)
    for (path, after_leaf), (_, before_leaf) in zip(leaves(inputs, "input"),
                                                    leaves(before, "input"), strict=True):
        if isinstance(after_leaf, torch.Tensor):
            assert _same(after_leaf, before_leaf), f"{case.name} modified {path} in place"


def check_dtype_device(case: KernelCase, dtype: torch.dtype, device="cpu") -> None:
    inputs = case.make(2, 2, dtype, device)
    out = _call(case, inputs)
    found = 0
    for path, leaf in leaves(out):
        if not isinstance(leaf, torch.Tensor):
            continue
        found += 1
        assert leaf.device == torch.device(device), f"{path} on {leaf.device}, not {device}"
        if leaf.is_floating_point():
            assert leaf.dtype == dtype, f"{path} is {leaf.dtype}, expected {dtype}"
        else:
            assert leaf.dtype in (torch.bool, torch.int64), f"{path} has dtype {leaf.dtype}"
    assert found, f"{case.name} returned no tensor"


def _assert_match(case: KernelCase, batched: Any, looped: list[Any], batch: int) -> None:
    batched_leaves = leaves(batched)
    per_item = [leaves(o) for o in looped]
    for k, (path, leaf) in enumerate(batched_leaves):
        for i in range(batch):
            item_path, item_leaf = per_item[i][k]
            assert item_path == path
            if not isinstance(leaf, torch.Tensor):
                assert leaf == item_leaf, f"{path}: {leaf!r} batched vs {item_leaf!r} alone"
                continue
            got = leaf[i:i + 1]
            assert got.shape == item_leaf.shape, (
                f"{case.name} {path}[{i}]: shape {tuple(got.shape)} vs {tuple(item_leaf.shape)}")
            if not leaf.is_floating_point():
                assert _same(got, item_leaf), (
                    f"{case.name} {path}[{i}] differs from the per-item call: "
                    f"{_max_diff(got, item_leaf):.3g} element(s)")
                continue
            atol = case.atol if case.atol is not None else _ROUNDING[leaf.dtype]
            torch.testing.assert_close(got, item_leaf, atol=atol, rtol=0, equal_nan=True,
                                       msg=lambda m, p=path, i=i: f"{case.name} {p}[{i}]: {m}")


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    if not a.is_floating_point():
        return float((a != b).sum())
    both = torch.isfinite(a) & torch.isfinite(b)
    mismatch_inf = int(((a != b) & ~both & ~(torch.isnan(a) & torch.isnan(b))).sum())
    diff = (a - b)[both].abs().max() if bool(both.any()) else torch.tensor(0.0)
    return float(diff) + 1e9 * mismatch_inf


def check_batched_equals_looped(case: KernelCase, dtype: torch.dtype, broadcast: bool,
                                batch: int = 3, device="cpu") -> None:
    inputs = case.make(1 if broadcast else batch, batch, dtype, device)
    batched = _call(case, inputs)
    looped = [_call(case, take(inputs, i, batch)) for i in range(batch)]
    _assert_match(case, batched, looped, batch)


def check_empty_batch(case: KernelCase, dtype: torch.dtype, broadcast: bool,
                      device="cpu") -> None:
    reference = _call(case, case.make(1, 1, dtype, device))
    inputs = case.make(1 if broadcast else 0, 0, dtype, device)
    if case.empty_batch_error is not None:
        import pytest

        with pytest.raises(ValueError, match=case.empty_batch_error):
            _call(case, inputs)
        return
    out = _call(case, inputs)
    ref_leaves = leaves(reference)
    out_leaves = leaves(out)
    assert len(ref_leaves) == len(out_leaves)
    for (path, leaf), (_, ref) in zip(out_leaves, ref_leaves, strict=True):
        if not isinstance(leaf, torch.Tensor):
            continue
        assert leaf.shape[0] == 0, f"{path}: batch {leaf.shape[0]}, expected 0"
        if "offset_map" not in case.name:  # offset maps may size their domain freely
            assert leaf.shape[1:] == ref.shape[1:], (
                f"{path}: shape {tuple(leaf.shape)}, expected (0, *{tuple(ref.shape[1:])})")
        assert leaf.dtype == ref.dtype


def check_empty_semantics(case: KernelCase, dtype: torch.dtype, device="cpu") -> None:
    out = _call(case, case.make(2, 2, dtype, device))
    (case.semantics or no_nan)(out)
