"""Re-project frame t of an RGB-D sequence into frame t+1 and compare with the real t+1.

The sequence is rendered by reliefops itself (no dataset download): a relief texture seen
by a camera that orbits it, each frame an RGB-D image (colour plus camera-z depth, 0 where
nothing is seen) with the camera's pose.  Each frame t is warped into camera t+1 by
``ro.warp_frame`` and by ``cv2.warpFrame``, and compared with frame t+1 on the pixels the
warp draws: PSNR (dB) and the share of frame t+1's surface pixels it covers.  The holes
that remain are disocclusions: what camera t+1 sees and camera t does not.

Run: ``python examples/rgbd_sequence.py [--frames N] [--size S]``.
"""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np
import torch

import reliefops as ro


def relief(size: int) -> ro.ReliefTexture:
    """Bumps, a plateau and a pillar, with a checker and stripes to see misplacements."""
    v, u = torch.meshgrid((torch.arange(size) + 0.5) / size, (torch.arange(size) + 0.5) / size,
                          indexing="ij")
    disp = 0.25 + 0.15 * torch.sin(2 * math.pi * 2 * u) * torch.cos(2 * math.pi * 1.5 * v)
    disp = torch.where(((u - 0.68).abs() < 0.14) & ((v - 0.32).abs() < 0.12), 0.7, disp)
    disp = torch.where((u - 0.3) ** 2 + (v - 0.7) ** 2 < 0.045 ** 2, 0.95, disp)
    checker = (torch.floor(u * 8) + torch.floor(v * 8)) % 2
    stripes = 0.5 + 0.5 * torch.sin(2 * math.pi * 12 * (u + 0.5 * v))
    color = torch.stack([0.25 + 0.5 * u + 0.2 * checker, 0.2 + 0.5 * v * stripes,
                         0.3 + 0.4 * (1 - u) * (1 - v) + 0.25 * disp]).clamp(0, 1)
    return ro.ReliefTexture(color[None], disp[None, None])


def cameras(frames: int, size: int) -> ro.Camera:
    """A camera orbiting the quad at 35 degrees from its normal, 12 degrees per frame."""
    focal = 1.2 * size
    K = torch.tensor([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]])
    eyes = []
    for t in range(frames):
        az, tilt = math.radians(20 + 12 * t), math.radians(35)
        eyes.append([1.6 * math.sin(tilt) * math.cos(az), 1.6 * math.sin(tilt) * math.sin(az),
                     -1.6 * math.cos(tilt)])
    return ro.Camera.look_at(torch.tensor(eyes), torch.zeros(3), torch.tensor([0.0, -1, 0]),
                             K, (size, size))


def pose(cam: ro.Camera) -> torch.Tensor:
    """``(B, 4, 4)`` world-to-camera transforms."""
    T = torch.eye(4).repeat(cam.batch, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = cam.R, cam.t
    return T


def psnr(a, b, mask) -> float:
    mse = float(((a - b) ** 2).mean(1, keepdim=True)[mask].mean())
    return float("inf") if mse == 0 else 10 * math.log10(1 / mse)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--size", type=int, default=192)
    args = parser.parse_args(argv)

    tex = relief(256)
    frame = ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0), height_scale=0.2)
    cams = cameras(args.frames, args.size)
    seq = ro.render(tex, frame, cams)  # the RGB-D sequence, one call for all frames
    color = seq.color * seq.mask
    depth = torch.where(seq.mask, seq.depth, torch.zeros_like(seq.depth))
    T = pose(cams)
    src_to_dst = T[1:] @ torch.linalg.inv(T[:-1])  # camera t -> camera t+1

    # every pair t -> t+1 in one batched call
    out = ro.warp_frame(color[:-1], depth[:-1], cams.K, src_to_dst)  # K: batch 1, shared

    print("| t -> t+1 | warp_frame PSNR dB | coverage | cv2.warpFrame PSNR dB | coverage |")
    print("|---|---|---|---|---|")
    K = cams.K[0].double().numpy()
    for t in range(args.frames - 1):  # the report (and OpenCV's unbatched call) per pair
        truth, truth_mask = color[t + 1:t + 2], seq.mask[t + 1:t + 2]
        ours = out.mask[t:t + 1] & truth_mask
        img = np.clip(np.rint(color[t].permute(1, 2, 0).numpy() * 255), 0, 255).astype(np.uint8)
        d_cv, c_cv, m_cv = cv2.warpFrame(np.ascontiguousarray(depth[t, 0].numpy()), img,
                                         seq.mask[t, 0].numpy().astype(np.uint8) * 255,
                                         src_to_dst[t].double().numpy(), K)
        cv_mask = torch.from_numpy((m_cv > 0) & (d_cv > 0))[None, None] & truth_mask
        cv_color = torch.from_numpy(c_cv.astype(np.float32) / 255).permute(2, 0, 1)[None]
        n = int(truth_mask.sum())
        print(f"| {t} -> {t + 1} | {psnr(out.color[t:t + 1], truth, ours):.1f} | "
              f"{int(ours.sum()) / n:.3f} | {psnr(cv_color, truth, cv_mask):.1f} | "
              f"{int(cv_mask.sum()) / n:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
