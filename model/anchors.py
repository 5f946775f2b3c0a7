"""The wote anchor vocabulary's builder: k-means over many synthetic expert trajectories (WoTE's recipe on
navtrain). It samples the world, so it sits above it; the world only loads the result (model.world.host).
`python -m model.anchors` writes model/data/wote_anchors.npy (A x T x 2, float32)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.cli import HelpFormatter
from model.config import WoteConfig
from model.presets import preset_for
from model.world import sample_world
from model.world.host import ANCHOR_FILE

ANCHOR_SEED = 7


def kmeans(x: torch.Tensor, k: int, iters: int, g: torch.Generator) -> torch.Tensor:
    """Lloyd's k-means of points (N, D) into k centres (k, D); an empty cluster restarts at a random point."""
    centres = x[torch.randperm(x.shape[0], generator=g)[:k]].clone()
    for _ in range(iters):
        assign = torch.cdist(x, centres).argmin(dim=1)  # (N,)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k).unsqueeze(1).to(x)  # (k, 1)
        spare = x[torch.randint(x.shape[0], (k,), generator=g)]
        centres = torch.where(counts > 0, sums / counts.clamp(min=1), spare)
    return centres


def expert_pool(cfg: WoteConfig, n: int, seed: int) -> torch.Tensor:
    """n expert trajectories (n, T, 2) from independent synthetic scenes."""
    history_len = preset_for(cfg).history_len  # drawn before the scene: it shapes each scene's random stream
    scenes = tqdm(range(n), desc="expert trajectories", unit="scene", leave=False)
    experts = [sample_world(np.random.default_rng([seed, i]), cfg, history_len).expert for i in scenes]
    return torch.from_numpy(np.stack(experts)).float()


def build_anchors(cfg: WoteConfig, n: int = 20000, iters: int = 50, seed: int = ANCHOR_SEED) -> torch.Tensor:
    """Anchors (A, T, 2): k-means centres of n expert trajectories, sorted by final x for readability."""
    experts = expert_pool(cfg, n, seed)
    centres = kmeans(experts.flatten(1), cfg.num_anchors, iters, torch.Generator().manual_seed(seed))
    anchors = centres.view(cfg.num_anchors, cfg.horizon, 2)
    return anchors[torch.argsort(anchors[:, -1, 0])]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model.anchors", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--scenes", type=int, default=20000, help="synthetic scenes whose experts are clustered")
    parser.add_argument("--out", type=Path, default=ANCHOR_FILE, help="the .npy file to write")
    args = parser.parse_args(argv)
    anchors = build_anchors(WoteConfig(), n=args.scenes)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.save(args.out, anchors.numpy().astype(np.float32), allow_pickle=False)
    print(f"wrote {args.out}: {tuple(anchors.shape)}")


if __name__ == "__main__":
    main()
