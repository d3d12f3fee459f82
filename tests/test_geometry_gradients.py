"""Gradients w.r.t. the geometry (displacement and camera translation) through every render
method: no warning, no autograd error, and the value of a central finite difference.

Issue 14 found ``two_pass`` warning (a tensor that requires grad turned into a Python float),
``splat`` failing in backward (in-place updates of values its backward reads) and
``raymarch`` giving no gradient w.r.t. the displacement at all (a discrete search)."""

from __future__ import annotations

import warnings

import pytest
import torch

import reliefops as ro

F64 = torch.float64


def _scene():
    gen = torch.Generator().manual_seed(3)
    color = torch.rand(1, 3, 8, 8, generator=gen, dtype=F64)
    displacement = 0.5 * torch.rand(1, 1, 8, 8, generator=gen, dtype=F64)
    frame = ro.ReliefFrame.from_quad(torch.zeros(3, dtype=F64), (1.0, 1.0), height_scale=0.2)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]], dtype=F64)
    cam = ro.Camera.look_at([0.3, -0.4, -2.0], [0.0, 0, 0], [0.0, -1, 0], K, (16, 16))
    return color, displacement, frame, cam


def _depth_sum(color, displacement, frame, cam, t, method):
    out = ro.render(ro.ReliefTexture(color, displacement), frame,
                    ro.Camera(cam.K, cam.R, t, cam.size), method=method)
    return torch.where(out.mask, out.depth, torch.zeros_like(out.depth)).sum()


@pytest.mark.parametrize("method", ["mesh", "two_pass", "splat", "raymarch"])
@pytest.mark.parametrize("wrt", ["displacement", "t"])
def test_depth_gradient_matches_a_finite_difference(method, wrt):
    color, displacement, frame, cam = _scene()
    gen = torch.Generator().manual_seed(4)
    direction = torch.randn(displacement.shape if wrt == "displacement" else cam.t.shape,
                            generator=gen, dtype=F64)
    d_var = displacement.clone().requires_grad_(wrt == "displacement")
    t_var = cam.t.clone().requires_grad_(wrt == "t")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "converting a tensor with requires_grad" warning
        _depth_sum(color, d_var, frame, cam, t_var, method).backward()
    grad = d_var.grad if wrt == "displacement" else t_var.grad
    assert grad is not None and float(grad.abs().sum()) > 0
    analytic = float((grad * direction).sum())
    eps = 1e-6
    with torch.no_grad():
        def shifted(sign):
            if wrt == "displacement":
                return _depth_sum(color, displacement + sign * eps * direction, frame, cam,
                                  cam.t, method)
            return _depth_sum(color, displacement, frame, cam, cam.t + sign * eps * direction,
                              method)
        numeric = float((shifted(1) - shifted(-1)) / (2 * eps))
    # raymarch's value comes from a bisection (24 halvings of a search step), so its finite
    # difference carries that resolution; the other methods are smooth to rounding.
    tolerance = 1e-2 if method == "raymarch" else 1e-5
    assert analytic == pytest.approx(numeric, rel=tolerance, abs=1e-6)
