"""Inverse rendering through reliefops's gradients: a displacement map recovered from
rendered views, and a camera pose recovered from one view of a known relief.

    python examples/inverse.py --out inverse           # the figures of docs/inverse.md
    python examples/inverse.py --out docs/img          # ... and its pictures (inverse_*.png)
    python examples/inverse.py --quick --out DIR       # a small version, seconds

Both problems render with ``ro.render(..., method="mesh")`` in float64 and descend the
gradient of an image loss with Adam:

- **displacement**: views of a target relief (a sum of Gaussian bumps carrying a smooth
  multi-frequency colour map) from a ring of cameras around the quad's normal; the unknown
  displacement starts flat at 0.5 and is a sum of bilinearly upsampled grids of 4, 8, ...
  texels (coarse levels move whole regions at once), with a small smoothness prior;
- **pose**: one view filling the image (no silhouette: with one sample per pixel its
  motion has no gradient); the
  camera is ``look_at(eye, target)`` rolled by an angle, all three optimised, from a start
  whose centre is off by 5% of the camera-to-target distance.

It prints a table of the figures (Markdown) and writes the pictures named in
:data:`PICTURES`. Only torch, reliefops and OpenImageIO (through ``reliefops.io``) are used:
the loss plot is drawn into a tensor here.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as nnf

import reliefops as ro
from reliefops.io import write_image

F64 = torch.float64
UP = (0.0, -1.0, 0.0)   # world -y appears up in every view (the quad's v runs down the image)
PICTURES = ("inverse_heights.png", "inverse_views.png", "inverse_loss.png",
            "inverse_pose.png")


def _fail(argument: str, expected: str, actual) -> None:
    raise ValueError(f"{argument}: expected {expected}, got {actual!r}")


def _texel_grid(size: int, dtype=F64) -> tuple[torch.Tensor, torch.Tensor]:
    """Texel centres in ``[0, 1]``: ``(x, y)``, each ``(size, size)`` (x along columns)."""
    centres = (torch.arange(size, dtype=dtype) + 0.5) / size
    y, x = torch.meshgrid(centres, centres, indexing="ij")
    return x, y


# -- the scene -------------------------------------------------------------------------------

def bump_relief(size: int, dtype=F64) -> torch.Tensor:
    """The target relief: three Gaussian bumps, rescaled into ``[0.1, 0.9]``.

    Smooth on the scale of a few texels, so that every view constrains it and a smoothness
    prior does not fight it; its range leaves room on both sides of the flat start (0.5).

    Args:
        size: texels per side (at least 4).
        dtype: the tensor dtype.

    Returns:
        ``(1, 1, size, size)`` displacement in ``[0.1, 0.9]``.
    """
    if not isinstance(size, int) or size < 4:
        _fail("size", "an int of at least 4 texels", size)
    x, y = _texel_grid(size, dtype)
    bumps = ((0.30, 0.35, 0.15, 0.8), (0.70, 0.60, 0.18, 0.6), (0.45, 0.75, 0.10, 0.5))
    height = sum(amplitude * torch.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
                 for cx, cy, sigma, amplitude in bumps)
    height = (height - height.min()) / (height.max() - height.min())
    return (0.1 + 0.8 * height)[None, None]


def wave_texture(size: int, dtype=F64) -> torch.Tensor:
    """A smooth colour map: per channel two plane waves of 1 to 6 periods across the quad.

    Colour carries the parallax: a texel raised by ``delta`` shifts sideways in a tilted
    view, and the loss sees the shift only where the colour varies. Waves rather than
    checks, so that the colour's gradient is non-zero almost everywhere; periods longer
    than the largest shift of the flat start, so that the descent starts in the right
    basin.

    Args:
        size: texels per side.
        dtype: the tensor dtype.

    Returns:
        ``(1, 3, size, size)`` colours in ``[0, 1]``.
    """
    if not isinstance(size, int) or size < 1:
        _fail("size", "a positive int of texels", size)
    x, y = _texel_grid(size, dtype)
    tau = 2 * math.pi
    waves = (((3, 0, 0.0), (0, 5, 1.0)), ((4, 4, 0.0), (0, 2, 1.57)),
             ((3, -3, 1.57), (6, 0, 2.0)))
    channels = [0.5 + sum(0.25 * torch.sin(tau * (fx * x + fy * y) + phase)
                          for fx, fy, phase in channel) for channel in waves]
    return torch.stack(channels)[None]


def relief_frame(height_scale: float = 0.3, dtype=F64) -> ro.ReliefFrame:
    """A 1 x 1 quad centred on the world origin in ``z = 0``, rising toward ``-z``."""
    return ro.ReliefFrame.from_quad(torch.zeros(3, dtype=dtype), (1.0, 1.0),
                                    height_scale=height_scale)


def intrinsics(focal: float, image_size: int, dtype=F64) -> torch.Tensor:
    """``(3, 3)`` pinhole intrinsics with the principal point at the image centre."""
    centre = (image_size - 1) / 2
    return torch.tensor([[focal, 0, centre], [0, focal, centre], [0, 0, 1]], dtype=dtype)


def ring_cameras(views: int, image_size: int, tilt_deg: float = 35.0,
                 distance: float = 2.0, coverage: float = 0.78, dtype=F64) -> ro.Camera:
    """``views`` cameras on a cone around the quad's normal, all looking at its centre.

    Args:
        views: number of cameras, spread evenly in azimuth.
        image_size: pixels per side of the square images.
        tilt_deg: angle between each viewing ray and the quad's normal: the parallax (a
            texel raised by ``delta`` moves by about ``delta sin(tilt)`` across the view).
        distance: camera-to-centre distance in world units.
        coverage: the fraction of the image width that the unit quad spans head on.
        dtype: the tensors' dtype.

    Returns:
        A :class:`reliefops.Camera` of batch ``views``, images ``image_size`` square.
    """
    if not isinstance(views, int) or views < 1:
        _fail("views", "a positive int", views)
    if not 0 <= tilt_deg < 90:
        _fail("tilt_deg", "an angle in [0, 90) degrees", tilt_deg)
    azimuth = torch.arange(views, dtype=dtype) * (2 * math.pi / views)
    tilt = math.radians(tilt_deg)
    eyes = torch.stack([distance * math.sin(tilt) * torch.cos(azimuth),
                        distance * math.sin(tilt) * torch.sin(azimuth),
                        torch.full((views,), -distance * math.cos(tilt), dtype=dtype)], 1)
    K = intrinsics(coverage * image_size * distance, image_size, dtype)
    return ro.Camera.look_at(eyes, torch.zeros(views, 3, dtype=dtype),
                             torch.tensor(UP, dtype=dtype), K.expand(views, 3, 3),
                             (image_size, image_size))


def default_light(dtype=F64) -> ro.DirectionalLight:
    """The light of the ``"lambert"`` loss: from above the quad, off to one side."""
    return ro.DirectionalLight(torch.tensor([0.3, -0.5, -1.0], dtype=dtype),
                               torch.ones(3, dtype=dtype))


def render_views(color: torch.Tensor, displacement: torch.Tensor, frame: ro.ReliefFrame,
                 cams: ro.Camera, shading: str = "color", samples: int = 1
                 ) -> ro.RenderResult:
    """The views the loss compares: ``method="mesh"``, ``color`` or ``lambert`` shading.

    Args:
        color: ``(1, 3, H, W)`` colour map.
        displacement: ``(1, 1, H, W)`` in ``[0, 1]``.
        frame: the relief's frame.
        cams: ``V`` cameras.
        shading: ``"color"`` (the colour map as seen) or ``"lambert"`` (lit by
            :func:`default_light`: the normals, from the displacement's gradient, add
            shading cues).
        samples: sub-pixel samples per pixel (1, 4 or 16).

    Returns:
        :class:`reliefops.RenderResult` with ``color (V, 3, h, w)`` and ``mask (V, 1, h, w)``.
    """
    if shading not in ("color", "lambert"):
        _fail("shading", '"color" or "lambert"', shading)
    lights = {"lights": default_light(color.dtype)} if shading == "lambert" else {}
    # The torch engine always, as the optimisation's renders (which need a gradient) use:
    # the target is then rendered by the same arithmetic, and no compiled kernel is built.
    with ro.engines.forced("torch"):
        return ro.render(ro.ReliefTexture(color, displacement), frame, cams, method="mesh",
                         shading=shading, samples=samples, **lights)


# -- displacement recovery -------------------------------------------------------------------

class MultiscaleHeight(torch.nn.Module):
    """A displacement map as ``start`` plus bilinearly upsampled grids of 4, 8, ... texels.

    Why: a per-texel parameter gets a gradient only from the few pixels that see the
    texel, so Adam moves every texel on its own and the map turns rough before it turns
    right. The coarse grids move whole regions at once (a multigrid preconditioner); the
    finest grid, at full resolution, keeps every displacement map reachable.

    Args:
        size: texels per side of the map.
        start: the initial displacement everywhere.
        coarsest: texels per side of the coarsest grid.
        dtype: the parameters' dtype.
    """

    def __init__(self, size: int, start: float = 0.5, coarsest: int = 4, dtype=F64):
        super().__init__()
        if not isinstance(size, int) or size < 1:
            _fail("size", "a positive int of texels", size)
        if not 0.0 <= start <= 1.0:
            _fail("start", "a displacement in [0, 1]", start)
        levels = []
        level = min(coarsest, size)
        while level < size:
            levels.append(level)
            level *= 2
        levels.append(size)
        self.size, self.start = size, start
        self.levels = torch.nn.ParameterList(
            torch.nn.Parameter(torch.zeros(1, 1, n, n, dtype=dtype)) for n in levels)

    def forward(self) -> torch.Tensor:
        """``(1, 1, size, size)`` displacement, clamped into ``[0, 1]``."""
        total = self.start
        for grid in self.levels:
            if grid.shape[-1] != self.size:
                grid = nnf.interpolate(grid, size=(self.size, self.size), mode="bilinear",
                                       align_corners=False)
            total = total + grid
        return total.clamp(0.0, 1.0)


def covered_color_loss(rendered: ro.RenderResult, target: ro.RenderResult,
                       every_pixel: bool = False) -> torch.Tensor:
    """Mean squared colour difference over the pixels that both renders cover (or, with
    ``every_pixel``, over the whole images).

    Why only there: a pixel that one render covers and the other does not changes when the
    relief's outline moves, which with one sample per pixel has no gradient (the mask is a
    step); counted, such pixels would still pull the colour of the texels next to them (the
    border texels then rise to hide the background, in experiments).

    With ``samples > 1`` the renders' colour carries the outline's motion too (edge terms,
    ``docs/gradients.md``), which ``every_pixel`` lets the loss use; on the bump relief it
    did worse than the covered pixels alone (``docs/inverse.md``).

    Args:
        rendered: the current renders, ``color (V, C, h, w)``, ``mask (V, 1, h, w)``.
        target: the target renders, the same shapes.
        every_pixel: count every pixel, covered or not.

    Returns:
        A scalar.
    """
    if every_pixel:
        return ((rendered.color - target.color) ** 2).mean()
    both = (rendered.mask & target.mask).to(rendered.color.dtype)
    squared = (rendered.color - target.color) ** 2 * both
    return squared.sum() / (both.sum() * rendered.color.shape[1]).clamp_min(1)


def roughness(displacement: torch.Tensor) -> torch.Tensor:
    """The smoothness prior: the mean squared difference between neighbouring texels.

    Args:
        displacement: ``(B, 1, H, W)``.

    Returns:
        A scalar (0 for a constant map).
    """
    across = displacement[..., :, 1:] - displacement[..., :, :-1]
    down = displacement[..., 1:, :] - displacement[..., :-1, :]
    return (across ** 2).mean() + (down ** 2).mean()


def height_rmse(displacement: torch.Tensor, truth: torch.Tensor) -> float:
    """RMSE in displacement units: a fraction of the relief's height ``|frame.height|``."""
    return float(((displacement - truth) ** 2).mean().sqrt())


@dataclass
class HeightRecovery:
    """What :func:`recover_displacement` found.

    Attributes:
        displacement: ``(1, 1, H, W)`` the recovered map (detached).
        losses: the image loss before each step (the prior excluded).
        rmse: the height RMSE before each step and after the last (empty without ``truth``).
        seconds: wall time of the descent.
    """

    displacement: torch.Tensor
    losses: list[float] = field(default_factory=list)
    rmse: list[float] = field(default_factory=list)
    seconds: float = 0.0


def recover_displacement(color: torch.Tensor, frame: ro.ReliefFrame, cams: ro.Camera,
                         target: ro.RenderResult, steps: int = 300, lr: float = 0.01,
                         smoothness: float = 0.1, start: float = 0.5,
                         shading: str = "color", samples: int = 1,
                         every_pixel: bool = False,
                         truth: torch.Tensor | None = None) -> HeightRecovery:
    """Recover a displacement map from ``V`` views by gradient descent (Adam).

    Minimises ``covered_color_loss(render(d), target) + smoothness * roughness(d)`` over
    ``d = MultiscaleHeight(...)()``, starting from the constant ``start``.

    Args:
        color: ``(1, 3, H, W)`` the (known) colour map.
        frame: the relief's (known) frame.
        cams: the ``V`` (known) cameras of ``target``.
        target: the views to explain, from :func:`render_views`.
        steps: optimiser steps.
        lr: Adam's learning rate, in displacement units per step.
        smoothness: weight of :func:`roughness`.
        start: the flat start's displacement.
        shading: the shading of ``target`` (see :func:`render_views`).
        samples: sub-pixel samples per pixel of the renders.
        every_pixel: the loss counts every pixel (see :func:`covered_color_loss`).
        truth: optional ``(1, 1, H, W)`` true displacement, only to record the RMSE.

    Returns:
        :class:`HeightRecovery`.
    """
    if color.ndim != 4 or color.shape[0] != 1 or color.shape[-1] != color.shape[-2]:
        _fail("color", "a (1, C, S, S) square colour map", tuple(color.shape))
    if not isinstance(steps, int) or steps < 0:
        _fail("steps", "a non-negative int", steps)
    if target.color.shape[0] != cams.batch:
        _fail("target", f"{cams.batch} views (one per camera)", target.color.shape[0])
    model = MultiscaleHeight(color.shape[-1], start=start, dtype=color.dtype)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    found = HeightRecovery(model().detach())
    began = time.perf_counter()
    for _ in range(steps):
        optimiser.zero_grad()
        displacement = model()
        if truth is not None:
            found.rmse.append(height_rmse(displacement.detach(), truth))
        loss = covered_color_loss(render_views(color, displacement, frame, cams, shading,
                                               samples), target, every_pixel)
        (loss + smoothness * roughness(displacement)).backward()
        optimiser.step()
        found.losses.append(float(loss.detach()))
    found.seconds = time.perf_counter() - began
    found.displacement = model().detach()
    if truth is not None:
        found.rmse.append(height_rmse(found.displacement, truth))
    return found


# -- pose recovery ---------------------------------------------------------------------------

def rolled_look_at(eye: torch.Tensor, target: torch.Tensor, roll: torch.Tensor,
                   K: torch.Tensor, size: tuple[int, int]) -> ro.Camera:
    """``Camera.look_at(eye, target, UP)`` turned by ``roll`` radians about its axis.

    The pose parametrisation of :func:`recover_pose`: moving ``eye`` orbits the camera
    about ``target`` (the image centre stays put), which decouples the centre from the
    rotation far better than a rotation vector and a translation do (there, a small
    rotation and a sideways translation shift the image alike, and the descent crawls
    along that valley). ``target`` along the viewing ray is redundant (it does not change
    the camera), and harmless.

    Args:
        eye: ``(3,)`` the camera centre.
        target: ``(3,)`` the point at the image centre.
        roll: ``()`` radians about the viewing axis.
        K: ``(3, 3)`` intrinsics.
        size: ``(height, width)``.

    Returns:
        A :class:`reliefops.Camera` of batch 1, differentiable in all three.
    """
    base = ro.Camera.look_at(eye, target, torch.tensor(UP, dtype=eye.dtype), K, size)
    cos, sin, zero = torch.cos(roll), torch.sin(roll), torch.zeros_like(roll)
    about_axis = torch.stack([torch.stack([cos, -sin, zero]), torch.stack([sin, cos, zero]),
                              torch.stack([zero, zero, zero + 1])])
    R = about_axis @ base.R[0]
    return ro.Camera(K, R[None], -(R @ eye)[None], size)


def pyramid_loss(image: torch.Tensor, target: torch.Tensor, levels: int = 4) -> torch.Tensor:
    """Sum over ``levels`` 2x-averaged resolutions of the mean squared difference.

    The coarse levels see shifts longer than the colour map's shorter periods, which
    widens the basin of the pose descent.

    Args:
        image: ``(B, C, h, w)``.
        target: the same shape.
        levels: resolutions, the full one first.

    Returns:
        A scalar.
    """
    total = image.new_zeros(())
    for _ in range(levels):
        total = total + ((image - target) ** 2).mean()
        image, target = nnf.avg_pool2d(image, 2), nnf.avg_pool2d(target, 2)
    return total


def rotation_angle_deg(R: torch.Tensor, R_true: torch.Tensor) -> float:
    """The angle of ``R R_true^T`` in degrees (``(3, 3)`` each)."""
    cos = ((R @ R_true.T).trace() - 1) / 2
    return math.degrees(math.acos(float(cos.clamp(-1.0, 1.0))))


@dataclass
class PoseRecovery:
    """What :func:`recover_pose` found.

    Attributes:
        camera: the recovered :class:`reliefops.Camera` (detached).
        start: the starting camera.
        losses: the loss before each step.
        center_error: ``|C - C_true| / |C_true - target_true|`` before each step and after
            the last (empty without a true camera).
        rotation_error_deg: the rotation's error in degrees, likewise.
        seconds: wall time of the descent.
    """

    camera: ro.Camera
    start: ro.Camera
    losses: list[float] = field(default_factory=list)
    center_error: list[float] = field(default_factory=list)
    rotation_error_deg: list[float] = field(default_factory=list)
    seconds: float = 0.0


def perturbed_pose(eye: torch.Tensor, target: torch.Tensor, seed: int = 1,
                   center_fraction: float = 0.05, target_fraction: float = 0.02,
                   roll_deg: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A start for :func:`recover_pose`: ``eye`` moved by exactly ``center_fraction`` of
    the eye-to-target distance in a random direction, ``target`` by ``target_fraction``
    (which turns the viewing axis by about that many radians), and a roll.

    Returns:
        ``(eye (3,), target (3,), roll ())``.
    """
    generator = torch.Generator().manual_seed(seed)
    distance = (eye - target).norm()
    directions = torch.randn(2, 3, generator=generator, dtype=eye.dtype)
    directions = directions / directions.norm(dim=1, keepdim=True)
    return (eye + center_fraction * distance * directions[0],
            target + target_fraction * distance * directions[1],
            torch.tensor(math.radians(roll_deg), dtype=eye.dtype))


def recover_pose(tex: ro.ReliefTexture, frame: ro.ReliefFrame, view: torch.Tensor,
                 K: torch.Tensor, start: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                 steps: int = 150, lr: float = 0.02,
                 true_camera: ro.Camera | None = None,
                 true_target: torch.Tensor | None = None) -> PoseRecovery:
    """Recover a camera pose from one view of a known relief by gradient descent (Adam).

    Minimises :func:`pyramid_loss` between ``render(tex, frame, rolled_look_at(eye, target,
    roll))`` and ``view`` over ``eye``, ``target`` (world units, learning rate ``lr``) and
    ``roll`` (radians, ``lr`` divided by the eye-to-target distance: the same motion in the
    image).

    Args:
        tex: the known relief texture.
        frame: its frame.
        view: ``(1, C, h, w)`` the observed colour (the relief should fill it: with one
            sample per pixel, an outline's motion has no gradient).
        K: ``(3, 3)`` known intrinsics.
        start: ``(eye, target, roll)``, e.g. from :func:`perturbed_pose`.
        steps: optimiser steps.
        lr: Adam's learning rate (world units per step).
        true_camera, true_target: optional truth, only to record the errors.

    Returns:
        :class:`PoseRecovery`.
    """
    if view.ndim != 4 or view.shape[0] != 1:
        _fail("view", "a (1, C, h, w) image", tuple(view.shape))
    if not isinstance(steps, int) or steps < 0:
        _fail("steps", "a non-negative int", steps)
    size = (int(view.shape[-2]), int(view.shape[-1]))
    eye, target, roll = (x.detach().clone().requires_grad_() for x in start)
    distance = float((eye - target).detach().norm())
    optimiser = torch.optim.Adam([{"params": [eye, target], "lr": lr},
                                  {"params": [roll], "lr": lr / distance}])

    def record(camera: ro.Camera) -> None:
        if true_camera is None:
            return
        true_center = true_camera.center[0]
        reference = true_target if true_target is not None else torch.zeros_like(true_center)
        found.center_error.append(float((camera.center[0].detach() - true_center).norm()
                                        / (true_center - reference).norm()))
        found.rotation_error_deg.append(rotation_angle_deg(camera.R[0].detach(),
                                                           true_camera.R[0]))

    with torch.no_grad():
        first = rolled_look_at(eye, target, roll, K, size)
    found = PoseRecovery(camera=first, start=first)
    began = time.perf_counter()
    with ro.engines.forced("torch"):
        for _ in range(steps):
            optimiser.zero_grad()
            camera = rolled_look_at(eye, target, roll, K, size)
            record(camera)
            loss = pyramid_loss(ro.render(tex, frame, camera, method="mesh").color, view)
            loss.backward()
            optimiser.step()
            found.losses.append(float(loss.detach()))
    found.seconds = time.perf_counter() - began
    with torch.no_grad():
        found.camera = rolled_look_at(eye, target, roll, K, size)
    record(found.camera)
    return found


# -- pictures --------------------------------------------------------------------------------

# 3 x 5 pixel glyphs for the plot's tick labels, rows top to bottom.
_GLYPHS = {
    "0": ("111", "101", "101", "101", "111"), "1": ("010", "110", "010", "010", "111"),
    "2": ("111", "001", "111", "100", "111"), "3": ("111", "001", "111", "001", "111"),
    "4": ("101", "101", "111", "001", "001"), "5": ("111", "100", "111", "001", "111"),
    "6": ("111", "100", "111", "101", "111"), "7": ("111", "001", "010", "010", "010"),
    "8": ("111", "101", "111", "101", "111"), "9": ("111", "101", "111", "001", "111"),
    "e": ("000", "111", "111", "100", "111"), "-": ("000", "000", "111", "000", "000"),
}


def text_mask(text: str, scale: int = 2) -> torch.Tensor:
    """``(5 scale, (4 len - 1) scale)`` bool pixels of ``text`` (digits, ``e``, ``-``)."""
    unknown = sorted(set(text) - set(_GLYPHS))
    if unknown:
        _fail("text", f"only the characters {''.join(_GLYPHS)!r}", text)
    gap = torch.zeros(5, 1, dtype=torch.bool)
    parts = []
    for char in text:
        parts += [torch.tensor([[c == "1" for c in row] for row in _GLYPHS[char]]), gap]
    glyphs = torch.cat(parts[:-1], dim=1)
    return glyphs.repeat_interleave(scale, 0).repeat_interleave(scale, 1)


def _stamp(image: torch.Tensor, mask: torch.Tensor, top: int, left: int, rgb) -> None:
    """Paint ``mask`` into ``image (3, H, W)`` at ``(top, left)``, clipped to the image."""
    height, width = image.shape[-2:]
    top, left = max(0, min(top, height - mask.shape[0])), max(0, min(left, width - mask.shape[1]))
    region = image[:, top:top + mask.shape[0], left:left + mask.shape[1]]
    colour = torch.tensor(rgb, dtype=image.dtype).view(3, 1, 1)
    region.copy_(torch.where(mask[: region.shape[1], : region.shape[2]], colour, region))


def _polyline(image: torch.Tensor, x: torch.Tensor, y: torch.Tensor, rgb,
              width: int = 1) -> None:
    """Draw the polyline through pixel points ``(x, y)`` ``(N,)`` into ``image (3, H, W)``:
    every segment sampled at sub-pixel steps at once, ``width`` pixels thick."""
    if x.numel() == 1:
        x, y = x.repeat(2), y.repeat(2)
    length = ((x[1:] - x[:-1]) ** 2 + (y[1:] - y[:-1]) ** 2).sqrt()
    samples = int(length.max().ceil()) * 2 + 2
    along = torch.linspace(0, 1, samples, dtype=x.dtype)[None, :]
    xs = (x[:-1, None] + (x[1:] - x[:-1])[:, None] * along).reshape(-1)
    ys = (y[:-1, None] + (y[1:] - y[:-1])[:, None] * along).reshape(-1)
    offsets = torch.arange(width) - (width - 1) // 2
    cols = (xs.round().long()[:, None] + offsets[None, :]).reshape(-1)
    rows = (ys.round().long()[:, None].expand(-1, width)).reshape(-1)
    cols = torch.cat([cols, xs.round().long().repeat_interleave(width)])
    rows = torch.cat([rows, (ys.round().long()[:, None] + offsets[None, :]).reshape(-1)])
    keep = (rows >= 0) & (rows < image.shape[1]) & (cols >= 0) & (cols < image.shape[2])
    image[:, rows[keep], cols[keep]] = torch.tensor(rgb, dtype=image.dtype)[:, None]


CURVE_COLOURS = ((0.12, 0.35, 0.75), (0.85, 0.35, 0.1), (0.2, 0.6, 0.25), (0.55, 0.25, 0.6))


def loss_plot(curves: list[list[float]], colours=CURVE_COLOURS, width: int = 480,
              height: int = 300) -> torch.Tensor:
    """A log-scale plot of curves against the step: decade gridlines labelled ``1e-k``,
    step ticks labelled, one colour per curve.

    Args:
        curves: lists of positive values, one per step.
        colours: one ``(r, g, b)`` per curve, in order (default :data:`CURVE_COLOURS`).
        width, height: the picture's size in pixels.

    Returns:
        ``(3, height, width)`` float image in ``[0, 1]``, white background.
    """
    if not curves or len(curves) > len(colours) or any(len(c) == 0 for c in curves):
        _fail("curves", f"1 to {len(colours)} non-empty lists (one per colour)",
              [len(c) for c in curves])
    values = [torch.tensor(c, dtype=F64).clamp_min(1e-300) for c in curves]
    low = math.floor(min(float(v.min().log10()) for v in values))
    high = math.ceil(max(float(v.max().log10()) for v in values))
    high = max(high, low + 1)
    steps = max(len(c) for c in curves) - 1 or 1
    left, right, top, bottom = 44, width - 12, 10, height - 24
    image = torch.ones(3, height, width, dtype=F64)

    def to_x(step):
        return left + (right - left) * step / steps

    def to_y(log_value):
        return bottom - (bottom - top) * (log_value - low) / (high - low)

    # decade gridlines and labels
    for decade in range(low, high + 1):
        row = round(to_y(decade))
        image[:, row, left:right + 1] = 0.85
        _stamp(image, text_mask(f"1e{decade}"), row - 5, 2, (0.0, 0.0, 0.0))
    # step ticks: 0 and multiples of a round spacing
    spacing = 10 ** math.floor(math.log10(steps))
    spacing = spacing * 5 if steps / spacing > 5 else spacing
    for step in range(0, steps + 1, spacing):
        col = round(to_x(step))
        image[:, bottom:bottom + 5, col] = 0.0
        label = text_mask(str(step))
        _stamp(image, label, bottom + 8, col - label.shape[1] // 2, (0.0, 0.0, 0.0))
    for value, colour in zip(values, colours[:len(values)], strict=True):
        x = torch.tensor([to_x(s) for s in range(len(value))], dtype=F64)
        _polyline(image, x, to_y(value.log10()), colour, width=2)
    image[:, top:bottom + 1, left] = 0.0      # axes last, over the curves' ends
    image[:, bottom, left:right + 1] = 0.0
    return image


# A perceptually ordered ramp (dark blue - teal - green - yellow), viridis-like.
_RAMP = torch.tensor([[0.27, 0.00, 0.33], [0.23, 0.32, 0.55], [0.13, 0.57, 0.55],
                      [0.37, 0.79, 0.38], [0.99, 0.91, 0.14]], dtype=F64)


def false_colour(values: torch.Tensor, low: float = 0.0, high: float = 1.0,
                 scale: int = 4) -> torch.Tensor:
    """``(1, 1, H, W)`` values mapped through a viridis-like ramp over ``[low, high]``,
    each texel ``scale`` x ``scale`` pixels: ``(3, scale H, scale W)``."""
    if values.ndim != 4 or values.shape[:2] != (1, 1):
        _fail("values", "a (1, 1, H, W) map", tuple(values.shape))
    where = ((values[0, 0].double() - low) / (high - low)).clamp(0, 1) * (len(_RAMP) - 1)
    below = where.floor().long().clamp(max=len(_RAMP) - 2)
    fraction = (where - below)[..., None]
    rgb = _RAMP[below] * (1 - fraction) + _RAMP[below + 1] * fraction
    return rgb.permute(2, 0, 1).repeat_interleave(scale, 1).repeat_interleave(scale, 2)


def side_by_side(images: list[torch.Tensor], gap: int = 4, axis: int = -1) -> torch.Tensor:
    """``(3, H, W)`` images of one height (``axis=-1``) or width (``axis=-2``) with white
    gaps between them."""
    shape = list(images[0].shape)
    shape[axis] = gap
    pad = torch.ones(shape, dtype=images[0].dtype)
    parts = []
    for image in images:
        parts += [image.to(pad.dtype), pad]
    return torch.cat(parts[:-1], dim=axis)


def views_picture(views: ro.RenderResult, background: float = 1.0) -> torch.Tensor:
    """``V`` renders in a row over a plain background: ``(3, h, V w + gaps)``."""
    over = torch.where(views.mask, views.color, torch.full_like(views.color, background))
    return side_by_side(list(over.clamp(0, 1)))


# -- the experiments -------------------------------------------------------------------------

@dataclass
class HeightExperiment:
    """One displacement recovery and what it needs for its pictures."""

    name: str
    truth: torch.Tensor
    color: torch.Tensor
    frame: ro.ReliefFrame
    cams: ro.Camera
    target: ro.RenderResult
    found: HeightRecovery
    views: int
    image_size: int


def height_experiment(relief_size: int, views: int, image_size: int, steps: int,
                      shading: str = "color", samples: int = 1, lr: float = 0.01,
                      smoothness: float = 0.1, tilt_deg: float = 35.0,
                      every_pixel: bool = False) -> HeightExperiment:
    """Render the target views of :func:`bump_relief` and recover it from them."""
    truth, color = bump_relief(relief_size), wave_texture(relief_size)
    frame, cams = relief_frame(), ring_cameras(views, image_size, tilt_deg)
    with torch.no_grad():
        target = render_views(color, truth, frame, cams, shading, samples)
    found = recover_displacement(color, frame, cams, target, steps=steps, lr=lr,
                                 smoothness=smoothness, shading=shading, samples=samples,
                                 every_pixel=every_pixel, truth=truth)
    name = (f"{relief_size}x{relief_size}, {shading}" + (f", {samples} spp" if samples > 1
                                                          else "")
            + (", every pixel" if every_pixel else ""))
    return HeightExperiment(name, truth, color, frame, cams, target, found, views, image_size)


@dataclass
class PoseExperiment:
    """One pose recovery and what it needs for its pictures."""

    tex: ro.ReliefTexture
    frame: ro.ReliefFrame
    true_camera: ro.Camera
    view: torch.Tensor
    found: PoseRecovery


def pose_experiment(relief_size: int = 32, image_size: int = 64, steps: int = 150,
                    lr: float = 0.02, seed: int = 1) -> PoseExperiment:
    """One view, filled by the relief, from an oblique eye; the start 5% off."""
    tex = ro.ReliefTexture(wave_texture(relief_size), bump_relief(relief_size))
    frame = relief_frame()
    eye, target = torch.tensor([0.7, -0.5, -1.8], dtype=F64), torch.zeros(3, dtype=F64)
    # a narrow view (about half the quad): the relief fills it from every pose
    # the descent passes through
    K = intrinsics(4.0 * image_size, image_size)
    true_camera = ro.Camera.look_at(eye, target, torch.tensor(UP, dtype=F64), K,
                                    (image_size, image_size))
    with torch.no_grad(), ro.engines.forced("torch"):
        seen = ro.render(tex, frame, true_camera, method="mesh")
    if not bool(seen.mask.all()):
        _fail("image_size", "a view the relief fills", "a view with background")
    found = recover_pose(tex, frame, seen.color, K, perturbed_pose(eye, target, seed),
                         steps=steps, lr=lr, true_camera=true_camera, true_target=target)
    return PoseExperiment(tex, frame, true_camera, seen.color, found)


def height_pictures(experiments: list[HeightExperiment], out: Path) -> list[Path]:
    """``inverse_heights.png`` (per experiment: truth, start, result, 10 x |error|),
    ``inverse_views.png`` (the first experiment's target, start and result views) and
    ``inverse_loss.png`` (the first two experiments' loss and RMSE curves)."""
    rows = []
    for experiment in experiments:
        scale = max(1, 128 // experiment.truth.shape[-1])
        start = torch.full_like(experiment.truth, 0.5)
        error = (experiment.found.displacement - experiment.truth).abs() * 10
        rows.append(side_by_side([false_colour(m, scale=scale) for m in
                                  (experiment.truth, start, experiment.found.displacement,
                                   error)]))
    written = [write_image(out / "inverse_heights.png", side_by_side(rows, axis=-2))]
    first = experiments[0]
    with torch.no_grad():
        start_views = render_views(first.color, torch.full_like(first.truth, 0.5),
                                   first.frame, first.cams)
        result_views = render_views(first.color, first.found.displacement, first.frame,
                                    first.cams)
    written.append(write_image(out / "inverse_views.png", side_by_side(
        [views_picture(v) for v in (first.target, start_views, result_views)], axis=-2)))
    # the first two experiments' image loss (blue, orange) and height RMSE (green, purple)
    shown = experiments[:2]
    colours = CURVE_COLOURS[:len(shown)] + CURVE_COLOURS[2:2 + len(shown)]
    written.append(write_image(out / "inverse_loss.png", loss_plot(
        [e.found.losses for e in shown] + [e.found.rmse for e in shown], colours)))
    return written


def pose_picture(experiment: PoseExperiment, out: Path) -> Path:
    """``inverse_pose.png``: the observed view, the start's view, the recovered view, and
    4 x |difference| of the start and of the result, each pixel 2 x 2."""
    found = experiment.found
    with torch.no_grad(), ro.engines.forced("torch"):
        start = ro.render(experiment.tex, experiment.frame, found.start, method="mesh").color
        end = ro.render(experiment.tex, experiment.frame, found.camera, method="mesh").color
    images = [experiment.view, start, end, (start - experiment.view).abs() * 4,
              (end - experiment.view).abs() * 4]
    return write_image(out / "inverse_pose.png", side_by_side(
        [im[0].clamp(0, 1).repeat_interleave(2, -1).repeat_interleave(2, -2) for im in images]))


def figures_table(experiments: list[HeightExperiment], pose: PoseExperiment | None) -> str:
    """The measured figures as a Markdown table (heights) and one line (pose)."""
    lines = ["| relief | loss | views x image | steps | RMSE start | RMSE end "
             "| steps to RMSE <= 0.02 | wall time |",
             "|---|---|---|---|---|---|---|---|"]
    for e in experiments:
        rmse = e.found.rmse
        reached = next((i for i, r in enumerate(rmse) if r <= 0.02), None)
        lines.append(f"| {e.name.split(',')[0]} | {e.name.split(', ', 1)[1]} "
                     f"| {e.views} x {e.image_size}x{e.image_size} | {len(e.found.losses)} "
                     f"| {rmse[0]:.4f} | {rmse[-1]:.4f} "
                     f"| {reached if reached is not None else '-'} "
                     f"| {e.found.seconds:.1f} s |")
    if pose is not None:
        found = pose.found
        reached = next((i for i, c in enumerate(found.center_error) if c <= 0.01), None)
        lines += ["", "| pose | start | end | steps to <= 1% | wall time |",
                  "|---|---|---|---|---|",
                  f"| centre error / distance | {found.center_error[0]:.4f} "
                  f"| {found.center_error[-1]:.2e} | {reached} | {found.seconds:.1f} s |",
                  f"| rotation error | {found.rotation_error_deg[0]:.2f} deg "
                  f"| {found.rotation_error_deg[-1]:.4f} deg | | |"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the pictures")
    parser.add_argument("--steps", type=int, default=300, help="displacement steps")
    parser.add_argument("--pose-steps", type=int, default=150)
    parser.add_argument("--quick", action="store_true",
                        help="16x16 relief, 4 views of 32x32, 60 steps; pose: 100 steps (seconds)")
    parser.add_argument("--extra", action="store_true",
                        help="also a lambert loss, and 4 samples per pixel with the covered "
                        "pixels and with every pixel in the loss (32x32 relief)")
    # One thread by default: these renders are small (a 64 x 64 view is a few thousand
    # triangles), and on a machine shared with other jobs torch's intra-op pool of 2 was
    # 4 to 7 times slower per step than one thread, in measurements.
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    if args.threads < 1:
        _fail("--threads", "a positive int", args.threads)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.quick:
        experiments = [height_experiment(16, 4, 32, 60)]
        pose = pose_experiment(16, 32, 100)
    else:
        experiments = [height_experiment(32, 8, 64, args.steps),
                       height_experiment(64, 8, 128, args.steps)]
        if args.extra:
            experiments += [height_experiment(32, 8, 64, args.steps, shading="lambert"),
                            height_experiment(32, 8, 64, args.steps, samples=4),
                            height_experiment(32, 8, 64, args.steps, samples=4,
                                              every_pixel=True)]
        pose = pose_experiment(32, 64, args.pose_steps)
    written = height_pictures(experiments, args.out) + [pose_picture(pose, args.out)]
    print(figures_table(experiments, pose))
    print("\n".join(f"wrote {path}" for path in written))


if __name__ == "__main__":
    main()
