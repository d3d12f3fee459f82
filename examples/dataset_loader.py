"""Feed relief views to a torch DataLoader, two ways:

1. ``RenderedViews``: a folder written by ``reliefops dataset`` (here examples/dataset.toml,
   rendered first if the folder has no manifest yet), read through its manifest.
2. ``ReliefViews``: the same kind of views rendered on the fly in the DataLoader's workers.

Run:  python examples/dataset_loader.py [DIR]      (DIR default: ./reliefops_dataset)
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from reliefops.app.dataset import procedural_texture, run_dataset
from reliefops.app.demo import demo_frame, orbit_cameras
from reliefops.data import ReliefViews, RenderedViews

HERE = Path(__file__).resolve().parent


def main(out: Path) -> None:
    if not (out / "manifest.jsonl").is_file():
        run_dataset(HERE / "dataset.toml", out, workers=2)
    views = RenderedViews(out)
    # Every view of examples/dataset.toml is 96 x 128, so they stack into batches.
    loader = DataLoader(views, batch_size=8, shuffle=True, num_workers=2,
                        generator=torch.Generator().manual_seed(0))
    for batch in loader:
        coverage = batch["mask"].float().mean().item()
        depth = batch["depth"][batch["mask"]]
        print(f"rendered views {batch['index'].tolist()}: color {tuple(batch['color'].shape)}"
              f", coverage {coverage:.2f}, depth {depth.min():.2f}..{depth.max():.2f}")

    # On the fly: two procedural textures, each seen from 6 orbit views, rendered per item.
    textures = [(procedural_texture(seed, 64, torch.float32), demo_frame()) for seed in (0, 1)]
    cams = orbit_cameras(6, 2.4, 40.0, (64, 64))
    live = DataLoader(ReliefViews(textures, cams), batch_size=4, num_workers=2)
    for batch in live:
        print(f"on-the-fly views {batch['index'].tolist()}: color "
              f"{tuple(batch['color'].shape)}, K[0, 0] {batch['K'][0, 0, 0]:.1f}")


if __name__ == "__main__":  # the guard DataLoader workers (spawn) need
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("reliefops_dataset"))
