"""Render every picture of the docs into docs/img/ from the code, so they never go stale.

    python docs/gallery.py            # about a minute on 2 CPU cores

Pictures (all PNG; each caption in the docs names its file):

- ``demo_relief.png``, ``demo_object.png``: the strips of ``reliefops demo`` (README).
- ``environment_cross.png``: the demo's procedural cube map as a horizontal cross.
- ``shadings.png``: one relief in colour, lambert, phong, reflect (per-pixel eye) and
  reflect (constant eye), beside the cube map used.
- ``methods.png``: the ray-traced truth (tests/groundtruth.py), ``mesh``, ``two_pass`` and
  ``splat`` on two test scenes (tests/scenes.py: ``pillar_oblique`` on top,
  ``plateau_edge`` below), with each method's PSNR in the console output.
- ``depth.png``: a render's camera depth (``Z``), false-coloured.
- ``composite.png``: a relief z-composited with a polygon plane cutting through it.
- ``object_turn.png``: the demo object turning (a strip of views).
- ``antialiasing.png``: a crop of one demo view with ``samples=1`` and ``samples=16``,
  magnified 3x.
- ``reflections.png``: a bumpy mirror under a sky of small stars: point lookups, filtered
  lookups (the default), the 8 x 8 supersampled ray-traced truth, and ``roughness=0.1``.

Not rendered here, since they take minutes of optimisation: ``inverse_heights.png``,
``inverse_views.png``, ``inverse_loss.png`` and ``inverse_pose.png`` (docs/inverse.md) come
from ``python examples/inverse.py --extra --out docs/img``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import reliefops as ro  # noqa: E402
from reliefops.app import demo  # noqa: E402
from reliefops.io import save_cubemap, write_image  # noqa: E402
from reliefops.objects import render_object  # noqa: E402
from reliefops.ops.depth import composite  # noqa: E402

OUT = ROOT / "docs" / "img"


def _over(result, backdrop):
    return torch.where(result.mask, result.color, backdrop).clamp(0, 1)


def _strip(images, gap=4):
    pad = torch.ones(images[0].shape[0], images[0].shape[1], gap)
    parts = []
    for im in images:
        parts += [im, pad]
    return torch.cat(parts[:-1], dim=-1)


def _psnr(a, b, mask):
    mse = ((a - b) ** 2 * mask).sum() / (mask.sum() * a.shape[1]).clamp_min(1)
    return float(10 * torch.log10(1 / mse.clamp_min(1e-12)))


def main() -> None:
    torch.manual_seed(0)
    OUT.mkdir(parents=True, exist_ok=True)
    written = []
    tex, frame = demo.demo_texture(128), demo.demo_frame()
    env = demo.demo_environment(64)
    lights = demo.demo_lights()

    # README: the demo's strips.
    cams = demo.orbit_cameras(4, 2.2, 35.0, (192, 192))
    res = ro.render(tex, frame, cams, shading="reflect", env=env, lights=lights,
                    reflectivity=0.35)
    written.append(write_image(OUT / "demo_relief.png", _strip(list(_over(
        res, demo.environment_background(env, cams))))))
    obj = demo.demo_object()
    ocams = demo.orbit_cameras(6, 3.3, 20.0, (160, 160), axis="y")
    ores = render_object(obj, ocams, shading="reflect", env=env, lights=lights,
                         reflectivity=0.35)
    turn = _strip(list(_over(ores, demo.environment_background(env, ocams))))
    written.append(write_image(OUT / "demo_object.png", turn[:, :, : 4 * 164 - 4]))
    written.append(write_image(OUT / "object_turn.png", turn))
    written += save_cubemap(OUT / "environment_cross.png", env)

    # Shadings, one view.
    cam = demo.orbit_cameras(1, 2.2, 30.0, (192, 192), start_deg=200.0)
    backdrop = demo.environment_background(env, cam)
    variants = [("color", {}), ("lambert", dict(lights=lights, ambient=0.15)),
                ("phong", dict(lights=lights, ambient=0.15, shininess=48.0)),
                ("reflect", dict(env=env, eye="per_pixel")),
                ("reflect", dict(env=env, eye="constant"))]
    images = []
    for shading, options in variants:
        images.append(_over(ro.render(tex, frame, cam, shading=shading, **options), backdrop)[0])
    cross = ro.ops.cubemap.cubemap_to_cross(env.faces)[0].clamp(0, 1)
    cross = torch.nn.functional.interpolate(cross[None], size=(144, 192), mode="bilinear",
                                            align_corners=False)[0]
    cross = torch.cat([torch.ones(3, 24, 192), cross, torch.ones(3, 24, 192)], dim=1)
    written.append(write_image(OUT / "shadings.png", _strip(images + [cross])))

    # Methods beside the ray-traced truth.
    from tests.groundtruth import raymarch

    # The methods beside the ray-traced truth, on two of the test scenes (tests/scenes.py):
    # one thin tall pillar seen obliquely, and a plateau whose wall faces the camera.
    from tests.scenes import scene as test_scene

    rows = []
    print("scene           method     PSNR vs ray-traced truth (pixels both cover)")
    for name in ("pillar_oblique", "plateau_edge"):
        case = test_scene(name, size=64, magnification=2.0, max_view=200)
        view = ro.Camera(case.cam.K[:1], case.cam.R[:1], case.cam.t[:1], case.cam.size)
        truth = raymarch(case.tex, case.frame, view)
        black = torch.zeros_like(truth.color)
        images = [torch.where(truth.mask, truth.color, black)[0].float()]
        for method in ("mesh", "two_pass", "splat"):
            out = ro.render(case.tex, case.frame, view, method=method)
            both = (out.mask & truth.mask).double()
            print(f"{name:15s} {method:10s} {_psnr(out.color, truth.color, both):6.2f} dB")
            images.append(torch.where(out.mask, out.color, black)[0].float())
        rows.append(_strip(images))
    width = max(row.shape[-1] for row in rows)
    rows = [torch.cat([row, torch.ones(3, row.shape[1], width - row.shape[-1])], dim=-1)
            for row in rows]
    gap = torch.ones(3, 6, width)
    written.append(write_image(OUT / "methods.png", torch.cat([rows[0], gap, rows[1]], dim=1)))


    # Depth, false-coloured (near = yellow, far = purple), and a composite with a plane.
    z = res.depth[0, 0]
    finite = torch.isfinite(z)
    lo, hi = float(z[finite].min()), float(z[finite].max())
    t = ((z - lo) / (hi - lo)).clamp(0, 1)
    false = torch.stack([0.25 + 0.75 * (1 - t), 0.1 + 0.8 * (1 - t) ** 2, 0.5 + 0.3 * t])
    written.append(write_image(OUT / "depth.png", torch.where(finite, false, torch.ones(3, 1,
                                                                                       1))))
    # A polygon plane through the relief, tilted about x: its camera depth per pixel from
    # the ray-plane intersection (what any rasteriser's depth buffer would hold).
    cam0 = ro.Camera(cams.K[:1], cams.R[:1], cams.t[:1], cams.size)
    rays = ro.ops.fetch.pixel_rays(cam0)  # (1, 3, h, w) world directions with camera z = 1
    normal = torch.tensor([math.sin(0.6), 0.0, math.cos(0.6)])
    point = torch.tensor([0.0, 0.0, -0.06])
    centre = cam0.center[0]
    s = ((point - centre) @ normal) / torch.einsum("bchw,c->bhw", rays, normal)
    plane_depth = torch.where(s > 0, s, torch.full_like(s, math.inf))[:, None]
    hit = centre[None, :, None, None] + s[:, None] * rays
    stripes = ((torch.floor(hit[:, 1] * 8) + torch.floor(hit[:, 2] * 8)) % 2)[:, None]
    plane_color = torch.cat([0.75 + 0.1 * stripes, 0.78 + 0.1 * stripes, 0.85 + 0 * stripes], 1)
    single = ro.RenderResult(res.color[:1], res.depth[:1], res.mask[:1], res.coords[:1])
    comp = composite(single, plane_color, plane_depth)
    written.append(write_image(OUT / "composite.png", comp.color[0].clamp(0, 1)))

    # Antialiasing: one demo view with 1 and 16 samples, a crop magnified 3x (nearest).
    view = demo.orbit_cameras(1, 2.2, 35.0, (192, 192), start_deg=20.0)
    crops = []
    for samples in (1, 16):
        out = ro.render(tex, frame, view, shading="reflect", env=env, lights=lights,
                        reflectivity=0.35, samples=samples)
        over = (out.color + (1 - out.alpha) * demo.environment_background(env, view))[0]
        crop = over[:, 40:104, 60:124].clamp(0, 1)
        crops.append(crop.repeat_interleave(3, 1).repeat_interleave(3, 2))
    written.append(write_image(OUT / "antialiasing.png", _strip(crops)))

    # Filtered reflections: a bumpy mirror under a sky of small stars, point lookups,
    # filtered lookups and the 8 x 8 supersampled ray-traced truth; then a glossy one.
    from tests.environments import bumpy_mirror, cube_of, star_environment
    from tests.groundtruth import reflection_supersampled
    from tests.scenes import orbit_camera

    mirror_tex, mirror_frame = bumpy_mirror(64)
    mirror_cam = orbit_camera(mirror_frame, mirror_tex.size, azimuth=30.0, elevation=55.0,
                              distance=2.2, magnification=2.0)
    stars = cube_of(star_environment, 128)
    shots = [ro.render(mirror_tex, mirror_frame, mirror_cam, shading="reflect", env=stars,
                       env_filter=f, **extra).color[0]
             for f, extra in (("point", {}), ("mip", {}), ("mip", {"roughness": 0.1}))]
    truth, _ = reflection_supersampled(mirror_tex, mirror_frame, mirror_cam, star_environment)
    shots.insert(2, truth[0].float())
    written.append(write_image(OUT / "reflections.png",
                               _strip([shot.clamp(0, 1) for shot in shots])))
    for path in written:
        print(path.relative_to(ROOT))


if __name__ == "__main__":
    main()
