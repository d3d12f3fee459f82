"""``torch.autograd.gradcheck`` of ``render``'s colour, depth and coords w.r.t. each geometric
input on its own (issue 16): the displacement, the frame's origin, u_axis, v_axis and height,
and the camera's R, t and K; float64, a 6 x 6 texture seen in a 12 x 12 image.

The function checked is ``render`` with the drawn pixels fixed to those of a no-grad render
(colour 0, depth 0, coords 0 elsewhere): inside that mask it is smooth at the scene's point
(no pixel centre within gradcheck's step of an occlusion boundary or a triangle edge), which is
what gradcheck needs.  What happens at boundaries is docs/gradients.md's subject
(tests/test_gradient_semantics.py).

How each input is perturbed:

- ``R`` entry by entry, as given: gradcheck's steps (1e-6, 1e-4) leave ``R`` within the
  Camera's orthonormality tolerance (1e-3), and ``render`` never re-orthonormalises it, so the
  function of the nine entries as written (``x_cam = R X + t``, rays ``R^T K^-1 p``) is checked.
- ``K`` by its top two rows: its last row must stay ``[0, 0, 1]`` (the Camera refuses anything
  else), so the six free entries are the input.
- ``raymarch``'s value is a bisection (24 halvings of a search step), so its finite difference
  carries that resolution: it is checked with a step of 1e-4 and a tolerance of 1e-4 through
  ``render``, and to 1e-6 through :func:`reliefops.ops.raymarch.raymarch_surface` with enough
  halvings (52) to reach float64's resolution, which is the implicit gradient's own accuracy.
- ``two_pass`` and ``splat`` are smooth at this scene too; they are checked in gradcheck's fast
  mode (one random projection of the Jacobian) to keep the suite's time down.

Devices: CPU always, CUDA where one is available (the torch engines are the same code there).
"""

from __future__ import annotations

import sys

import pytest
import torch

import reliefops as ro
from reliefops import engines, fragments
from reliefops.ops.raymarch import raymarch_surface

F64 = torch.float64
INPUTS = ("displacement", "origin", "u_axis", "v_axis", "height", "R", "t", "K")
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))]


def _scene(device: str) -> dict:
    """A relief seen from above at an angle, its quad's silhouette inside the view: no
    self-occlusion (a gentle, smooth-enough relief) and every drawn pixel centre well inside
    one triangle of the mesh."""
    gen = torch.Generator().manual_seed(5)
    color = torch.rand(1, 3, 6, 6, generator=gen, dtype=F64)
    displacement = 0.3 + 0.2 * torch.rand(1, 1, 6, 6, generator=gen, dtype=F64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F64), (1.0, 1.0), height_scale=0.1)
    K = torch.tensor([[14.0, 0, 5.5], [0, 14.0, 5.5], [0, 0, 1]], dtype=F64)
    cam = ro.Camera.look_at([0.15, -0.2, -1.3], [0.02, 0.01, 0], [0.0, -1, 0], K, (12, 12))
    values = {"color": color, "displacement": displacement, "origin": frame.origin,
              "u_axis": frame.u_axis, "v_axis": frame.v_axis, "height": frame.height,
              "R": cam.R, "t": cam.t, "K": cam.K[:, :2]}
    return {k: v.to(device) for k, v in values.items()}


def _render(values: dict, method: str, **options) -> ro.RenderResult:
    K_last_row = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=F64, device=values["K"].device)
    tex = ro.ReliefTexture(values["color"], values["displacement"])
    frame = ro.ReliefFrame(values["origin"], values["u_axis"], values["v_axis"],
                           values["height"])
    cam = ro.Camera(torch.cat([values["K"], K_last_row], 1), values["R"], values["t"], (12, 12))
    return ro.render(tex, frame, cam, method=method, **options)


def _masked_outputs(values: dict, name: str, method: str):
    """The function of input ``name`` alone that gradcheck differentiates: colour, depth and
    coords on the pixels a no-grad render draws (0 elsewhere)."""
    with torch.no_grad():
        drawn = _render(values, method).mask

    def outputs(x):
        out = _render({**values, name: x}, method)
        # the mask is fixed: a pixel the perturbed render does not draw would read +inf / NaN
        assert torch.equal(out.mask, drawn), "gradcheck's step moved a silhouette"
        zero = torch.zeros((), dtype=F64, device=x.device)
        return (torch.where(drawn, out.color, zero), torch.where(drawn, out.depth, zero),
                torch.where(drawn, out.coords, zero))

    return outputs, drawn


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", INPUTS)
@pytest.mark.parametrize("method", ["mesh", "raymarch"])
def test_gradcheck_of_each_input(method, name, device):
    values = _scene(device)
    outputs, drawn = _masked_outputs(values, name, method)
    assert 0 < int(drawn.sum()) < drawn.numel()  # the quad's silhouette is in the view
    x = values[name].clone().requires_grad_(True)
    # The full Jacobian costs one backward pass per output (864 here): the mesh's, whose
    # passes are cheap, is compared whole; the ray-march's (a longer graph) through
    # gradcheck's fast mode, the Jacobian's product with random vectors on both sides,
    # which any wrong entry disturbs as well.
    if method == "raymarch":  # a bisection's value: see the module docstring
        assert torch.autograd.gradcheck(outputs, (x,), eps=1e-4, atol=1e-4, rtol=1e-3,
                                        fast_mode=True)
    else:
        assert torch.autograd.gradcheck(outputs, (x,), eps=1e-6, atol=1e-5, rtol=1e-4,
                                        fast_mode=name == "displacement")


@pytest.mark.parametrize("name", INPUTS)
@pytest.mark.parametrize("method", ["two_pass", "splat"])
def test_gradcheck_of_the_offset_map_methods(method, name):
    values = _scene("cpu")
    outputs, _ = _masked_outputs(values, name, method)
    x = values[name].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(outputs, (x,), eps=1e-6, atol=1e-5, rtol=1e-4,
                                    fast_mode=True)


@pytest.mark.parametrize("name", ["displacement", "t"])
def test_the_ray_march_implicit_gradient_is_exact_at_float64_resolution(name):
    """With the bisection run to float64's resolution, the implicit step's gradient is the
    derivative of the hit to gradcheck's default tolerances."""
    values = _scene("cpu")
    K_last_row = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=F64)

    def surface(vals):
        tex = ro.ReliefTexture(vals["color"], vals["displacement"])
        frame = ro.ReliefFrame(vals["origin"], vals["u_axis"], vals["v_axis"], vals["height"])
        cam = ro.Camera(torch.cat([vals["K"], K_last_row], 1), vals["R"], vals["t"], (12, 12))
        return raymarch_surface(tex, frame, cam, refinements=52)

    with torch.no_grad():
        drawn = surface(values)["mask"]

    def outputs(x):
        found = surface({**values, name: x})
        assert torch.equal(found["mask"], drawn)
        zero = torch.zeros((), dtype=F64)
        return (torch.where(drawn, found["depth"], zero), torch.where(drawn, found["coords"], zero))

    x = values[name].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(outputs, (x,), eps=1e-6, atol=1e-6, rtol=1e-4)


# --- the engine a call that needs gradients runs ---------------------------------------------


def _refuse_compiled(monkeypatch):
    """Every compiled visibility entry point raises: a call that reaches one fails."""
    def refuse(*args, **kwargs):
        raise AssertionError("a call that needs gradients ran a compiled engine")

    for key in list(fragments.ENGINES):
        if key[1] == "compiled":
            monkeypatch.setitem(fragments.ENGINES, key, refuse)
    monkeypatch.setattr(fragments, "run_compiled", refuse)
    # the package exports the function `render`, which hides the module of that name
    monkeypatch.setattr(sys.modules["reliefops.render"], "run_compiled", refuse)
    monkeypatch.setattr(sys.modules["reliefops.ops.raster"], "_visibility_numba", refuse)


@pytest.mark.parametrize("name", INPUTS)
def test_the_selection_refuses_the_compiled_engines_when_a_gradient_is_needed(name):
    """On the CPU with numba installed, a call whose geometry asks for a gradient gets the torch
    engine for every method's visibility and the fused colour fetch, with the reason."""
    values = _scene("cpu")
    tex = ro.ReliefTexture(values["color"], values["displacement"])
    frame = ro.ReliefFrame(values["origin"], values["u_axis"], values["v_axis"],
                           values["height"])
    cam = ro.Camera(torch.cat([values["K"], torch.tensor([[[0.0, 0, 1]]], dtype=F64)], 1),
                    values["R"], values["t"], (12, 12))
    parts = {"displacement": tex.displacement, "origin": frame.origin, "u_axis": frame.u_axis,
             "v_axis": frame.v_axis, "height": frame.height, "R": cam.R, "t": cam.t, "K": cam.K}
    parts[name].requires_grad_(True)
    for method in fragments.RENDER_METHODS:
        call = fragments.make_call("render", tex, frame, cam, method, "auto", "front", "back")
        assert call.needs_grad
        choice = fragments.choose(call)
        assert choice.engine == "torch"
        if engines.select("visibility", device="cpu", method=method).compiled:
            assert "gradient" in choice.reason
    with torch.no_grad():  # no gradient asked for: the compiled engine may run again
        call = fragments.make_call("render", tex, frame, cam, "mesh", "auto", "front", "back")
        assert not call.needs_grad


@pytest.mark.parametrize("samples", [1, 4])
@pytest.mark.parametrize("method", fragments.RENDER_METHODS)
def test_a_call_that_needs_gradients_never_reaches_a_compiled_kernel(monkeypatch, method,
                                                                       samples):
    values = _scene("cpu")
    for name in ("displacement", "t"):
        _refuse_compiled(monkeypatch)
        x = values[name].clone().requires_grad_(True)
        out = _render({**values, name: x}, method, samples=samples)
        zero = torch.zeros((), dtype=F64)
        torch.where(out.mask, out.depth, zero).sum().backward()
        assert x.grad is not None and bool(x.grad.abs().sum() > 0)
        monkeypatch.undo()


@pytest.mark.skipif(not engines.select("visibility", device="cpu", method="mesh").compiled,
                    reason="numba is not installed")
def test_forcing_the_compiled_engine_on_a_call_that_needs_gradients_raises():
    values = _scene("cpu")
    t = values["t"].clone().requires_grad_(True)
    with engines.forced("compiled"), pytest.raises(ValueError, match="gradient"):
        _render({**values, "t": t}, "mesh")
