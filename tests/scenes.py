"""Deterministic test scenes for relief rendering, and the figures that compare renders.

Every scene is a textured height field (colour with detail: smooth coloured noise plus a soft
grid, so that a wrong source texel shows), a frame and a batch of cameras framing the whole
relief.  Scenes are parameterised by texture size and magnification (pixels per texel at the
quad's centre) so that tests use small versions (32-64 texels) and benchmarks/fidelity.py
large ones (100-250 texels at 1-2x).

Convention:
    Images ``(B, C, H, W)``; texel ``(row i, col j)`` at ``(u, v) = (j + 0.5, i + 0.5)``;
    cameras follow OpenCV (``x_cam = R X + t``, +y down, pixel centres at integers).  A scene's
    cameras are a batch of ``B`` views of one texture (batch 1, broadcast).

Example:
    >>> from tests.scenes import scene, SCENES
    >>> s = scene("bumps", size=32)
    >>> s.tex.size, s.cam.batch
    ((32, 32), 2)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

import reliefops as ro
from reliefops.types import Camera, ReliefFrame, ReliefTexture
from tests.groundtruth import raymarch

__all__ = [
    "Scene",
    "SCENES",
    "scene",
    "all_scenes",
    "color_texture",
    "orbit_camera",
    "stack_cameras",
    "rotation",
    "psnr",
    "iou",
    "speckle_count",
    "depth_relative_error",
    "compare",
]


@dataclass
class Scene:
    """A relief texture, its frame and a batch of cameras.

    Attributes:
        name: short identifier.
        tex: :class:`ReliefTexture` (batch 1).
        frame: :class:`ReliefFrame` (batch 1).
        cam: :class:`Camera` (batch ``B``: the views).
        notes: what the scene exercises.
        tags: labels (``"grazing"``, ``"epipole_inside"``, ``"overhang"``...).
    """

    name: str
    tex: ReliefTexture
    frame: ReliefFrame
    cam: Camera
    notes: str = ""
    tags: tuple[str, ...] = field(default_factory=tuple)


# -- geometry helpers ---------------------------------------------------------------------


def rotation(axis, angle_deg: float, dtype=torch.float64) -> torch.Tensor:
    """Rodrigues rotation ``(3, 3)`` about ``axis`` by ``angle_deg`` degrees."""
    axis = torch.as_tensor(axis, dtype=dtype)
    x, y, z = (axis / axis.norm()).tolist()
    skew = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=dtype)
    angle = math.radians(angle_deg)
    return torch.eye(3, dtype=dtype) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def stack_cameras(cams: list[Camera]) -> Camera:
    """One batched camera from several of the same image size."""
    return Camera(torch.cat([c.K for c in cams]), torch.cat([c.R for c in cams]),
                  torch.cat([c.t for c in cams]), cams[0].size)


def stack_objects(objects: list[ro.ReliefObject]) -> ro.ReliefObject:
    """One batched relief object from several of batch 1 with faces of the same sizes
    (every face with a mask and offsets, as object_from_sdf builds them)."""
    faces = [ReliefTexture(torch.cat([f.color for f in same]),
                           torch.cat([f.displacement for f in same]), None,
                           torch.cat([f.mask for f in same]), torch.cat([f.offset for f in same]))
             for same in zip(*(o.faces for o in objects), strict=True)]
    return ro.ReliefObject(torch.cat([o.center for o in objects]),
                           torch.cat([o.half_extents for o in objects]),
                           torch.cat([o.rotation for o in objects]), faces)


def orbit_camera(frame: ReliefFrame, tex_size: tuple[int, int], azimuth: float,
                 elevation: float, distance: float, magnification: float = 1.0,
                 roll: float = 0.0, target=(0.5, 0.5, 0.3), border: int = 3,
                 max_size: int | None = None) -> Camera:
    """A camera on a sphere around a point of the relief, framing the whole relief box.

    Args:
        frame: the relief's frame (batch 1).
        tex_size: ``(H, W)`` in texels.
        azimuth: degrees in the base plane, from ``u_axis`` towards ``v_axis``.
        elevation: degrees above the base plane (towards ``height``).
        distance: from the target, in units of the quad's ``u_axis`` length.
        magnification: pixels per texel (along ``u``) at the target's distance.
        roll: degrees of rotation of the image about the viewing axis.
        target: the point looked at, as fractions ``(u / W, v / H, d)``.
        border: pixels kept free around the relief box's projection.
        max_size: the longest image side allowed (the focal length shrinks to fit).

    Returns:
        a float64 :class:`Camera` whose image holds the projection of the relief's bounding
        box (quad at ``d = 0`` and ``d = 1``) with ``border`` pixels to spare.
    """
    height, width = tex_size
    o, ua, va, f = (x[0].double() for x in (frame.origin, frame.u_axis, frame.v_axis,
                                            frame.height))
    normal = frame.normal[0].double()
    quad = ua.norm()
    e1 = ua / quad
    e2 = va - (va @ e1) * e1  # in-plane, towards v_axis
    e2 = e2 / e2.norm()
    tgt = o + target[0] * ua + target[1] * va + target[2] * f
    az, el = math.radians(azimuth), math.radians(elevation)
    direction = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * normal
    eye = tgt + distance * float(quad) * direction
    up = normal if elevation < 80 else -(math.cos(az) * e1 + math.sin(az) * e2)
    base = Camera.look_at(eye, tgt, up, torch.eye(3, dtype=torch.float64), size=(1, 1))
    roll_m = rotation([0.0, 0.0, 1.0], roll)
    R = roll_m @ base.R[0]
    t = roll_m @ base.t[0]
    focal = magnification * distance * width  # texel = quad / W seen at distance*quad
    corners = torch.stack([o + i * ua + j * va + k * f
                           for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    cam_pts = corners @ R.T + t
    if bool((cam_pts[:, 2] <= 0).any()):
        raise ValueError("orbit_camera: the relief box is not entirely in front of the camera")
    xy = cam_pts[:, :2] / cam_pts[:, 2:3]
    lo, hi = xy.min(0).values, xy.max(0).values
    if max_size is not None:
        longest = float((hi - lo).max()) * focal + 2 * border
        if longest > max_size:
            focal *= (max_size - 2 * border) / (longest - 2 * border)
    # The box's extreme points land 0.41 px off the pixel grid: a pixel centre exactly on a
    # silhouette edge would be a tie that no renderer is obliged to break like the truth.
    size_wh = torch.ceil((hi - lo) * focal + 0.41).long() + 2 * border
    principal = -lo * focal + border + 0.41
    K = torch.tensor([[focal, 0.0, float(principal[0])], [0.0, focal, float(principal[1])],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    return Camera(K, R, t, size=(int(size_wh[1]), int(size_wh[0])))


def _union_cameras(cams: list[Camera]) -> Camera:
    """Batch cameras framed independently: one common image size (the largest), each view's
    principal point shifted so its framing is centred in the common image."""
    h = max(c.size[0] for c in cams)
    w = max(c.size[1] for c in cams)
    Ks = []
    for c in cams:
        K = c.K.clone()
        K[:, 0, 2] += (w - c.size[1]) / 2
        K[:, 1, 2] += (h - c.size[0]) / 2
        Ks.append(K)
    return Camera(torch.cat(Ks), torch.cat([c.R for c in cams]), torch.cat([c.t for c in cams]),
                  (h, w))


# -- textures -----------------------------------------------------------------------------


def _grid01(height: int, width: int):
    """Texel centres as fractions ``(x, y)`` of the quad, each ``(H, W)`` float64."""
    y = (torch.arange(height, dtype=torch.float64) + 0.5) / height
    x = (torch.arange(width, dtype=torch.float64) + 0.5) / width
    return torch.meshgrid(x, y, indexing="xy")


def _smooth_noise(generator, channels, height, width, cells):
    """Band-limited noise: random values on a coarse grid, bicubically upsampled."""
    coarse = torch.rand(1, channels, cells + 3, cells + 3, generator=generator,
                        dtype=torch.float64)
    up = F.interpolate(coarse, size=(height + 2 * height // cells, width + 2 * width // cells),
                       mode="bicubic", align_corners=False)
    top, left = height // cells, width // cells
    return up[..., top:top + height, left:left + width]


def color_texture(height: int, width: int, seed: int = 0, grid: int = 8) -> torch.Tensor:
    """A detailed colour texture ``(1, 3, H, W)`` in ``[0, 1]``: smooth coloured noise at two
    scales plus soft dark grid lines every ``grid`` texels (about 1.5 texels wide)."""
    gen = torch.Generator().manual_seed(seed)
    base = 0.2 + 0.6 * _smooth_noise(gen, 3, height, width, 4)
    detail = 0.15 * (_smooth_noise(gen, 3, height, width, max(4, min(height, width) // 6))
                     - 0.5)
    ii, jj = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                            torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")

    def line(x):  # distance to the nearest grid line, then a soft profile
        dist = torch.remainder(x, grid)
        dist = torch.minimum(dist, grid - dist)
        return torch.exp(-0.5 * (dist / 0.75) ** 2)

    lines = torch.maximum(line(ii), line(jj))
    color = (base + detail) * (1 - 0.45 * lines)
    return color.clamp(0.0, 1.0)


def _gaussians(x, y, params):
    out = torch.zeros_like(x)
    for cx, cy, sigma, amp in params:
        out = out + amp * torch.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))
    return out


def _box(x, y, x0, x1, y0, y1):
    return ((x >= x0) & (x < x1) & (y >= y0) & (y < y1)).to(torch.float64)


def displacement_map(kind: str, height: int, width: int) -> torch.Tensor:
    """A named displacement ``(1, 1, H, W)`` in ``[0, 1]``.

    kinds: ``"bumps"`` (smooth gaussians), ``"steps"`` (terraces, a thin wall, a pit),
    ``"pillars"`` (thin 1-2 texel pillars to full height on a low base), ``"pillar"`` (one
    thin tall pillar), ``"plateau"`` (a full-height plateau along the ``v = 0`` edge with a
    bump), ``"mixed"`` (bumps on terraces).
    """
    x, y = _grid01(height, width)
    if kind == "bumps":
        d = _gaussians(x, y, [(0.3, 0.35, 0.12, 0.9), (0.7, 0.3, 0.08, 0.7),
                              (0.55, 0.7, 0.15, 0.8), (0.2, 0.8, 0.07, 0.5),
                              (0.85, 0.75, 0.06, 0.6)])
    elif kind == "steps":
        d = 0.15 + 0.3 * _box(x, y, 0.15, 0.55, 0.1, 0.5) + 0.3 * _box(x, y, 0.3, 0.45, 0.2, 0.4)
        d = d + 0.75 * _box(x, y, 0.6, 0.6 + 2.0 / width, 0.15, 0.85)  # a 2-texel thin wall
        d = d - 0.15 * _box(x, y, 0.2, 0.45, 0.65, 0.85)  # a pit down to the base
    elif kind in ("pillars", "pillar"):
        d = torch.full_like(x, 0.05)
        sites = [(0.5, 0.5, 2)] if kind == "pillar" else [
            (0.25, 0.3, 1), (0.5, 0.5, 2), (0.75, 0.35, 1), (0.35, 0.75, 2), (0.7, 0.75, 1)]
        for cx, cy, size in sites:
            j0, i0 = int(cx * width), int(cy * height)
            d[i0:i0 + size, j0:j0 + size] = 1.0
    elif kind == "plateau":
        d = 0.1 + 0.3 * _gaussians(x, y, [(0.5, 0.7, 0.15, 1.0)])
        d = torch.where(y < 0.3, torch.ones_like(d), d)
    elif kind == "mixed":
        d = 0.1 + 0.35 * _box(x, y, 0.1, 0.6, 0.5, 0.9)
        d = d + _gaussians(x, y, [(0.7, 0.3, 0.1, 0.5), (0.35, 0.7, 0.08, 0.4)])
    else:
        raise ValueError(f"displacement_map: unknown kind {kind!r}")
    return d.clamp(0.0, 1.0)[None, None]


# -- the scenes ---------------------------------------------------------------------------


def _texture(kind, height, width, seed):
    return ReliefTexture(color_texture(height, width, seed=seed),
                         displacement_map(kind, height, width))


def _axis_frame(aspect=1.0, height_scale=0.25):
    return ReliefFrame.from_quad(torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64),
                                 (1.0 * aspect, 1.0), height_scale=height_scale)


def _tilted_frame(aspect=1.0, height_scale=0.25):
    rot = rotation([0.4, -1.0, 0.7], 50.0)
    return ReliefFrame.from_quad(torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64),
                                 (1.0 * aspect, 1.0), height_scale=height_scale, rotation=rot)


# name -> (displacement kind, aspect W/H, tilted frame, views (az, el, dist, roll), tags, notes)
_SPECS = {
    "bumps": ("bumps", 1.0, False, [(30, 45, 2.2, 0), (200, 60, 2.0, 0)], (),
              "smooth gaussian bumps, two oblique views"),
    "steps": ("steps", 1.0, False, [(60, 35, 2.2, 0), (250, 50, 2.0, 0)], ("sharp",),
              "terraces, a thin wall and a pit: sharp steps seen from both sides"),
    "pillars": ("pillars", 1.0, False, [(20, 35, 2.2, 0), (135, 55, 2.0, 0)], ("sharp", "thin"),
                "thin 1-2 texel pillars to full height (0.4 of the quad)"),
    "pillar_oblique": ("pillar", 1.0, False, [(10, 25, 2.2, 0)], ("sharp", "thin"),
                       "one thin (2 texel) tall pillar seen obliquely: two_pass loses it"),
    "plateau_edge": ("plateau", 1.0, False, [(90, 25, 2.2, 0), (70, 35, 2.0, 0)],
                     ("overhang",), "a full-height plateau on the v = 0 edge seen from the far "
                     "side: it projects beyond the quad (needs margin='auto')"),
    "nonsquare": ("mixed", 1.5, False, [(120, 40, 2.0, 0), (300, 50, 2.0, 0)], ("nonsquare",),
                  "a 3:2 texture (W = 1.5 H) of bumps on terraces"),
    "tilted_rolled": ("mixed", 1.0, True, [(40, 40, 2.2, 30), (230, 55, 2.0, -65)],
                      ("tilted", "rolled"), "frame off every world axis, rolled cameras"),
    "grazing": ("bumps", 1.0, True, [(15, 16, 2.5, 0), (160, 19, 2.5, 10)], ("grazing",),
                "grazing views at 16 and 19 degrees elevation"),
    "epipole_inside": ("steps", 1.0, False, [(30, 74, 1.1, 0), (220, 78, 0.9, 20)],
                       ("epipole_inside",), "camera above the quad: the epipole lies inside "
                       "the texture (the pre-warp's radial scaling centre is in view)"),
}

# The frame's height vector as a fraction of the quad's height (default 0.25).
_HEIGHT_SCALE = {"pillars": 0.4, "pillar_oblique": 0.4, "epipole_inside": 0.35, "steps": 0.3}

SCENES = tuple(_SPECS)


def scene(name: str, size: int = 48, magnification: float = 1.0,
          max_view: int | None = None, seed: int = 0) -> Scene:
    """Build the named scene (see :data:`SCENES`).

    Args:
        name: one of :data:`SCENES`.
        size: the texture's height ``H`` in texels (``W = H * aspect``).
        magnification: pixels per texel at the look-at point.
        max_view: the longest image side allowed.
        seed: colour texture seed.
    """
    if name not in _SPECS:
        raise ValueError(f"scene: unknown scene {name!r}; choose one of {', '.join(SCENES)}")
    kind, aspect, tilted, views, tags, notes = _SPECS[name]
    height, width = size, int(round(size * aspect))
    tex = _texture(kind, height, width, seed)
    relief = _HEIGHT_SCALE.get(name, 0.25)
    frame = (_tilted_frame if tilted else _axis_frame)(aspect, relief)
    cams = [orbit_camera(frame, (height, width), az, el, dist, magnification, roll,
                         max_size=max_view) for az, el, dist, roll in views]
    return Scene(name, tex, frame, _union_cameras(cams), notes, tags)


def all_scenes(size: int = 48, magnification: float = 1.0, max_view: int | None = None):
    """Every scene of :data:`SCENES` at one size."""
    return [scene(n, size, magnification, max_view) for n in SCENES]


# -- figures ------------------------------------------------------------------------------


def _common(mask, *others):
    m = mask.bool()
    for o in others:
        m = m & o.bool()
    return m


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor, peak: float = 1.0) -> torch.Tensor:
    """Per-view PSNR ``(B,)`` in dB of images ``(B, C, h, w)`` over ``mask`` ``(B, 1, h, w)``.

    ``10 log10(peak^2 / MSE)``, the MSE over the masked pixels and all channels; ``+inf`` for
    identical images, NaN for an empty mask.
    """
    m = mask.to(torch.float64)
    err = ((a.double() - b.double()) ** 2 * m).sum(dim=(1, 2, 3))
    count = m.sum(dim=(1, 2, 3)) * a.shape[1]
    mse = err / count
    return 10 * torch.log10(peak**2 / mse)


def speckle_count(image: torch.Tensor, mask: torch.Tensor, threshold: float = 0.25
                  ) -> torch.Tensor:
    """Per-view count ``(B,)`` of speckles: pixels of ``image`` ``(B, C, h, w)`` differing
    from the median of their 3 x 3 neighbourhood by more than ``threshold`` (in any channel),
    counted where the whole neighbourhood lies inside ``mask`` ``(B, 1, h, w)`` (silhouettes
    are the coverage's business, not the shading's)."""
    B, C, h, w = image.shape
    patches = F.unfold(image.double().reshape(B * C, 1, h, w), 3, padding=1)
    median = patches.reshape(B, C, 9, h, w).median(2).values
    off = (image.double() - median).abs().amax(1, keepdim=True) > threshold
    inside = F.max_pool2d((~mask.bool()).double(), 3, stride=1, padding=1) == 0
    return (off & inside).sum(dim=(1, 2, 3))


def iou(m1: torch.Tensor, m2: torch.Tensor) -> torch.Tensor:
    """Per-view intersection over union ``(B,)`` of two masks ``(B, 1, h, w)`` (1 if both are
    empty)."""
    inter = (m1.bool() & m2.bool()).sum(dim=(1, 2, 3)).double()
    union = (m1.bool() | m2.bool()).sum(dim=(1, 2, 3)).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))


def depth_relative_error(depth: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor,
                         q: float = 0.5) -> torch.Tensor:
    """Per-view quantile ``q`` (default the median) ``(B,)`` of ``|depth - truth| / truth`` over
    ``mask``; NaN for an empty mask."""
    rel = ((depth.double() - truth.double()).abs() / truth.double()).flatten(1)
    keep = mask.bool().flatten(1)
    rel = torch.where(keep, rel, torch.full_like(rel, math.nan))
    return torch.nanquantile(rel, q, dim=1)


def compare(result, truth) -> dict[str, torch.Tensor]:
    """The fidelity figures of a render against the truth, each ``(B,)``: ``psnr`` (dB, over
    pixels both cover), ``iou`` (masks), ``depth_median`` and ``depth_p99`` (relative depth
    error over common pixels), ``coverage`` (common pixels / truth pixels)."""
    both = _common(result.mask, truth.mask)
    return {
        "psnr": psnr(result.color, truth.color, both),
        "iou": iou(result.mask, truth.mask),
        "depth_median": depth_relative_error(result.depth, truth.depth, both),
        "depth_p99": depth_relative_error(result.depth, truth.depth, both, 0.99),
        "coverage": both.sum(dim=(1, 2, 3)).double()
        / truth.mask.sum(dim=(1, 2, 3)).double().clamp_min(1),
    }


def check_against_truth_and_mesh(method: str, psnr_min: float, coords_median_max: float,
                                 name: str = "bumps", size: int = 40) -> None:
    """Render a scene with ``method`` and assert its figures against the ray-traced truth
    (every view at least ``psnr_min`` dB, IoU >= 0.98, median depth error <= 5e-4) and its
    agreement with ``mesh`` (masks differing on < 3 % of mesh's pixels, median source
    coordinate difference below ``coords_median_max`` texels)."""
    sc = scene(name, size=size)
    truth = raymarch(sc.tex, sc.frame, sc.cam)
    out = ro.render(sc.tex, sc.frame, sc.cam, method=method)
    mesh = ro.render(sc.tex, sc.frame, sc.cam, method="mesh")
    got = compare(out, truth)
    assert bool((got["psnr"] >= psnr_min).all()), got
    assert bool((got["iou"] >= 0.98).all()), got
    assert bool((got["depth_median"] <= 5e-4).all()), got
    both = out.mask & mesh.mask
    assert float((out.mask ^ mesh.mask).float().sum() / mesh.mask.float().sum()) < 0.03
    coords_error = (out.coords - mesh.coords).abs().amax(1, keepdim=True)[both]
    assert float(coords_error.median()) < coords_median_max
