"""`plans example`: a held-out scene's request in the v1 wire format, and the committed wote example's answer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from export.cli import quiet
from export.onnx_export import export_graph, preset_metadata
from model.__main__ import main
from model.checkpoint import load_checkpoint
from model.config import ResWorldConfig, WoteConfig
from model.examples import answer, as_sent, request_body, request_inputs, scene_arrays
from model.manifest import sha256_file
from model.presets import preset_for
from model.world import EVAL_SPLIT, TRAIN_SPLIT
from service import codec
from service.client import load_request

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "wote.msgpack"
ANSWER = ROOT / "examples" / "wote.answer.json"


def world_scene(cfg, split: int, scene: int) -> dict[str, np.ndarray]:
    """The world's own batch of one scene, keyed as plans-eval keys scene `scene` at --batch-size 1."""
    batch, _ = preset_for(cfg).world().batch((split, 0, scene), 1)
    return {name: t.numpy() for name, t in batch.items()}


@pytest.fixture(scope="module")
def recorded() -> dict:
    return json.loads(ANSWER.read_text())


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_plans_example_round_trips_through_the_service_codec_to_the_worlds_scene(tmp_path, fmt):
    out = tmp_path / f"req.{fmt}"
    main(["example", "wote", "--scene", "3", "--format", fmt, "--out", str(out)])
    arrays, parameters = load_request(out)  # the service codec's decode, through the client's helper
    expected = world_scene(WoteConfig(), EVAL_SPLIT, 3)
    assert list(arrays) == ["bev", "ego", "history", "anchors", "scores", "semantic"]
    for name, got in arrays.items():
        assert got.dtype == expected[name].dtype and np.array_equal(got, expected[name]), name
    assert parameters == {"cost_source": "learned"}  # lambda: the served model's default


def test_load_request_names_the_file_that_is_no_request(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"inputs": {"ego": {"dtype": "float32", "shape": [1, 3]}}}')  # no data
    with pytest.raises(ValueError, match=r"bad\.json: inputs\.ego: tensor map lacks data"):
        load_request(bad)


def test_example_scene_is_held_out_not_a_training_scene():
    sent = scene_arrays(WoteConfig(), 3)
    training = world_scene(WoteConfig(), TRAIN_SPLIT, 3)
    assert not np.allclose(sent["bev"], training["bev"])


def test_resworld_request_sends_what_its_graphs_take_and_no_semantic():
    # the coupler takes (bev, ego, style, queries) and the style graph history; the server derives style
    assert request_inputs(ResWorldConfig()) == ("bev", "ego", "history", "queries")


def test_committed_example_is_exactly_what_plans_example_writes(recorded):
    req = recorded["request"]
    cfg = load_checkpoint(ROOT / recorded["checkpoint"]).cfg
    arrays = as_sent(scene_arrays(cfg, req["scene"], req["seed"]), req["bev_dtype"])
    assert request_body(arrays, req["parameters"], codec.MSGPACK) == EXAMPLE.read_bytes()
    assert EXAMPLE.stat().st_size < 600 * 1024


def test_committed_answer_is_the_shipped_checkpoints(recorded):
    req = recorded["request"]
    regenerate = (
        f"{recorded['checkpoint']} answers otherwise now: regenerate the example with plans example wote "
        f"--scene {req['scene']} --bev-dtype {req['bev_dtype']} --out examples/wote.msgpack "
        f"--answer {recorded['checkpoint']}"
    )
    arrays, parameters = load_request(EXAMPLE)
    got = answer(load_checkpoint(ROOT / recorded["checkpoint"]), arrays, parameters)
    assert got["best_anchor"] == recorded["outputs"]["best_anchor"], regenerate
    np.testing.assert_allclose(got["fused_scores"], recorded["outputs"]["fused_scores"], atol=1e-4, err_msg=regenerate)


def run_onnxruntime(tmp_path: Path, checkpoint: Path, arrays: dict[str, np.ndarray], lam: float) -> dict:
    """The learned scorer as exported, run by ONNX Runtime as the service runs it: its style from the exported
    style graph, at the request's lambda."""
    model = load_checkpoint(checkpoint)
    meta = preset_metadata(model, sha256_file(checkpoint))
    with quiet():
        paths = {g: export_graph(model, g, tmp_path / f"{g}.onnx", meta) for g in ("style", "learned")}
    style_graph, scorer = (
        ort.InferenceSession(str(paths[g]), providers=["CPUExecutionProvider"]) for g in ("style", "learned")
    )
    feeds = {n: arrays[n].astype(np.float32) for n in ("bev", "ego", "anchors", "scores")}
    feeds["style"] = style_graph.run(["style"], {"history": arrays["history"]})[0]
    feeds["lam"] = np.full(1, lam, np.float32)
    names = [o.name for o in scorer.get_outputs()]
    return dict(zip(names, scorer.run(names, feeds), strict=True))


def test_committed_example_gives_spread_scores_and_a_clear_best_anchor_in_onnxruntime(tmp_path, recorded):
    arrays, parameters = load_request(EXAMPLE)
    out = run_onnxruntime(tmp_path, ROOT / recorded["checkpoint"], arrays, parameters["lambda"])
    fused = out["fused_scores"][0]
    assert fused.std() > 1.0 and np.ptp(fused) > 5.0  # not the clamp's flat -6.9 of a random BEV
    top = np.sort(fused)[::-1]
    assert top[0] - top[1] > 1e-2  # no tie: the best anchor is a real choice
    assert int(out["best_anchor"][0]) == int(np.argmax(fused)) == recorded["outputs"]["best_anchor"][0]
    assert int(np.argmax(arrays["scores"][0])) != int(out["best_anchor"][0])  # the cost map moved the choice
    np.testing.assert_allclose(fused, recorded["outputs"]["fused_scores"][0], atol=1e-3)  # torch recorded it
