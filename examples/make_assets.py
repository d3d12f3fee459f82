"""Write the small assets that the README's and the docs' examples read.

Run it once from the repository root (it takes about a second):

    python examples/make_assets.py            # writes into examples/
    python examples/make_assets.py DIR        # or into DIR

It writes, all generated here (no downloads, nothing binary in the repository):

- ``brick_color.png``, ``brick_height.png``, ``brick_normal.png``: a 256 x 128 brick wall
  (colour, 16-bit displacement with the bricks high and the mortar low, and its OpenGL-
  convention tangent-space normal map) for a 2 x 1 quad;
- ``sky_latlong.exr``: a 256 x 128 lat-long environment in OpenImageIO's y-up convention
  (sky in the top half, a sun, a checkered ground in the bottom half);
- ``demo_relief_texture.exr`` and ``demo_object.exr``: the built-in relief texture with its
  frame and the built-in relief object, as ``reliefops demo`` writes them.

The pixels are the same on every run (the EXR headers carry the time they were written).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

import reliefops as ro
from reliefops.app.demo import demo_frame, demo_object, demo_texture, sky
from reliefops.io import save_object, save_relief, write_image
from reliefops.ops.cubemap import latlong_to_direction
from reliefops.ops.shading import encode_normal_map, normals_from_displacement

BRICK_SIZE = (128, 256)      # (height, width) texels, for a 2 x 1 quad
LATLONG_HEIGHT = 128


def brick_wall(height: int = BRICK_SIZE[0], width: int = BRICK_SIZE[1]):
    """Colour ``(3, H, W)``, displacement ``(1, H, W)`` and tangent normals ``(3, H, W)``."""
    rows, cols = 8, 8
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                          torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    row = torch.floor(v / (height / rows))
    # Every other course is offset by half a brick.
    along = u / (width / cols) + 0.5 * (row % 2)
    fy = v / (height / rows) - row          # position within the course, 0..1
    fx = along - torch.floor(along)         # position within the brick, 0..1
    brick_id = torch.floor(along) + 17 * row
    # Distance to the mortar joint in brick units, bevelled into a smooth rise.
    edge = torch.minimum(torch.minimum(fx, 1 - fx) * 2.0, torch.minimum(fy, 1 - fy))
    displacement = (edge / 0.12).clamp(0, 1)
    displacement = displacement * displacement * (3 - 2 * displacement)   # smoothstep
    tint = 0.85 + 0.15 * torch.sin(brick_id * 12.9898).abs()
    brick = torch.stack([0.62 * tint, 0.27 * tint, 0.18 * tint])
    mortar = torch.tensor([0.72, 0.70, 0.66], dtype=torch.float64).view(3, 1, 1)
    color = mortar + (brick - mortar) * displacement
    # The tangent frame of a 2 x 1 quad with relief height 0.1: x along u, y along v, z up.
    frame = ro.ReliefFrame(torch.zeros(3, dtype=torch.float64),
                           torch.tensor([2.0, 0, 0], dtype=torch.float64),
                           torch.tensor([0, 1.0, 0], dtype=torch.float64),
                           torch.tensor([0, 0, 0.1], dtype=torch.float64))
    normals = normals_from_displacement(displacement[None, None], frame)[0]
    return color, displacement[None], normals


def sky_latlong(height: int = LATLONG_HEIGHT) -> torch.Tensor:
    """``(3, H, 2H)``: the demo sky as a y-up lat-long (its sky toward ``+y``)."""
    width = 2 * height
    t, s = torch.meshgrid((torch.arange(height, dtype=torch.float64) + 0.5) / height,
                          (torch.arange(width, dtype=torch.float64) + 0.5) / width,
                          indexing="ij")
    directions = latlong_to_direction(s[None], t[None])[0]        # (3, H, W)
    # The demo sky looks toward -y: turn the map's +y there (a half turn about z).
    turned = directions * torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64).view(3, 1, 1)
    return sky(turned)


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default=str(Path(__file__).resolve().parent),
                        help="output folder (default: examples/)")
    out = Path(parser.parse_args(argv).out)
    out.mkdir(parents=True, exist_ok=True)
    color, displacement, normals = brick_wall()
    hwc = lambda x: x.permute(1, 2, 0).numpy()  # noqa: E731  (CHW -> HWC for the writers)
    written = [
        write_image(out / "brick_color.png", hwc(color.float()), bits=8),
        write_image(out / "brick_height.png", hwc(displacement.float()), bits=16),
        write_image(out / "brick_normal.png",
                    hwc(encode_normal_map(normals[None].float())[0]), bits=8),
        write_image(out / "sky_latlong.exr", hwc(sky_latlong().float())),
        save_relief(out / "demo_relief_texture.exr", demo_texture(), demo_frame()),
        save_object(out / "demo_object.exr", demo_object()),
    ]
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
