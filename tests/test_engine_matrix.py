"""Engine parity on the whole matrix of cases a compiled kernel meets.

The compiled CPU kernels (mesh, splat, the ray-march, the reflection) and their torch
references must agree on every combination of frame handedness x side x margin x batch x
dtype x shading, not on one scene: the mesh kernel's handedness bug lived in exactly the half
of this matrix that the earlier parity tests, all on one kind of frame, never ran.
"""

from __future__ import annotations

import itertools

import pytest
import torch

import reliefops as ro
from reliefops import engines
from reliefops.engines import mesh_cpu
from tests.relations import agreement, relation_world, swap_uv, to_dtype

pytestmark = pytest.mark.skipif(not mesh_cpu.AVAILABLE, reason="numba is not installed")

MATRIX = list(itertools.product(["left", "right"], ["front", "back"], ["auto", 0, 3],
                                [1, 3], [torch.float32, torch.float64]))


def _world(handedness, side, batch, dtype):
    world = relation_world(side=side, size=(14, 18))
    if handedness == "right":
        world = swap_uv(world)
    if batch == 1:
        cam = world.cam
        world.cam = ro.Camera(cam.K[:1], cam.R[:1], cam.t[:1], cam.size)
    return to_dtype(world, dtype)


def _assert_kernel_equals_reference(kernel, reference, batch, dtype):
    """The compiled kernel's render against the torch reference's, to the precision of the
    dtype: the same pixels up to ties, coords and depth to rounding."""
    figures = agreement(kernel, reference)
    assert figures["common"] > 100 * batch, figures
    precise = dtype == torch.float64
    assert figures["mask"] <= (1e-3 if precise else 3e-3), figures
    assert figures["coords_p99"] <= (1e-9 if precise else 1e-3), figures
    assert figures["depth"] <= (1e-6 if precise else 1e-3), figures


@pytest.mark.parametrize("method", ["mesh", "splat"])
@pytest.mark.parametrize(("handedness", "side", "margin", "batch", "dtype"), MATRIX,
                         ids=lambda x: str(x).replace("torch.", ""))
def test_compiled_equals_torch_reference(method, handedness, side, margin, batch, dtype):
    world = _world(handedness, side, batch, dtype)

    def render():
        return ro.render(world.tex, world.frame, world.cam, method=method, side=side,
                         margin=margin)

    with engines.forced("compiled"):
        kernel = render()
    with engines.forced("torch"):
        reference = render()
    assert kernel.color.dtype == dtype and reference.color.dtype == dtype
    _assert_kernel_equals_reference(kernel, reference, batch, dtype)


# The torch ray-march is slow: the margin of 3 texels (a mask, tested by the others) and the
# batch of 1 (the kernel loops views the same way) are left to the mesh and splat rows.
# The masked rows run in float64, where the agreement is exact.
RAYMARCH_MATRIX = [(*case, False) for case in MATRIX if case[2] != 3 and case[3] == 3] + [
    (*case, True) for case in MATRIX if case[2] != 3 and case[3] == 3
    and case[4] == torch.float64]


@pytest.mark.parametrize(("handedness", "side", "margin", "batch", "dtype", "masked"),
                         RAYMARCH_MATRIX, ids=lambda x: str(x).replace("torch.", ""))
def test_compiled_raymarch_equals_torch_reference(handedness, side, margin, batch, dtype,
                                                  masked):
    """The compiled ray-march finds the reference's crossings: in float64 the same pixels,
    each at the exact root of its cell's quadratic, which the reference's 24 bisections of a
    sample interval approach to within 2^-24 of it (here ~1e-8 texel); in float32 to
    float32 rounding (the reference rounds each step, the kernel does not)."""
    world = _world(handedness, side, batch, dtype)
    tex = world.tex
    if masked:  # a hole and a notch: rays pass under empty texels to their next crossing
        valid = torch.ones_like(tex.displacement, dtype=torch.bool)
        valid[..., 4:9, 5:11] = False
        valid[..., :, :2] = False
        tex = ro.ReliefTexture(tex.color, tex.displacement, mask=valid)

    def render():
        return ro.render(tex, world.frame, world.cam, method="raymarch", side=side,
                         margin=margin)

    with engines.forced("compiled"):
        kernel = render()
    with engines.forced("torch"):
        reference = render()
    if dtype == torch.float64:
        assert torch.equal(kernel.mask, reference.mask)
        assert int(kernel.mask.sum()) > 100 * batch
        seen = kernel.mask.expand_as(kernel.coords)
        assert float((kernel.coords - reference.coords)[seen].abs().max()) <= 1e-6
        assert torch.allclose(kernel.depth[kernel.mask], reference.depth[kernel.mask],
                              rtol=1e-8, atol=0)
    else:
        _assert_kernel_equals_reference(kernel, reference, batch, dtype)


@pytest.mark.parametrize(("handedness", "side"), [("left", "front"), ("right", "front"),
                                                  ("left", "back"), ("right", "back")])
@pytest.mark.parametrize("method", ["mesh", "splat"])
def test_compiled_reflection_equals_torch_shading(method, handedness, side):
    """``shading="reflect"`` runs a compiled kernel on the CPU (no gradient, a cube map):
    the torch shading path must give the same picture on both handednesses and sides."""
    world = _world(handedness, side, 3, torch.float64)
    faces = torch.rand(1, 6, 3, 8, 8, generator=torch.Generator().manual_seed(2),
                       dtype=torch.float64)
    env = ro.CubeMap(faces)
    fused = ro.render(world.tex, world.frame, world.cam, method=method, side=side,
                      shading="reflect", env=env)
    # a gradient request sends the call down the torch path
    color = world.tex.color.clone().requires_grad_(True)
    tex = ro.ReliefTexture(color, world.tex.displacement)
    shaded = ro.render(tex, world.frame, world.cam, method=method, side=side,
                       shading="reflect", env=env)
    both = fused.mask & shaded.mask
    assert torch.equal(fused.mask, shaded.mask)
    torch.testing.assert_close(fused.color.detach()[both.expand_as(fused.color)],
                               shaded.color.detach()[both.expand_as(shaded.color)],
                               rtol=0, atol=1e-9)
    torch.testing.assert_close(fused.normal[both.expand_as(fused.normal)],
                               shaded.normal.detach()[both.expand_as(shaded.normal)],
                               rtol=0, atol=1e-9)


def _with_offsets(tex: ro.ReliefTexture, seed: int = 5) -> ro.ReliefTexture:
    """``tex`` with a mask (a hole and a ragged border strip) and lateral vertex offsets:
    random within half a texel everywhere, and rim vertices on the border rows and columns
    moved inward (the ring's rule), with some texels at exactly zero."""
    gen = torch.Generator().manual_seed(seed)
    h, w = tex.size
    offset = (torch.rand(1, 2, h, w, generator=gen, dtype=torch.float64) - 0.5) * 0.9
    offset[:, :, 3:6, 4:9] = 0.0
    offset[:, 1, 0, ::2] = 0.7  # top row: moved inward (the ring follows)
    offset[:, 1, -1, 1::3] = -0.6
    offset[:, 0, ::3, 0] = 0.4
    offset[:, 0, 1::2, -1] = -0.8
    mask = torch.ones(1, 1, h, w, dtype=torch.bool)
    mask[:, :, h // 2 - 2:h // 2 + 1, w // 2:w // 2 + 3] = False
    mask[:, :, -2:, :: 4] = False
    return ro.ReliefTexture(tex.color, tex.displacement, tex.normal, mask,
                            offset.to(tex.dtype))


@pytest.mark.parametrize(("handedness", "side", "margin", "batch", "dtype"), MATRIX,
                         ids=lambda x: str(x).replace("torch.", ""))
def test_compiled_equals_torch_reference_with_vertex_offsets(handedness, side, margin, batch,
                                                             dtype):
    """Lateral vertex offsets (object rims between texel centres) move the same vertices in
    the fused mesh kernel and the torch mesh, ring rule included."""
    world = _world(handedness, side, batch, dtype)
    tex = _with_offsets(world.tex)

    def render(t):
        return ro.render(t, world.frame, world.cam, method="mesh", side=side, margin=margin)

    with engines.forced("compiled"):
        kernel = render(tex)
    with engines.forced("torch"):
        reference = render(tex)
        plain = render(ro.ReliefTexture(tex.color, tex.displacement, tex.normal, tex.mask))
    _assert_kernel_equals_reference(kernel, reference, batch, dtype)
    # the offsets do move the surface
    assert agreement(reference, plain)["mask"] > 1e-3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_zero_vertex_offsets_draw_the_plain_mesh_bit_for_bit(dtype):
    """All-zero offsets and none draw the same picture, bit for bit, in the fused kernel
    (whose default path is the one without offsets) and in the torch mesh."""
    world = _world("left", "front", 3, dtype)
    tex = world.tex
    zero = ro.ReliefTexture(tex.color, tex.displacement, tex.normal, tex.mask,
                            torch.zeros(1, 2, *tex.size, dtype=dtype))
    for engine in engines.ENGINES:
        with engines.forced(engine):
            a = ro.render(tex, world.frame, world.cam)
            b = ro.render(zero, world.frame, world.cam)
        for name in ("color", "depth", "mask", "coords"):
            assert torch.equal(getattr(a, name).nan_to_num(7.0), getattr(b, name).nan_to_num(7.0))
