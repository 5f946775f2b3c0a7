"""Real-host shards: round trip, shape checks that name the array, and one training step on shards."""

import json

import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint
from model.data import iter_shards, shard_keys, write_shard
from model.presets import preset_for
from model.train import main as train_main
from tests.model.world_fixtures import TINY_RESWORLD, TINY_WOTE, tiny_resworld, tiny_wote


@pytest.mark.parametrize("make_cfg", [tiny_wote, tiny_resworld])
def test_shards_stream_back_the_batches_they_were_written_from(tmp_path, make_cfg):
    cfg = make_cfg()
    world = preset_for(cfg).world()
    first, second = world.batch((0, 0, 0), 3)[0], world.batch((0, 0, 1), 2)[0]
    write_shard(tmp_path / "000", first, cfg)
    write_shard(tmp_path / "001", second, cfg)
    got = list(iter_shards(tmp_path, cfg, batch_size=2))
    assert [b["bev"].shape[0] for b in got] == [2, 1, 2]  # batches do not cross shards
    for key in shard_keys(cfg):
        joined = torch.cat([b[key] for b in got])
        want = torch.cat([first[key], second[key]])
        assert torch.equal(joined, want.to(joined.dtype)), key
    assert got[0]["semantic"].dtype == torch.uint8


def test_a_mis_shaped_or_missing_array_is_named(tmp_path):
    cfg = tiny_wote()
    batch = preset_for(cfg).world().batch((0, 0, 0), 2)[0]
    with pytest.raises(ValueError, match="'cost_gt'"):
        write_shard(tmp_path / "bad", {**batch, "cost_gt": batch["cost_gt"][:, :3]}, cfg)
    np.savez(tmp_path / "partial.npz", bev=batch["bev"].numpy())
    with pytest.raises(ValueError, match="missing arrays"):
        next(iter_shards(tmp_path, cfg, 2))


@pytest.mark.parametrize("preset, tiny", [("wote", TINY_WOTE), ("resworld", TINY_RESWORLD)])
def test_one_training_step_on_shards_through_the_cli(tmp_path, preset, tiny):
    cfg = (tiny_wote if preset == "wote" else tiny_resworld)()
    write_shard(tmp_path / "shards" / "000", preset_for(cfg).world().batch((0, 9, 0), 2)[0], cfg)
    sets = [a for k, v in tiny.items() for a in ("--set", f"{k}={v}")]
    train_main(
        [
            "--preset",
            preset,
            "--steps",
            "1",
            "--batch-size",
            "2",
            "--data",
            str(tmp_path / "shards"),
            "--out",
            str(tmp_path / "ckpt"),
            *sets,
        ]
    )
    model = load_checkpoint(tmp_path / "ckpt" / f"{preset}.safetensors")
    assert model.cfg == cfg
    log = [json.loads(line) for line in (tmp_path / "ckpt" / f"{preset}_train_log.jsonl").read_text().splitlines()]
    assert len(log) == 1 and np.isfinite(log[0]["loss"])
