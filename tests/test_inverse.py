"""The inverse-rendering example (examples/inverse.py, docs/inverse.md) in small: a
displacement map recovered from views and a camera pose from one view, each from a start
far outside the bound it must reach (so these tests can fail), and its input checks."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

import reliefops as ro

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "inverse.py"


@pytest.fixture(scope="module")
def inverse():
    """examples/inverse.py as a module (examples/ is a folder of scripts, not a package)."""
    spec = importlib.util.spec_from_file_location("reliefops_inverse_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module     # dataclasses look their module up there
    spec.loader.exec_module(module)
    # One torch thread, as the example's script runs: these renders are small, and on a
    # shared machine the intra-op pool of 2 was several times slower than one thread.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield module
    torch.set_num_threads(threads)
    del sys.modules[spec.name]


# 16 x 16 texels seen in 4 views of 32 x 32 pixels, 60 steps: a few seconds; the
# RMSE falls from 0.26 to about 0.013 (displacement units, i.e. of the relief's height).
HEIGHT_BOUND = 0.03


def test_a_displacement_map_is_recovered_from_four_views(inverse):
    experiment = inverse.height_experiment(16, views=4, image_size=32, steps=60)
    rmse = experiment.found.rmse
    assert len(rmse) == 61 and len(experiment.found.losses) == 60
    assert rmse[0] > 5 * HEIGHT_BOUND          # the flat start is far off
    assert rmse[-1] < HEIGHT_BOUND
    assert experiment.found.losses[-1] < 0.05 * experiment.found.losses[0]
    assert float(experiment.found.displacement.min()) >= 0
    assert float(experiment.found.displacement.max()) <= 1


def test_a_camera_pose_is_recovered_from_one_view(inverse):
    # the start: the centre off by 5% of the camera-to-target distance, the viewing axis
    # turned by about 3 degrees; the bound: 1%, which this small version (16 x 16 texels,
    # one 32 x 32 view) reaches after about 50 steps, ending near 0.05% (about 3 s)
    experiment = inverse.pose_experiment(relief_size=16, image_size=32, steps=80)
    errors = experiment.found.center_error
    assert errors[0] == pytest.approx(0.05, rel=1e-9)
    assert experiment.found.rotation_error_deg[0] > 2
    assert errors[-1] < 0.01
    assert experiment.found.rotation_error_deg[-1] < 0.5
    # the recovered camera renders the observed view
    with torch.no_grad(), ro.engines.forced("torch"):
        seen = ro.render(experiment.tex, experiment.frame, experiment.found.camera).color
    assert float((seen - experiment.view).abs().mean()) < 0.01


def test_the_pictures_are_drawn_without_a_plotting_library(inverse, tmp_path):
    plot = inverse.loss_plot([[1.0, 0.1, 0.01], [0.5, 0.4, 0.3]])
    assert plot.shape == (3, 300, 480)
    assert float(plot.min()) >= 0 and float(plot.max()) <= 1
    blue = torch.tensor(inverse.CURVE_COLOURS[0], dtype=plot.dtype)[:, None]
    assert bool(((plot.reshape(3, -1) - blue).abs().sum(0) < 1e-9).any())   # a curve drawn
    assert inverse.text_mask("1e-3").shape == (10, 30)
    ramp = inverse.false_colour(torch.linspace(0, 1, 5).view(1, 1, 1, 5), scale=2)
    assert ramp.shape == (3, 2, 10)


@pytest.mark.parametrize(("call", "argument"), [
    (lambda m: m.bump_relief(2), "size"),
    (lambda m: m.ring_cameras(0, 32), "views"),
    (lambda m: m.ring_cameras(4, 32, tilt_deg=90), "tilt_deg"),
    (lambda m: m.MultiscaleHeight(8, start=1.5), "start"),
    (lambda m: m.render_views(m.wave_texture(8), m.bump_relief(8), m.relief_frame(),
                              m.ring_cameras(1, 16), shading="phong"), "shading"),
    (lambda m: m.loss_plot([]), "curves"),
    (lambda m: m.text_mask("1.5"), "text"),
])
def test_bad_input_names_the_argument(inverse, call, argument):
    with pytest.raises(ValueError, match=rf"^{argument}: expected .*, got "):
        call(inverse)
