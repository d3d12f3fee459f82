"""Torch datasets of relief views: rendered on the fly, or read from a dataset folder.

- :class:`ReliefViews` renders ``(texture, camera)`` pairs when an item is asked for: every
  texture seen from every view of its cameras; picklable, so it runs in DataLoader workers.
- :class:`RenderedViews` reads a folder written by ``reliefops dataset`` through its
  ``manifest.jsonl`` (each view's ``.npz`` if there is one, else its ``.exr``).

Both yield dicts of tensors, one view each (a DataLoader stacks them into batches):
``color (C, h, w)``, ``depth (1, h, w)`` (camera z, ``+inf`` where empty), ``mask (1, h, w)``
(bool), ``coords (2, h, w)`` (source texel ``(u, v)``, NaN where empty), ``K (3, 3)``,
``R (3, 3)``, ``t (3,)`` (OpenCV: ``x_cam = R X + t``) and ``index`` (the item's index).

Example:
    >>> import torch, reliefops as ro
    >>> tex = ro.ReliefTexture(torch.rand(1, 3, 16, 16), torch.rand(1, 1, 16, 16) * 0.5)
    >>> frame = ro.ReliefFrame.from_quad([0., 0, 0], (1.0, 1.0), height_scale=0.2)
    >>> K = torch.tensor([[30., 0, 15.5], [0, 30., 15.5], [0, 0, 1]])
    >>> cams = ro.Camera.look_at(torch.tensor([[0.3, -0.4, -2.0], [0.0, 0.2, -2.0]]),
    ...                          torch.zeros(3), torch.tensor([0., -1, 0]), K, (32, 32))
    >>> views = ReliefViews([(tex, frame)], cams)
    >>> len(views), views[1]["color"].shape
    (2, torch.Size([3, 32, 32]))
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from reliefops import _validation as V
from reliefops.io import ReliefIOError, load_render
from reliefops.render import render
from reliefops.types import Camera, ReliefFrame, ReliefTexture

__all__ = ["ReliefViews", "RenderedViews"]


def _one_camera(cam: Camera, i: int) -> Camera:
    def part(x: torch.Tensor) -> torch.Tensor:
        return x if x.shape[0] == 1 else x[i:i + 1]

    return Camera(part(cam.K), part(cam.R), part(cam.t), cam.size)


class ReliefViews(Dataset):
    """Views of relief textures rendered on the fly, one ``render`` call per item.

    Args:
        textures: ``(ReliefTexture, ReliefFrame)`` pairs, each batch 1.
        cameras: one :class:`Camera` batch of N views seen for every texture, or a list with
            one :class:`Camera` batch per texture (their sizes may differ).
        **render_options: passed to :func:`reliefops.render` (``method``, ``shading``,
            ``lights``, ``env``...).

    Item ``i`` is texture ``k``'s view ``j``, in texture order then view order; ``pairs``
    lists the ``(k, j)`` of every item.
    """

    def __init__(self, textures: Sequence[tuple[ReliefTexture, ReliefFrame]],
                 cameras: Camera | Sequence[Camera], **render_options: Any):
        op = "ReliefViews"
        textures = list(textures)
        if not textures:
            V.fail(op, "textures", "a non-empty list of (ReliefTexture, ReliefFrame) pairs",
                   "an empty list")
        for k, pair in enumerate(textures):
            if (not isinstance(pair, (tuple, list)) or len(pair) != 2
                    or not isinstance(pair[0], ReliefTexture)
                    or not isinstance(pair[1], ReliefFrame)):
                V.fail(op, f"textures[{k}]", "a (ReliefTexture, ReliefFrame) pair",
                       type(pair).__name__, kind=V.ReliefTypeError)
            if pair[0].color.shape[0] != 1:
                V.fail(op, f"textures[{k}]", "a batch-1 texture (one texture per pair)",
                       f"batch {pair[0].color.shape[0]}", "split the batch into pairs")
        if isinstance(cameras, Camera):
            cameras = [cameras] * len(textures)
        cameras = list(cameras)
        if len(cameras) != len(textures) or not all(isinstance(c, Camera) for c in cameras):
            V.fail(op, "cameras", f"a Camera, or a list of {len(textures)} Cameras (one per "
                   "texture)", f"{len(cameras)} item(s)")
        self.textures, self.cameras, self.render_options = textures, cameras, render_options
        self.pairs = [(k, j) for k, cam in enumerate(cameras) for j in range(cam.batch)]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"ReliefViews: index {index} out of range for {len(self)} views")
        k, j = self.pairs[index]
        tex, frame = self.textures[k]
        cam = _one_camera(self.cameras[k], j)
        with torch.no_grad():
            out = render(tex, frame, cam, **self.render_options)
        return {"color": out.color[0], "depth": out.depth[0], "mask": out.mask[0],
                "coords": out.coords[0], "K": cam.K[0], "R": cam.R[0], "t": cam.t[0],
                "index": torch.tensor(index)}


class RenderedViews(Dataset):
    """The views of a dataset folder (``reliefops dataset``), read through its manifest.

    Args:
        root: the folder holding ``manifest.jsonl``.
        dtype: the float dtype of the images and cameras.

    Each item reads the view's ``.npz`` if the dataset has one, else its ``.exr`` (colour,
    A = mask, Z = depth, coords); ``K``, ``R``, ``t`` come from the manifest. ``records`` is
    the manifest, one dict per item.

    Raises:
        ReliefIOError: no manifest, or a view with neither an ``.npz`` nor an ``.exr``.
    """

    def __init__(self, root: str | os.PathLike, dtype: torch.dtype = torch.float32):
        self.root, self.dtype = Path(root), dtype
        manifest = self.root / "manifest.jsonl"
        if not manifest.is_file():
            raise ReliefIOError(manifest, "no such file",
                                "render the folder with reliefops dataset SPEC --out DIR")
        self.records = [json.loads(line) for line in
                        manifest.read_text(encoding="utf-8").splitlines() if line.strip()]
        for line in self.records:
            if not {"npz", "exr"} & set(line["files"]):
                raise ReliefIOError(manifest, f"view {line['view']!r} has no .npz or .exr "
                                    "file to read", "add \"npz\" or \"exr\" to the spec's "
                                    "outputs")

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"RenderedViews: index {index} out of range for {len(self)} views")
        line = self.records[index]
        files = line["files"]
        if "npz" in files:
            with np.load(self.root / files["npz"]) as arrays:
                item = {k: torch.from_numpy(arrays[k]) for k in ("color", "depth", "mask",
                                                                 "coords")}
            item = {k: v if k == "mask" else v.to(self.dtype) for k, v in item.items()}
        else:
            out = load_render(self.root / files["exr"], dtype=self.dtype)
            item = {"color": out.color[0], "depth": out.depth[0], "mask": out.mask[0],
                    "coords": out.coords[0]}
        item.update({k: torch.tensor(line[k], dtype=self.dtype) for k in ("K", "R", "t")})
        item["index"] = torch.tensor(index if index >= 0 else len(self) + index)
        return item
