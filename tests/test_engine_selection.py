"""The one selection point (reliefops.engines.select) and the fragment contract.

Which engine runs is decided by one function, from the stage, device, method, gradient
needs, margin, batch, shading and backend; forcing an engine works for every stage; the
public results never show which engine ran.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops import engines, fragments
from reliefops.app.demo import demo_frame, demo_texture, orbit_cameras
from reliefops.engines import mesh_cpu
from reliefops.ops.projection import relief_projection

needs_numba = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")


def _scene(dtype=torch.float64, views=1):
    g = torch.Generator().manual_seed(3)
    color = torch.rand(1, 3, 12, 16, generator=g, dtype=dtype)
    disp = torch.rand(1, 1, 12, 16, generator=g, dtype=dtype) * 0.5
    frame = ro.ReliefFrame.from_quad([0.0, 0, 0], (1.2, 0.9), height_scale=0.25).to(dtype)
    K = torch.tensor([[50.0, 0, 23.5], [0, 50.0, 17.5], [0, 0, 1]], dtype=dtype)
    eyes = torch.tensor([[0.3 + 0.1 * i, -0.4, -1.8] for i in range(views)], dtype=dtype)
    cam = ro.Camera.look_at(eyes, torch.zeros(views, 3, dtype=dtype),
                            torch.tensor([[0.0, -1, 0]] * views, dtype=dtype), K, (36, 48))
    return ro.ReliefTexture(color, disp), frame, cam


# --- the selection -------------------------------------------------------------------------


@needs_numba
def test_cpu_calls_without_gradients_take_the_compiled_engines():
    assert engines.select("visibility", device="cpu", method="mesh").compiled
    assert engines.select("visibility", device=torch.device("cpu"), method="splat").compiled
    assert engines.select("grid_mesh", device="cpu").compiled
    assert engines.select("warp_frame", device="cpu").compiled
    assert engines.select("warp_color", device="cpu").compiled
    assert engines.select("color_batch", device="cpu", method="mesh", batch=4).compiled
    # the mesh kernel fetches the colour itself: one view too
    assert engines.select("color_batch", device="cpu", method="mesh", batch=1).compiled
    # and so do the splat kernel and the ray-march, at each hit
    assert engines.select("color_batch", device="cpu", method="splat", batch=1).compiled
    assert engines.select("color_batch", device="cpu", method="raymarch", batch=1).compiled
    assert engines.select("reflect", device="cpu", method="mesh", shading="reflect").compiled


@pytest.mark.parametrize(("stage", "call", "reason"), [
    ("visibility", {"device": "cuda", "method": "mesh"}, "on cuda"),
    ("visibility", {"method": "mesh", "needs_grad": True}, "gradient"),
    ("color_batch", {"method": "two_pass", "batch": 4}, "no compiled engine"),
    ("reflect", {"method": "raymarch", "shading": "reflect"}, "no fused reflect kernel"),
    ("visibility", {"method": "two_pass"}, "no compiled engine"),
    ("color_batch", {"method": "mesh", "batch": 4, "backend": "opencv"}, "backend"),
    ("color_batch", {"method": "mesh", "batch": 4, "margin": 0}, "margin"),
    ("reflect", {"method": "mesh", "shading": "reflect", "kernel_options": False},
     "options"),
    ("reflect", {"method": "mesh", "shading": "reflect", "backend": "opencv"}, "backend"),
    ("grid_mesh", {"needs_grad": True}, "gradient"),
    ("warp_color", {"needs_grad": True}, "gradient"),
])
@needs_numba
def test_each_refusal_names_its_reason(stage, call, reason):
    choice = engines.select(stage, **call)
    assert choice.engine == "torch"
    assert reason in choice.reason


def test_forcing_torch_wins_everywhere_and_is_scoped():
    with engines.forced("torch"):
        assert not engines.select("visibility", device="cpu", method="mesh").compiled
        with engines.forced("auto"):
            assert engines.select("visibility", device="cpu", method="mesh").compiled == (
                mesh_cpu.AVAILABLE)
    assert engines.select("grid_mesh", device="cpu").compiled == mesh_cpu.AVAILABLE


@needs_numba
def test_forcing_one_stage_leaves_the_others_alone():
    with engines.forced("torch", stages=("reflect",)):
        assert engines.select("visibility", device="cpu", method="mesh").compiled
        assert not engines.select("reflect", device="cpu", method="mesh",
                                  shading="reflect").compiled


@needs_numba
def test_forcing_compiled_falls_back_on_fused_stages_and_raises_on_the_others():
    with engines.forced("compiled"):
        assert engines.select("color_batch", device="cpu", method="splat", batch=1).compiled
        # a fused stage that cannot run falls back to torch ...
        assert not engines.select("color_batch", device="cpu", method="mesh", batch=4,
                                  margin=0).compiled
        assert not engines.select("warp_color", device="cpu", needs_grad=True).compiled
        # ... a primary stage that cannot run is an error naming why
        with pytest.raises(ValueError, match=r"engines.select: `engine` must be a call the "
                                             r"compiled visibility engine can run.*but got "
                                             r"method='two_pass' has no compiled engine"):
            engines.select("visibility", device="cpu", method="two_pass")


def test_the_environment_variable_forces_an_engine(monkeypatch):
    monkeypatch.setenv("RELIEFOPS_ENGINE", "torch")
    assert engines.select("visibility", device="cpu", method="mesh").reason == (
        "the torch engine is forced")
    monkeypatch.setenv("RELIEFOPS_ENGINE", "fastest")
    with pytest.raises(ValueError, match=r"RELIEFOPS_ENGINE.*but got 'fastest'"):
        engines.select("visibility", device="cpu", method="mesh")


def test_bad_arguments_get_clear_errors():
    with pytest.raises(ValueError, match=r"engines.forced: `engine` must be one of.*"
                                         r"but got 'numba2'"):
        with engines.forced("numba2"):
            pass
    with pytest.raises(ValueError, match=r"`stages` must be one of.*but got 'shade'"):
        with engines.forced("torch", stages=("shade",)):
            pass
    with pytest.raises(ValueError, match=r"engines.select: `stage` must be one of"):
        engines.select("render")
    with pytest.raises(ValueError, match=r"engines.select: `engine` must be one of"):
        engines.select("grid_mesh", engine="gpu")


def test_every_render_method_has_a_torch_reference_engine():
    assert {m for m, _ in fragments.ENGINES} == set(fragments.RENDER_METHODS)
    for method in fragments.RENDER_METHODS:
        assert (method, "torch") in fragments.ENGINES


# --- the fragment contract -----------------------------------------------------------------


@needs_numba
@pytest.mark.parametrize("method", ["mesh", "splat"])
def test_visible_surface_is_the_same_dict_whichever_engine_ran(method):
    tex, frame, cam = _scene()
    results = {}
    for engine in engines.ENGINES:
        with engines.forced(engine):
            results[engine] = ro.visible_surface(tex, frame, cam, method=method)
    compiled, reference = results["compiled"], results["torch"]
    assert set(compiled) == set(reference) == {"coords", "mask", "depth", "displacement",
                                               "rays"}
    assert torch.equal(compiled["mask"], reference["mask"])
    both = compiled["mask"]
    torch.testing.assert_close(compiled["depth"][both], reference["depth"][both],
                               rtol=1e-9, atol=0)
    torch.testing.assert_close(compiled["coords"].nan_to_num(-1),
                               reference["coords"].nan_to_num(-1), rtol=0, atol=1e-8)


def test_the_deprecated_surface_keys_warn():
    tex, frame, cam = _scene()
    surface = ro.visible_surface(tex, frame, cam)
    with pytest.warns(DeprecationWarning, match=r'visible_surface\(\)\["grid"\] is deprecated'):
        grid = surface["grid"]
    assert torch.equal(grid, surface["coords"].nan_to_num(0.0))
    with pytest.warns(DeprecationWarning, match="sampling_grid"):
        assert surface["sampling_grid"] is None
    with pytest.raises(KeyError):
        surface["plan"]


def test_the_set_up_is_one_function_for_tensors_and_arrays():
    """relief_projection on float64 tensors and on NumPy arrays: the same numbers."""
    tex, frame, cam = _scene()
    args = (frame.origin, frame.u_axis, frame.v_axis, frame.height, cam.K, cam.R, cam.t)
    torch_view = relief_projection(*args, tex.size, side=1, cull=-1.0)
    numpy_view = relief_projection(*(x.numpy() for x in args), tex.size, side=1, cull=-1.0)
    for name in ("coeffs", "height", "front", "depth_rate"):
        expected = torch.from_numpy(np.array(getattr(numpy_view, name)))
        torch.testing.assert_close(getattr(torch_view, name), expected, rtol=1e-12, atol=1e-12)
    assert torch_view.near == pytest.approx(numpy_view.near)
    # the homogeneous pixel of texel (u, v, d) is K (R X + t)
    u, v, d = 3.5, 7.25, 0.4
    X = (frame.origin[0] + u / 16 * frame.u_axis[0] + v / 12 * frame.v_axis[0]
         + d * frame.height[0])
    expected = cam.K[0] @ (cam.R[0] @ X + cam.t[0])
    c = torch_view.coeffs[0]
    torch.testing.assert_close(c[0] + u * c[1] + v * c[2] + d * c[3], expected)


def test_geometry_gradients_take_the_torch_engine_and_reach_the_displacement():
    """A gradient asked of the displacement runs the differentiable torch engine (the
    compiled kernels give arrays); depth then depends on it."""
    tex, frame, cam = _scene()
    disp = tex.displacement.clone().requires_grad_(True)
    out = ro.render(ro.ReliefTexture(tex.color, disp), frame, cam)
    depth = torch.where(out.mask, out.depth, torch.zeros_like(out.depth))
    depth.sum().backward()
    assert disp.grad is not None and float(disp.grad.abs().sum()) > 0
    with torch.no_grad():
        plain = ro.render(tex, frame, cam)
    assert torch.equal(plain.mask, out.mask)


def test_camera_gradients_reach_the_translation():
    tex, frame, cam = _scene()
    t = cam.t.clone().requires_grad_(True)
    moved = ro.Camera(cam.K, cam.R, t, cam.size)
    out = ro.render(tex, frame, moved)
    depth = torch.where(out.mask, out.depth, torch.zeros_like(out.depth))
    depth.sum().backward()
    assert t.grad is not None and float(t.grad.abs().sum()) > 0


@pytest.mark.parametrize("engine", [
    "torch", pytest.param("compiled", marks=needs_numba)])
@pytest.mark.parametrize("method", ["mesh", "splat", "two_pass", "raymarch"])
def test_a_batch_of_textures_in_one_frame_and_camera_gives_a_batch_of_views(method, engine):
    """Only the texture is batched: every output has the texture's batch, item b equal to
    texture b rendered alone (the compiled engines once returned the frame's batch 1)."""
    if (method, engine) not in fragments.ENGINES:
        pytest.skip(f"no {engine} engine for {method!r}")
    tex, frame, cam = _scene()
    g = torch.Generator().manual_seed(5)
    other = ro.ReliefTexture(torch.rand(1, 3, 12, 16, generator=g, dtype=torch.float64),
                             torch.rand(1, 1, 12, 16, generator=g, dtype=torch.float64) * 0.5)
    both = ro.ReliefTexture(torch.cat([tex.color, other.color]),
                            torch.cat([tex.displacement, other.displacement]))
    with engines.forced(engine):
        out = ro.render(both, frame, cam, method=method)
        alone = [ro.render(t, frame, cam, method=method) for t in (tex, other)]
        surface = ro.visible_surface(both, frame, cam, method=method)
    for name in ("color", "depth", "mask", "coords"):
        value = getattr(out, name)
        assert value.shape[0] == 2, (name, value.shape)
        for b in range(2):
            torch.testing.assert_close(value[b:b + 1].nan_to_num(-7.0),
                                       getattr(alone[b], name).nan_to_num(-7.0),
                                       rtol=1e-9, atol=1e-9)
    for name in ("coords", "mask", "depth", "displacement", "rays"):
        assert surface[name].shape[0] == 2, name


@needs_numba
def test_compiled_raymarch_is_bit_identical_on_any_thread_count():
    """One view's rays split across threads: the same bits as on one thread."""
    tex, frame = demo_texture(32, dtype=torch.float64), demo_frame(dtype=torch.float64)
    cam = orbit_cameras(1, 2.2, 40.0, (48, 40), dtype=torch.float64)
    threads = torch.get_num_threads()
    try:
        results = []
        for count in (1, 2, 3):
            torch.set_num_threads(count)
            assert engines.select("visibility", device="cpu", method="raymarch").compiled
            results.append(ro.render(tex, frame, cam, method="raymarch"))
    finally:
        torch.set_num_threads(threads)
    assert int(results[0].mask.sum()) > 300
    for other in results[1:]:
        for name in ("mask", "depth", "coords", "color"):
            assert torch.equal(getattr(other, name).nan_to_num(), getattr(
                results[0], name).nan_to_num()), name


def test_forced_blocks_nest_stage_by_stage():
    """An inner block for some stages keeps the outer block's engine for the others, and the
    innermost block naming a stage decides it."""
    with engines.forced("torch"):
        with engines.forced("auto", stages=("reflect",)):
            assert engines.select("visibility", device="cpu", method="mesh").engine == "torch"
            assert engines.select("grid_mesh", device="cpu").engine == "torch"
            reflect = engines.select("reflect", device="cpu", method="mesh", shading="reflect")
            assert reflect.engine == ("compiled" if engines.AVAILABLE else "torch")
        with engines.forced("torch", stages=("color_batch",)), engines.forced("auto"):
            assert engines.select("grid_mesh", device="cpu").engine == (
                "compiled" if engines.AVAILABLE else "torch")
        assert engines.select("grid_mesh", device="cpu").engine == "torch"
    assert engines.select("grid_mesh", device="cpu").engine == (
        "compiled" if engines.AVAILABLE else "torch")
