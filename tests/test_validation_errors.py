"""Bad input: every error path of the core names the op, the argument, what was expected
and what it got ("... but got X"), and subclasses ValueError / TypeError.  Plus the
documented non-errors: viewers behind the plane get an empty result, viewers inside the
relief volume are rendered by "mesh" and refused by the texture-space methods."""

from __future__ import annotations

import contextlib
import importlib.util
import math
import re

import numpy as np
import pytest
import torch

import reliefops as ro
from reliefops.ops import fetch as F
from reliefops.ops import prewarp as P
from tests.checker import float32_default_dtype  # noqa: F401 (autouse fixture)

F32 = torch.float32


def color(*shape):
    return torch.rand(*shape, dtype=F32)


def disp(*shape):
    return 0.5 * torch.rand(*shape, dtype=F32)


def texture():
    return ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 8))


def frame():
    return ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F32), (1.0, 1.0), 0.2)


def K():
    return torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]], dtype=F32)


def camera(eye=(0.1, -0.2, -2.0), batch=None):
    eye = torch.tensor(eye, dtype=F32)
    if batch:
        eye = eye.expand(batch, 3)
    return ro.Camera.look_at(eye, torch.zeros(3, dtype=F32), torch.tensor([0.0, -1, 0]), K(),
                             (16, 16))


def vec(*x):
    return torch.tensor(x, dtype=F32)


@contextlib.contextmanager
def raises(kind, *fragments):
    """pytest.raises for a reliefops error whose message has every fragment (regexes), in
    order, and the house style's ", but got <actual>" clause."""
    with pytest.raises(kind, match=".*".join(fragments)) as info:
        yield info
    assert ", but got " in str(info.value), str(info.value)


# ----------------------------------------------------------------------------------------
# ReliefTexture

@pytest.mark.parametrize("build, kind, fragments", [
    (lambda: ro.ReliefTexture(color(3, 8, 8), disp(1, 1, 8, 8)), ValueError,
     ("ReliefTexture", "`color`", r"\(B, C, H, W\)", r"x\[None\]", r"\(3, 8, 8\)")),
    (lambda: ro.ReliefTexture(color(1, 1, 3, 8, 8), disp(1, 1, 8, 8)), ValueError,
     ("ReliefTexture", "`color`", "4-D", r"\(1, 1, 3, 8, 8\)")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 2, 8, 8)), ValueError,
     ("`displacement`", r"\(B, 1, H, W\)", r"\(1, 2, 8, 8\)")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 9)), ValueError,
     ("`displacement`", r"spatial size \(8, 8\)", r"\(1, 1, 8, 9\)")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 8), normal=color(1, 2, 8, 8)),
     ValueError, ("`normal`", r"\(B, 3, H, W\)")),
    (lambda: ro.ReliefTexture(color(2, 3, 8, 8), disp(3, 1, 8, 8)), ValueError,
     ("ReliefTexture", "batch sizes", "equal or 1", "color=2, displacement=3")),
    (lambda: ro.ReliefTexture((color(1, 3, 8, 8) * 255).to(torch.uint8), disp(1, 1, 8, 8)),
     TypeError, ("`color`", "float32 or float64", r"x.float\(\) / 255", "uint8")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8).half(), disp(1, 1, 8, 8).half()), TypeError,
     ("`color`", "float32 or float64", "float16")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8).numpy(), disp(1, 1, 8, 8)), TypeError,
     ("`color`", "torch.Tensor", "torch.from_numpy", r"ndarray of shape \(1, 3, 8, 8\)")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 8).double()), TypeError,
     ("`displacement`", "same dtype as `color`", "float64")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 8),
                              mask=torch.ones(1, 1, 8, 8)), TypeError,
     ("`mask`", "bool", "mask > 0.5", "float32")),
    (lambda: ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 8),
                              mask=torch.ones(1, 1, 4, 4, dtype=torch.bool)), ValueError,
     ("`mask`", "spatial size")),
], ids=["color_rank3", "color_rank5", "disp_channels", "disp_size", "normal_channels",
        "batch_mismatch", "integer_color", "half_color", "numpy_color", "mixed_dtypes",
        "float_mask", "mask_size"])
def test_texture_shape_and_type_errors(build, kind, fragments):
    with raises(kind, *fragments):
        build()


@pytest.mark.parametrize("bad, fragments", [
    (float("nan"), ("`displacement`", "finite", "nan_to_num", "non-finite")),
    (float("inf"), ("`displacement`", "finite", "non-finite")),
    (1.5, ("`displacement`", r"in \[0, 1\]", r"d / d.max\(\)", r"values in \[.*1.5\]")),
    (-0.25, ("`displacement`", r"in \[0, 1\]", r"values in \[-0.25")),
], ids=["nan", "inf", "above_one", "negative"])
def test_texture_displacement_must_be_finite_and_in_range(bad, fragments):
    d = disp(1, 1, 8, 8)
    d[0, 0, 3, 3] = bad
    with raises(ValueError, *fragments):
        ro.ReliefTexture(color(1, 3, 8, 8), d)


def test_texture_normal_must_be_finite():
    n = color(1, 3, 8, 8)
    n[0, 1, 2, 2] = float("nan")
    with raises(ValueError, "`normal`", "finite", "1 non-finite"):
        ro.ReliefTexture(color(1, 3, 8, 8), disp(1, 1, 8, 8), normal=n)


# ----------------------------------------------------------------------------------------
# ReliefFrame

@pytest.mark.parametrize("args, kind, fragments", [
    ((vec(0, 0, 0), vec(0, 0, 0), vec(0, 1, 0), vec(0, 0, -1)), ValueError,
     ("ReliefFrame", "`u_axis`", "non-zero")),
    ((vec(0, 0, 0), vec(1, 0, 0), vec(0, 0, 0), vec(0, 0, -1)), ValueError,
     ("`v_axis`", "non-zero")),
    ((vec(0, 0, 0), vec(1, 0, 0), vec(0, 1, 0), vec(0, 0, 0)), ValueError,
     ("`height`", "non-zero")),
    ((vec(0, 0, 0), vec(1, 0, 0), vec(-2, 0, 0), vec(0, 0, -1)), ValueError,
     ("`u_axis, v_axis`", "non-parallel", r"sin\(angle\)")),
    ((vec(0, 0, 0), vec(1, 0, 0), vec(0, 1, 0), vec(1, 1, 0)), ValueError,
     ("`height`", "out of the base plane", r"cos\(angle to the normal\)")),
    ((torch.zeros(2, dtype=F32), vec(1, 0, 0), vec(0, 1, 0), vec(0, 0, -1)), ValueError,
     ("`origin`", r"\(B, 3\) or \(3,\)", r"shape \(2,\)")),
    ((vec(float("nan"), 0, 0), vec(1, 0, 0), vec(0, 1, 0), vec(0, 0, -1)), ValueError,
     ("`origin`", "finite")),
    ((torch.zeros(3, dtype=torch.int64), vec(1, 0, 0), vec(0, 1, 0), vec(0, 0, -1)), TypeError,
     ("`origin`", "float32 or float64", "int64")),
    ((torch.zeros(2, 3, dtype=F32), torch.tensor([[1.0, 0, 0]] * 3), vec(0, 1, 0),
      vec(0, 0, -1)), ValueError, ("batch sizes", "origin=2, u_axis=3")),
], ids=["zero_u", "zero_v", "zero_height", "parallel_axes", "height_in_plane", "bad_shape",
        "non_finite", "integer", "batch_mismatch"])
def test_degenerate_frames(args, kind, fragments):
    with raises(kind, *fragments):
        ro.ReliefFrame(*args)


# ----------------------------------------------------------------------------------------
# Camera

EYE = torch.eye(3, dtype=F32)
ZERO = torch.zeros(3, dtype=F32)


@pytest.mark.parametrize("args, fragments", [
    ((torch.tensor([[20.0, 0, 7.5], [0, 0.0, 7.5], [0, 0, 1]]), EYE, ZERO, (16, 16)),
     ("Camera", "`K`", "invertible", r"det\(K\) = 0")),
    ((torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 2.0]]), EYE, ZERO, (16, 16)),
     ("`K`", r"last row \[0, 0, 1\]", r"divide K by K\[2, 2\]", r"last row \[0.0, 0.0, 2.0\]")),
    ((torch.eye(4), EYE, ZERO, (16, 16)), ("`K`", r"\(B, 3, 3\) or \(3, 3\)", r"shape \(4, 4\)")),
    ((K(), 2 * EYE, ZERO, (16, 16)), ("`R`", "rotation matrix", r"R R\^T - I\| = 3")),
    ((K(), torch.diag(vec(1, 1, -1)), ZERO, (16, 16)), ("`R`", "det \\+1", r"det\(R\) = -1")),
    ((K(), EYE, torch.zeros(4), (16, 16)), ("`t`", r"\(B, 3\)", r"shape \(4,\)")),
    ((K(), EYE, ZERO, (0, 16)), ("`size`", "positive integers", r"\(0, 16\)")),
    ((K(), EYE, ZERO, (16, 16, 3)), ("`size`", r"\(height, width\)", r"\(16, 16, 3\)")),
    ((K(), EYE, ZERO, (16.5, 16)), ("`size`", r"\(16.5, 16\)")),
    ((K(), EYE, ZERO, 16), ("`size`", "16")),
    ((K(), EYE.expand(2, 3, 3), torch.zeros(3, 3), (16, 16)),
     ("Camera", "batch sizes", "K=1, R=2, t=3")),
], ids=["singular_K", "K_last_row", "K_shape", "R_scaled", "R_reflection", "t_shape",
        "size_zero", "size_three", "size_float", "size_scalar", "batch_mismatch"])
def test_bad_cameras(args, fragments):
    with raises(ValueError, *fragments):
        ro.Camera(*args)


def test_look_at_errors():
    with raises(ValueError, "Camera.look_at", "`target`", "different from `eye`"):
        ro.Camera.look_at(vec(0, 0, 0), vec(0, 0, 0), vec(0, -1, 0), K(), (16, 16))
    with raises(ValueError, "Camera.look_at", "`up`", "not parallel"):
        ro.Camera.look_at(vec(0, 0, -1), vec(0, 0, 0), vec(0, 0, 1), K(), (16, 16))


# ----------------------------------------------------------------------------------------
# render / visible_surface

@pytest.mark.parametrize("kwargs, fragments", [
    ({"method": "raytrace"}, ("render", "`method`", "'mesh', 'two_pass', 'splat'", "'raytrace'")),
    ({"shading": "toon"}, ("`shading`", "'color', 'lambert', 'phong', 'reflect'", "'toon'")),
    ({"backend": "cuda"}, ("`backend`", "'torch', 'opencv'", "'cuda'")),
    ({"eye": "center"}, ("`eye`", "'per_pixel', 'constant'", "'center'")),
    ({"side": "top"}, ("`side`", "'front', 'back'", "'top'")),
    ({"margin": -1}, ("`margin`", '"auto" or a non-negative int', "-1")),
    ({"margin": 1.5}, ("`margin`", "non-negative int", "1.5")),
    ({"margin": True}, ("`margin`", "non-negative int", "True")),
    ({"margin": "AUTO"}, ("`margin`", "'AUTO'")),
    ({"ambient": 0.2}, ("`shading_options`", 'empty for shading="color"', "ambient")),
], ids=["method", "shading", "backend", "eye", "side", "margin_negative", "margin_float",
        "margin_bool", "margin_string", "options_for_color"])
def test_render_unknown_options(kwargs, fragments):
    with raises(ValueError, *fragments):
        ro.render(texture(), frame(), camera(), **kwargs)


@pytest.mark.parametrize("method", ["two_pass", "splat"])
def test_render_bad_margin_for_texture_space_methods(method):
    with raises(ValueError, "`margin`", "non-negative int", "-2"):
        ro.render(texture(), frame(), camera(), method=method, margin=-2)


def test_render_wrong_argument_types():
    with raises(TypeError, "render", "`tex`", "ReliefTexture", r"ro.ReliefTexture\(", "Tensor"):
        ro.render(color(1, 3, 8, 8), frame(), camera())
    with raises(TypeError, "render", "`frame`", "ReliefFrame", "NoneType"):
        ro.render(texture(), None, camera())
    with raises(TypeError, "render", "`cam`", "Camera", "look_at", "Tensor"):
        ro.render(texture(), frame(), K())


def test_render_mismatched_batch_sizes():
    tex = ro.ReliefTexture(color(2, 3, 8, 8), disp(2, 1, 8, 8))
    with raises(ValueError, "render", "batch sizes", "equal or 1", "tex=2, frame=1, cam=3"):
        ro.render(tex, frame(), camera(batch=3))


# ----------------------------------------------------------------------------------------
# The ops

def test_op_errors():
    tex, fr, cam = texture(), frame(), camera()
    with raises(ValueError, "offset_map", "`method`", "'x'"):
        P.offset_map(tex, fr, cam.center, method="x")
    with raises(ValueError, "offset_map", "`margin`", "-2"):
        P.offset_map(tex, fr, cam.center, margin=-2)
    with raises(ValueError, "offset_map", "`camera_center`", r"\(B, 3\)", r"shape \(2,\)"):
        P.offset_map(tex, fr, torch.zeros(2))
    with raises(ValueError, "offset_map", "batch sizes", "camera_center=3"):
        P.offset_map(ro.ReliefTexture(color(2, 3, 8, 8), disp(2, 1, 8, 8)), fr,
                     torch.zeros(3, 3))
    with raises(ValueError, "prewarp_constants", "`camera_center`", r"shape \(4,\)"):
        P.prewarp_constants(fr, torch.zeros(4), (8, 8))
    with raises(ValueError, "prewarp_constants", "`tex_size`", r"\(0, 8\)"):
        P.prewarp_constants(fr, cam.center, (0, 8))
    with raises(ValueError, "frame_coordinates", "`tex_size`"):
        P.frame_coordinates(fr, cam.center, (8,))
    with raises(ValueError, "prewarp_coordinates", "`displacement`", r"x\[None\]"):
        P.prewarp_coordinates(disp(1, 8, 8), torch.zeros(1, 3))
    with raises(ValueError, "prewarp_coordinates", "`constants`", r"\(B, 3\)", r"\(1, 2\)"):
        P.prewarp_coordinates(disp(1, 1, 8, 8), torch.zeros(1, 2))
    with raises(ValueError, "prewarp_coordinates", "batch sizes", "constants=3"):
        P.prewarp_coordinates(disp(2, 1, 8, 8), torch.zeros(3, 3))


def test_fetch_errors():
    image = color(1, 3, 4, 4)
    with raises(ValueError, "sample_texels", "`backend`", "'cv2'"):
        F.sample_texels(image, color(1, 2, 3, 3), "cv2")
    with raises(ValueError, "sample_texels", "`coords`", r"\(B, 2, H, W\)", r"\(1, 3, 3, 3\)"):
        F.sample_texels(image, color(1, 3, 3, 3))
    with raises(ValueError, "sample_texels", "batch sizes", "image=2, coords=3"):
        F.sample_texels(color(2, 3, 4, 4), color(3, 2, 3, 3))
    with raises(TypeError, "sample_texels", "`image`", "float32 or float64", "int32"):
        F.sample_texels(torch.ones(1, 3, 4, 4, dtype=torch.int32), color(1, 2, 3, 3))
    with raises(TypeError, "sample_texels", "`image`", "torch.Tensor", "ndarray of shape"):
        F.sample_texels(np.zeros((4, 4, 3), np.float32), color(1, 2, 3, 3))
    om = P.offset_map(texture(), frame(), camera().center)
    with raises(TypeError, "fetch_offset", "`offset_map`", "OffsetMap", "str"):
        F.fetch_offset(image, "offsets")
    with raises(ValueError, "sample_offset_map", "`positions`", r"\(B, 2, H, W\)"):
        F.sample_offset_map(om, color(1, 3, 2, 2))
    with raises(TypeError, "sample_offset_map", "`offset_map`", "OffsetMap"):
        F.sample_offset_map(om.offsets, color(1, 2, 2, 2))


def test_errors_are_the_package_error_types():
    with pytest.raises(ro.ReliefValueError):
        ro.render(texture(), frame(), camera(), method="nope")
    with pytest.raises(ro.ReliefTypeError):
        ro.render(None, frame(), camera())


# ----------------------------------------------------------------------------------------
# Documented non-errors and refusals.

METHODS = ["mesh", "two_pass", "splat", "raymarch"]


def _needs(method):
    module = f"reliefops.ops._{method}"
    if method in ("two_pass", "splat") and importlib.util.find_spec(module) is None:
        pytest.skip(f"reliefops/ops/_{method}.py not written yet")


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("where", ["behind", "in_plane"])
def test_viewer_behind_or_in_the_base_plane_is_an_empty_result(method, where):
    _needs(method)
    # from_quad: the plane is z = 0 and the relief rises toward -z: z > 0 is behind.
    eye = (0.1, -0.2, 2.0) if where == "behind" else (-2.0, 0.3, 0.0)
    target = torch.zeros(3, dtype=F32) if where == "behind" else vec(0.4, 0.3, 0.0)
    up = vec(0, -1, 0) if where == "behind" else vec(0, 0, -1)
    cam = ro.Camera.look_at(vec(*eye), target, up, K(), (16, 16))
    out = ro.render(texture(), frame(), cam, method=method)
    assert not bool(out.mask.any())
    assert not bool(torch.isnan(out.color).any()) and bool((out.color == 0).all())
    assert bool(torch.isposinf(out.depth).all())
    assert bool(torch.isnan(out.coords).all())


def inside_scene():
    tex = ro.ReliefTexture(color(1, 3, 8, 8), torch.full((1, 1, 8, 8), 0.9, dtype=F32))
    # h = 0.5 of the height (0.2 world units toward -z): below the 0.9 plateau.
    cam = ro.Camera.look_at(vec(0.0, 0.0, -0.1), vec(0.3, 0.3, 0.0), vec(0, 0, -1), K(),
                            (16, 16))
    return tex, cam


@pytest.mark.parametrize("method", ["mesh", "raymarch"])
def test_viewer_inside_the_relief_volume_mesh_renders(method):
    tex, cam = inside_scene()
    out = ro.render(tex, frame(), cam, method=method)
    assert not bool(torch.isnan(out.color).any())
    assert bool(torch.isfinite(out.depth[out.mask]).all())
    assert bool(torch.isposinf(out.depth[~out.mask]).all())


@pytest.mark.parametrize("method", ["two_pass", "splat"])
def test_viewer_inside_the_relief_volume_texture_space_methods_raise(method):
    _needs(method)
    tex, cam = inside_scene()
    with raises(ValueError, "render", "`cam`", "above the relief", f"method='{method}'",
                "method='mesh'", "batch item 0", "h = 0.5"):
        ro.render(tex, frame(), cam, method=method)


# ----------------------------------------------------------------------------------------
# issue 14: values that passed unchecked, and raw errors from inside

@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_texture_colour_must_be_finite(bad):
    c = color(1, 3, 8, 8)
    c[0, 1, 2, 3] = bad
    with raises(ValueError, "ReliefTexture", "`color`", "finite", "nan_to_num",
                "1 non-finite value"):
        ro.ReliefTexture(c, disp(1, 1, 8, 8))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_cubemap_faces_must_be_finite(bad):
    faces = color(1, 6, 3, 4, 4)
    faces[0, 4, 0, 1, 1] = bad
    with raises(ValueError, "CubeMap", "`faces`", "finite", "1 non-finite value"):
        ro.CubeMap(faces)


@pytest.mark.parametrize("shape", [(1, 3, 0, 0), (1, 3, 4, 0), (1, 3, 0, 4), (1, 0, 4, 4)])
def test_empty_texture_is_refused_at_construction(shape):
    with raises(ValueError, "ReliefTexture", "`color`", "non-empty", "1 x 1 texels",
                f"shape {tuple(shape)}".replace("(", r"\(").replace(")", r"\)")):
        ro.ReliefTexture(torch.rand(*shape), torch.rand(shape[0], 1, *shape[2:]))


def test_an_empty_batch_of_textures_is_still_allowed():
    assert ro.ReliefTexture(color(0, 3, 4, 4), disp(0, 1, 4, 4)).batch == 0


@pytest.mark.parametrize("call, kind, fragments", [
    (lambda: ro.ReliefFrame.from_quad([0.0, 0.0], (1, 1)), ValueError,
     ("from_quad", "`center`", r"\(B, 3\) or \(3,\)", r"shape \(2,\)")),
    (lambda: ro.ReliefFrame.from_quad("abc", (1, 1)), TypeError,
     ("from_quad", "`center`", "torch.Tensor", "str 'abc'")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0,)), TypeError,
     ("from_quad", "`size`", r"\(width, height\) pair", r"tuple \(1.0,\)")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], 5), TypeError,
     ("from_quad", "`size`", r"\(width, height\) pair", "int 5")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, "wide")), TypeError,
     ("from_quad", "`size`", "a real number", "str 'wide'")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], (float("inf"), 1.0)), ValueError,
     ("from_quad", "`size`", "finite non-zero", "inf")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0), height_scale="x"), TypeError,
     ("from_quad", "`height_scale`", "a real number", "str 'x'")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0), height_scale=0.0), ValueError,
     ("from_quad", "`height_scale`", "finite non-zero", "0.0")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0), rotation=torch.eye(2)),
     ValueError, ("from_quad", "`rotation`", r"\(B, 3, 3\) or \(3, 3\)", r"shape \(2, 2\)")),
], ids=["center_2d", "center_str", "size_short", "size_int", "size_str", "size_inf",
        "scale_str", "scale_zero", "rotation_2x2"])
def test_from_quad_bad_arguments(call, kind, fragments):
    with raises(kind, *fragments):
        call()


def test_from_quad_good_arguments_unchanged():
    frame = ro.ReliefFrame.from_quad([0.0, 0, 0], (2.0, 1.0), 0.5, rotation=torch.eye(3))
    torch.testing.assert_close(frame.origin, torch.tensor([[-1.0, -0.5, 0.0]]))
    torch.testing.assert_close(frame.height, torch.tensor([[0.0, 0.0, -0.5]]))


@pytest.mark.parametrize("shading", ["lambert", "phong"])
def test_render_unknown_shading_option_is_named(shading):
    light = ro.DirectionalLight(vec(0.0, 0, -1), vec(1.0, 1, 1))
    with raises(ValueError, "render", "`shading_options`", "reflectivity", "shininess",
                "shadow_bias", "'foo'"):
        ro.render(texture(), frame(), camera(), shading=shading, lights=light, foo=1)


def test_render_object_unknown_shading_option_is_named():
    obj = ro.ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), [texture()] * 6)
    light = ro.DirectionalLight(vec(0.0, 0, -1), vec(1.0, 1, 1))
    with raises(ValueError, "render_object", "`shading_options`", "ambient", "'foo'"):
        ro.render_object(obj, camera(), shading="lambert", lights=light, foo=1)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal without CUDA")
@pytest.mark.parametrize("move", [
    lambda: texture().to("cuda"),
    lambda: texture().to(device="cuda:0"),
    lambda: frame().to("cuda"),
    lambda: camera().to(torch.device("cuda")),
    lambda: ro.CubeMap(color(1, 6, 3, 2, 2)).to("cuda"),
], ids=["texture", "texture_kwarg", "frame", "camera", "cubemap"])
def test_moving_to_cuda_without_cuda_is_a_clear_error(move):
    with raises(ValueError, r"\.to", "`device`", "an available device", "no CUDA", "'cuda"):
        move()


def test_meta_tensors_are_refused():
    with raises(ValueError, "ReliefTexture", "`color`", "a tensor with data", "'meta'"):
        ro.ReliefTexture(color(1, 3, 4, 4).to("meta"), disp(1, 1, 4, 4).to("meta"))
    with raises(ValueError, "ReliefTexture.to", "`device`", "holds data", "'meta'"):
        texture().to("meta")


def test_moving_to_an_integer_dtype_is_refused():
    with raises(TypeError, "ReliefTexture.to", "`dtype`", "float32 or torch.float64",
                "torch.int32"):
        texture().to(torch.int32)


# ----------------------------------------------------------------------------------------
# found by the fuzz suite (tests/fuzz/test_fuzz_ops.py): each raised a raw error from inside

def _light():
    return ro.DirectionalLight(vec(0.0, 0, -1), vec(1.0, 1, 1))


def _env():
    return ro.CubeMap(color(1, 6, 3, 4, 4))


@pytest.mark.parametrize("call, kind, fragments", [
    # a tensor or an array where a choice belongs: one line, not an elementwise comparison
    (lambda: ro.render(texture(), frame(), camera(), backend=torch.zeros(2, 3)), ValueError,
     ("render", "`backend`", "'torch', 'opencv'", r"a torch.float32 tensor of shape \(2, 3\)")),
    (lambda: ro.render(texture(), frame(), camera(), method=np.zeros(3)), ValueError,
     ("render", "`method`", "'mesh'", r"ndarray of shape \(3,\)")),
    (lambda: ro.render(texture(), frame(), camera(), margin=np.zeros(2)), ValueError,
     ("render", "`margin`", "non-negative int", "array")),
    (lambda: P.offset_map(texture(), frame(), vec(0.0, 0, -2), method="two_pass",
                          margin=torch.zeros(3, 3)), ValueError,
     ("offset_map", "`margin`", "non-negative int", "tensor")),
    # the type of the frame / texture argument
    (lambda: P.prewarp_constants(None, vec(0.0, 0, -2), (8, 8)), TypeError,
     ("prewarp_constants", "`frame`", "ReliefFrame", "NoneType None")),
    (lambda: P.frame_coordinates((1, 2), vec(0.0, 0, -2), (8, 8)), TypeError,
     ("frame_coordinates", "`frame`", "ReliefFrame", r"tuple \(1, 2\)")),
    (lambda: P.offset_map("tex", frame(), vec(0.0, 0, -2)), TypeError,
     ("offset_map", "`tex`", "ReliefTexture", "str 'tex'")),
    # values that went to float() / torch.as_tensor / np.asarray unchecked
    (lambda: ro.PointLight(vec(0.0, 0, -1), vec(1.0, 1, 1), attenuation=torch.ones(2)),
     TypeError, ("PointLight", "`attenuation`", "a real number", "tensor")),
    (lambda: ro.PointLight(vec(0.0, 0, -1), vec(1.0, 1, 1), attenuation=None), TypeError,
     ("PointLight", "`attenuation`", "a real number", "NoneType None")),
    (lambda: ro.ReliefFrame(["a", "b", "c"], vec(1.0, 0, 0), vec(0.0, 1, 0), vec(0.0, 0, 1)),
     TypeError, ("ReliefFrame", "`origin`", "torch.Tensor", "list")),
    (lambda: ro.Camera.look_at([None, 0, 0], vec(0.0, 0, 0), vec(0.0, -1, 0), K(), (8, 8)),
     TypeError, ("look_at", "`eye`", "torch.Tensor", "list")),
    (lambda: ro.Camera.from_opencv(K(), "abc", np.zeros(3), (8, 8)), TypeError,
     ("from_opencv", "`rvec`", "a vector of 3 floats", "str 'abc'")),
    (lambda: ro.Camera.from_opencv(K(), np.zeros(1), np.zeros(3), (8, 8)), ValueError,
     ("from_opencv", "`rvec`", r"\(3,\), \(3, 1\) or \(B, 3\)", r"shape \(1,\)")),
    (lambda: ro.Camera.from_opencv(("a",), np.zeros(3), np.zeros(3), (8, 8)), TypeError,
     ("from_opencv", "`K`", "torch.Tensor", "tuple")),
    (lambda: ro.Camera(K(), torch.eye(3), vec(0.0, 0, 2), (float("inf"), 10)), ValueError,
     ("Camera", "`size`", "positive integers", r"\(inf, 10\)")),
    (lambda: ro.ReliefFrame.from_quad([0.0, 0, 0], torch.tensor(1.0)), TypeError,
     ("from_quad", "`size`", r"\(width, height\) pair", "tensor")),
    (lambda: ro.visible_surface(texture(), frame(), camera(), with_rays=torch.ones(2)),
     TypeError, ("visible_surface", "`with_rays`", "True or False", "tensor")),
    (lambda: ro.camera_depth_from_window(torch.zeros(2), 1.0, 2.0, far_is_empty=torch.ones(2)),
     TypeError, ("camera_depth_from_window", "`far_is_empty`", "True or False")),
    (lambda: ro.ndc_depth(torch.ones(4), None, 10.0), TypeError,
     ("window_depth", "`near`", "a float, a 0-d tensor or a \\(B,\\) tensor", "NoneType")),
    (lambda: ro.window_depth(torch.ones(2, 1, 4, 4), torch.ones(3), 10.0), ValueError,
     ("window_depth", "`near`", "B = 2", r"shape \(3,\)")),
    (lambda: ro.window_depth(torch.ones(4), torch.ones((), device="meta"), 10.0), ValueError,
     ("window_depth", "`near`", "a tensor with data", "'meta'")),
    (lambda: ro.sample_texels(color(1, 3, 8, 0), torch.zeros(1, 2, 4, 4)), ValueError,
     ("sample_texels", "`image`", "non-empty", r"\(1, 3, 8, 0\)")),
    (lambda: ro.CubeMap.from_latlong(color(1, 3, 0, 10)), ValueError,
     ("latlong_to_cubemap", "`image`", "non-empty", r"\(1, 3, 0, 10\)")),
    (lambda: ro.render(texture(), frame(), camera(), shading="reflect", env=_env(),
                       reflectivity=torch.ones(1, 1, 4, 4)), ValueError,
     ("shade", "`reflectivity`", r"broadcasting to \(1, 1, 16, 16\)", r"\(1, 1, 4, 4\)")),
    (lambda: ro.render(texture(), frame(), camera(), shading="reflect", env=_env(),
                       fresnel=torch.ones(3)), TypeError,
     ("shade", "`fresnel`", "a float in \\[0, 1\\]", "tensor")),
], ids=["choice_tensor", "choice_array", "margin_array", "offset_map_margin",
        "prewarp_frame", "frame_coordinates_frame", "offset_map_tex", "attenuation_tensor",
        "attenuation_none", "frame_strings", "look_at_none", "rvec_str", "rvec_size",
        "opencv_K", "size_inf", "quad_size_0d", "with_rays", "far_is_empty", "near_none",
        "near_batch", "near_meta", "sample_texels_empty", "latlong_empty",
        "reflectivity_shape", "fresnel_tensor"])
def test_fuzz_found_bad_arguments(call, kind, fragments):
    with raises(kind, *fragments) as info:
        call()
    assert "\n" not in str(info.value)


def test_fuzz_found_io_arguments(tmp_path):
    from reliefops import io

    with raises(TypeError, "save_depth_png", "`depth`", "a depth image", "dict"):
        io.save_depth_png(tmp_path / "d.png", {"a": 1})
    with raises(TypeError, "to_numpy_image", "`dtype`", "np.float32", "float 8.5"):
        io.to_numpy_image(color(1, 3, 2, 2), dtype=8.5)
    with raises(ValueError, "from_numpy_image", "`image`", "a tensor with data", "'meta'"):
        io.from_numpy_image(torch.zeros(2, 2, 3, device="meta"))
    with raises(TypeError, "save_relief", "`frame`", "ReliefFrame or None", "bool True"):
        io.save_relief(tmp_path / "r.exr", texture(), True)
    assert not list(tmp_path.iterdir())


def test_an_empty_set_of_directions_samples_an_empty_image():
    from reliefops.ops.cubemap import sample_cubemap

    out = sample_cubemap(color(1, 6, 3, 4, 4), torch.zeros(1, 3, 0, 4))
    assert out.shape == (1, 3, 0, 4)
    # no views: one environment broadcast to a batch of 0 (this one raised a reshape error)
    assert sample_cubemap(color(1, 6, 3, 4, 4), torch.zeros(0, 3, 4, 4)).shape == (0, 3, 4, 4)


@pytest.mark.parametrize("call, fragments", [
    (lambda: ro.ReliefFrame(np.zeros(3, np.complex64), vec(1.0, 0, 0), vec(0.0, 1, 0),
                            vec(0.0, 0, 1)), ("ReliefFrame", "`origin`", "complex64")),
    (lambda: ro.Camera.from_opencv(torch.eye(3, dtype=torch.complex64), np.zeros(3),
                                   np.zeros(3), (8, 8)), ("from_opencv", "`K`", "complex64")),
    (lambda: __import__("reliefops.io").io.to_numpy_image(torch.zeros(1, 3, 2, 2,
                                                                      dtype=torch.complex64)),
     ("to_numpy_image", "`image`", "a real tensor", "complex64")),
    (lambda: ro.Camera.from_opencv(K(), np.zeros(3, np.complex64), np.zeros(3), (8, 8)),
     ("from_opencv", "`rvec`", "real floats", "complex64")),
    (lambda: ro.ndc_depth(torch.ones(3), torch.tensor(1 + 0j), 10.0),
     ("window_depth", "`near`", "a real clip plane", "complex64")),
], ids=["frame", "from_opencv_K", "to_numpy_image", "rvec", "near"])
def test_complex_values_are_refused_not_cast_to_real(call, fragments):
    """Found by the fuzz suite: complex inputs lost their imaginary part with a warning."""
    with raises(TypeError, *fragments):
        call()


def test_write_image_refuses_complex_pixels(tmp_path):
    from reliefops import io

    with raises(TypeError, "write_image", "`image`", "float pixels", "complex64"):
        io.write_image(tmp_path / "c.png", np.zeros((2, 2, 3), np.complex64))
    assert not list(tmp_path.iterdir())


def test_a_camera_whose_rotation_requires_grad_validates_without_a_warning():
    import warnings

    cam = camera()
    R = cam.R.clone().requires_grad_(True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ro.Camera(cam.K, R, cam.t, cam.size)


def test_meta_and_requires_grad_tensors_pass_the_complex_check(tmp_path):
    """Found by the fuzz suite after the complex check: np.iscomplexobj converted tensors."""
    from reliefops import io

    with raises(ValueError, "from_opencv", "`rvec`", "a tensor with data", "'meta'"):
        ro.Camera.from_opencv(K(), torch.zeros(3, device="meta"), np.zeros(3), (8, 8))
    with raises(ValueError, "save_depth_png", "`depth`", "a tensor with data", "'meta'"):
        io.save_depth_png(tmp_path / "m.png", torch.ones(4, 4, device="meta"))
    io.save_depth_png(tmp_path / "g.png", torch.ones(4, 4).requires_grad_(True))
    assert [p.name for p in tmp_path.iterdir()] == ["g.png"]


def test_an_empty_batch_of_lat_long_maps_is_a_clear_error_not_a_reshape_error():
    """Found by the fuzz suite: CubeMap.from_latlong of a batch of 0 failed in a reshape."""
    from reliefops.ops.cubemap import latlong_to_cubemap

    assert latlong_to_cubemap(color(0, 3, 8, 16)).shape == (0, 6, 3, 4, 4)
    with raises(ValueError, "CubeMap", "`faces`", "non-empty", r"\(0, 6, 3, 4, 4\)"):
        ro.CubeMap.from_latlong(color(0, 3, 8, 16))


# --- the matrix checks' two CPU paths ----------------------------------------------------
#
# check_intrinsics, check_rigid and check_rotation check up to _SMALL_BATCH matrices on
# Python floats and more with NumPy; both must reach the same verdict, with the same message
# (the figures in it to their printed digits).

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from reliefops import _validation as V  # noqa: E402


class _Verdict:
    """A check's verdict on ``copies`` of one matrix: "ok" or the error's type and message;
    equal to another where the messages agree with their figures masked, and the figures
    to their printed digits (a count of non-finite values counted per matrix)."""

    _NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")

    def __init__(self, check, matrix: torch.Tensor, copies: int):
        batch = matrix[None].expand(copies, *matrix.shape).contiguous()
        try:
            check("op", "arg", batch)
            self.text = "ok"
        except ValueError as error:
            self.text = f"{type(error).__name__}: {error}"
        self.masked = self._NUMBER.sub("#", self.text)
        self.figures = [float(x) for x in self._NUMBER.findall(self.text)]
        if "non-finite" in self.text:
            self.figures = []

    def __eq__(self, other) -> bool:
        if isinstance(other, str):
            return self.text == other
        return self.masked == other.masked and len(self.figures) == len(other.figures) and all(
            math.isclose(a, b, rel_tol=2e-3, abs_tol=1e-12)
            for a, b in zip(self.figures, other.figures, strict=True))

    def __repr__(self) -> str:
        return repr(self.text)


def _verdict(check, matrix: torch.Tensor, copies: int) -> _Verdict:
    return _Verdict(check, matrix, copies)


def _rotation(angles) -> torch.Tensor:
    a, b, c = angles
    rx = torch.tensor([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = torch.tensor([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = torch.tensor([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return (rz @ ry @ rx).to(torch.float64)


_ANGLES = st.tuples(*(st.floats(-3.1, 3.1) for _ in range(3)))
# far from the checks' thresholds (1e-4 and 1e-8 for R, 1e-9 for K), so that the two
# paths' roundings cannot fall on either side of one
_NOISE = st.sampled_from([0.0, 1e-12, 1e-3, 0.2])
_DEFECT = st.sampled_from(["none", "nan", "inf", "last_row", "mirror", "singular"])


def _defective(matrix: torch.Tensor, defect: str, rigid: bool) -> torch.Tensor:
    matrix = matrix.clone()
    if defect == "nan":
        matrix[0, 1] = float("nan")
    elif defect == "inf":
        matrix[1, 2] = float("inf")
    elif defect == "last_row":
        matrix[-1, 0] = 0.5
    elif defect == "mirror":
        matrix[:, 0] = -matrix[:, 0] if rigid else matrix[:, 0]
        if not rigid:
            matrix[0, 0], matrix[0, 1] = -matrix[0, 0], matrix[0, 1]
    elif defect == "singular":
        matrix[1, :2] = matrix[0, :2] if not rigid else matrix[1, :2]
        if rigid:
            matrix[:3, 1] = matrix[:3, 0]
    return matrix


@settings(max_examples=60, deadline=None)
@given(_ANGLES, st.floats(-5, 5), _NOISE, _DEFECT, st.sampled_from([torch.float32,
                                                                    torch.float64]))
def test_check_rigid_gives_one_verdict_for_a_few_matrices_and_many(angles, shift, noise,
                                                                   defect, dtype):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = _rotation(angles) + noise * torch.linspace(-1, 1, 9,
                                                           dtype=torch.float64).view(3, 3)
    T[:3, 3] = torch.tensor([shift, -0.5 * shift, 2.0])
    T = _defective(T, defect, rigid=True).to(dtype)
    few = _verdict(V.check_rigid, T, 1)
    assert few == _verdict(V.check_rigid, T, V._SMALL_BATCH)
    assert few == _verdict(V.check_rigid, T, V._SMALL_BATCH + 1)  # the NumPy path
    if defect == "none" and noise <= 1e-12:
        assert few == "ok"


@settings(max_examples=60, deadline=None)
@given(st.floats(-400, 400).filter(lambda f: abs(f) > 1), st.floats(-400, 400),
       st.floats(-10, 10), _DEFECT, st.sampled_from([torch.float32, torch.float64]))
def test_check_intrinsics_gives_one_verdict_for_a_few_matrices_and_many(fx, fy, skew, defect,
                                                                        dtype):
    fy = fy if abs(fy) > 1 else 0.0  # a zero focal length: singular
    K = torch.tensor([[fx, skew, 31.5], [0.0, fy, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K = _defective(K, defect, rigid=False).to(dtype)
    few = _verdict(V.check_intrinsics, K, 1)
    assert few == _verdict(V.check_intrinsics, K, V._SMALL_BATCH + 1)
    if defect == "none" and fy != 0.0:
        assert few == "ok"


@settings(max_examples=40, deadline=None)
@given(_ANGLES, _NOISE, st.sampled_from(["none", "nan", "mirror"]))
def test_check_rotation_gives_one_verdict_for_a_few_matrices_and_many(angles, noise, defect):
    R = _rotation(angles) + noise * torch.linspace(-1, 1, 9, dtype=torch.float64).view(3, 3)
    R = _defective(R, defect, rigid=True)
    few = _verdict(V.check_rotation, R, 1)
    assert few == _verdict(V.check_rotation, R, V._SMALL_BATCH + 1)
