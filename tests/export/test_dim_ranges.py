"""A graph exported with other dynamic ranges carries them in its metadata, and the service enforces them."""

from __future__ import annotations

import shutil

import numpy as np
import onnxruntime as ort
import pytest
from fastapi.testclient import TestClient

from export.cli import dim_range, quiet
from export.onnx_export import export_graph, preset_metadata
from model.contract import DIM_RANGES, dim_ranges_from_meta
from model.manifest import MANIFEST
from service.app import create_app
from service.settings import Settings
from tests.helpers.tiny import make_inputs
from tests.helpers.wire import post

NARROW = DIM_RANGES | {"anchors": (2, 300), "history_len": (3, 12)}  # around the export examples (256 anchors, L=8)


@pytest.fixture(scope="module")
def narrow_dir(exported, tmp_path_factory):
    """A copy of the wote export whose learned and style graphs are re-exported with the NARROW ranges."""
    model_dir = tmp_path_factory.mktemp("narrow")
    root = model_dir / "wote"
    shutil.copytree(exported.preset_dir("wote"), root)
    (root / MANIFEST).unlink()  # the re-exported files no longer match it
    model = exported.model("wote")
    meta = preset_metadata(model, dim_ranges=NARROW)
    with quiet():
        for graph in ("learned", "style"):
            export_graph(model, graph, root / f"{graph}.onnx", meta)
    return model_dir


def settings(model_dir, **overrides) -> Settings:
    return Settings(model_dir=model_dir, models=["wote"], providers=["CPUExecutionProvider"], threads=1, **overrides)


def test_exported_ranges_round_trip_through_the_onnx_metadata(narrow_dir):
    for graph in ("learned", "style"):
        session = ort.InferenceSession(str(narrow_dir / "wote" / f"{graph}.onnx"), providers=["CPUExecutionProvider"])
        assert dim_ranges_from_meta(session.get_modelmeta().custom_metadata_map) == NARROW  # what the service reads
    rule = ort.InferenceSession(str(narrow_dir / "wote" / "rule.onnx"), providers=["CPUExecutionProvider"])
    assert dim_ranges_from_meta(rule.get_modelmeta().custom_metadata_map) == DIM_RANGES  # not re-exported


def test_the_service_refuses_what_the_graph_was_not_exported_for(narrow_dir, exported):
    cfg = exported.model("wote").cfg
    history = lambda length: np.zeros((1, length, 5), np.float32)  # noqa: E731
    with TestClient(create_app(settings(narrow_dir))) as client:
        low, high = NARROW["anchors"]
        assert post(client, "wote", make_inputs(cfg, batch=1, anchors=high)).status_code == 200
        for count in (low - 1, high + 1):
            r = post(client, "wote", make_inputs(cfg, batch=1, anchors=count))
            assert r.status_code == 422, r.text
            assert f"inputs.anchors: anchors {count} (axis 1), expected {low} to {high}" in r.text
        no_style = {k: v for k, v in make_inputs(cfg, batch=1).items() if k != "style"}
        low, high = NARROW["history_len"]
        assert post(client, "wote", no_style | {"history": history(high)}).status_code == 200
        for length in (low - 1, high + 1):
            r = post(client, "wote", no_style | {"history": history(length)})
            assert r.status_code == 422 and f"history length {length} (axis 1), expected {low} to {high}" in r.text


def test_settings_tighten_the_exported_range_but_never_widen_it(narrow_dir, exported):
    cfg = exported.model("wote").cfg
    with TestClient(create_app(settings(narrow_dir, max_anchors=10))) as client:
        assert post(client, "wote", make_inputs(cfg, batch=1, anchors=10)).status_code == 200
        assert "expected 2 to 10" in post(client, "wote", make_inputs(cfg, batch=1, anchors=11)).text
    with TestClient(create_app(settings(narrow_dir, max_anchors=1000))) as client:
        assert "expected 2 to 300" in post(client, "wote", make_inputs(cfg, batch=1, anchors=301)).text


def test_cli_dim_range_parses_a_known_dim_and_refuses_the_rest():
    assert dim_range("anchors=1:512") == ("anchors", (1, 512))
    for bad in ("anchor=1:512", "anchors=512:1", "anchors=0:5", "anchors=1", "anchors=a:b"):
        with pytest.raises(Exception, match="NAME=MIN:MAX"):
            dim_range(bad)
