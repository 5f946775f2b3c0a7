"""Real-host dumps: `.npz` shards of training samples and a loader that streams them in batches.

A shard holds N samples as arrays named like the graph inputs (see docs/world.md):
  every preset: bev (N, C, H, W) float32|float16, ego (N, 3), history (N, L, 5), semantic (N, Hs, Ws) uint8,
                cost_gt (N, 4, H, W) in [0, 1], expert (N, T, 2|3)
  wote:         anchors (N, A, T, 2|3), scores (N, A)
  resworld:     queries (N, T, d)
The synthetic world (model.world) produces batches with the same names, so training reads either."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from model.config import PlanSConfig
from model.contract import EGO_DIM, HISTORY_DIM, NUM_CHANNELS
from model.presets import preset_for

COMMON_KEYS = ("bev", "ego", "history", "semantic", "cost_gt", "expert")


def shard_keys(cfg: PlanSConfig) -> tuple[str, ...]:
    """The arrays a shard of this preset must hold: the common ones, then the host's planning inputs."""
    return COMMON_KEYS + preset_for(cfg).plan_keys


def expected_shapes(cfg: PlanSConfig) -> dict[str, tuple[int | None, ...]]:
    """Per-sample shapes (None: any size; the last entry of a tuple-valued dim lists allowed sizes)."""
    shapes: dict[str, tuple[int | None, ...]] = {
        "bev": (cfg.bev_channels, cfg.grid_h, cfg.grid_w),
        "ego": (EGO_DIM,),
        "history": (None, HISTORY_DIM),
        "semantic": (None, None),
        "cost_gt": (NUM_CHANNELS, cfg.grid_h, cfg.grid_w),
        "expert": (cfg.horizon, None),
    }
    return shapes | preset_for(cfg).plan_shapes()


def check_shard(arrays: dict[str, np.ndarray], cfg: PlanSConfig, name: str) -> int:
    """Raise ValueError naming the array that is missing or mis-shaped; returns the sample count N."""
    missing = [k for k in shard_keys(cfg) if k not in arrays]
    if missing:
        raise ValueError(f"{name}: missing arrays {missing}; a {cfg.name} shard needs {list(shard_keys(cfg))}")
    n = arrays["bev"].shape[0]
    for key, want in expected_shapes(cfg).items():
        got = arrays[key].shape
        ok = (
            len(got) == len(want) + 1
            and got[0] == n
            and all(w is None or w == g for w, g in zip(want, got[1:], strict=True))
        )
        if not ok:
            dims = ", ".join("*" if w is None else str(w) for w in want)
            raise ValueError(f"{name}: {key!r} has shape {got}, expected (N={n}, {dims})")
    if arrays["semantic"].dtype != np.uint8:
        raise ValueError(f"{name}: 'semantic' must be uint8 class ids, got {arrays['semantic'].dtype}")
    preset_for(cfg).check_plan_arrays(arrays, name)
    return n


def write_shard(path: str | Path, batch: dict[str, torch.Tensor], cfg: PlanSConfig) -> Path:
    """Save a batch (names as in shard_keys) as one uncompressed .npz shard after checking it."""
    arrays = {k: batch[k].detach().cpu().numpy() for k in shard_keys(cfg)}
    check_shard(arrays, cfg, str(path))
    path = Path(path).with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return path


def _to_tensors(arrays: dict[str, np.ndarray], rows: slice) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in arrays.items():
        t = torch.from_numpy(np.ascontiguousarray(v[rows]))
        out[k] = t if k == "semantic" else t.float()
    return out


def iter_shards(
    directory: str | Path, cfg: PlanSConfig, batch_size: int, loop: bool = False
) -> Iterator[dict[str, torch.Tensor]]:
    """Batches from every *.npz under `directory`, one shard in memory at a time, in name order; `loop` repeats
    forever."""
    paths = sorted(Path(directory).glob("*.npz"))
    if not paths:
        raise FileNotFoundError(f"no .npz shards in {directory}")
    while True:
        for path in paths:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in shard_keys(cfg) if k in npz.files}
            n = check_shard(arrays, cfg, str(path))
            for start in range(0, n, batch_size):
                yield _to_tensors(arrays, slice(start, start + batch_size))
        if not loop:
            return
