"""The cost calibration: the fit recovers known parameters, the scorer graphs apply it (in PyTorch and in the
exported ONNX graph), checkpoints carry it (schema 1 still loads), and the service serves its default lambda."""

import math

import numpy as np
import onnxruntime as ort
import pytest
import torch
from safetensors.torch import load_file, save_file

from export.onnx_export import export_preset
from model.calibration import (
    SourceCalibration,
    get_calibration,
    identity,
    set_calibration,
)
from model.checkpoint import load_checkpoint, save_checkpoint
from model.config import WoteConfig
from model.contract import default_lambda_from_meta
from model.eval.calibrate import VALID_SPLIT, collect, collect_regimes, fit_scale_offset
from model.examples import example_inputs
from model.presets import PlanS
from model.world.expert import REGIMES
from service.serving import serving_api
from service.settings import Settings
from tests.model.world_fixtures import tiny_wote

CFG = WoteConfig(
    grid_h=16, grid_w=16, bev_channels=8, num_anchors=12, film_hidden=8, decoder_hidden=8, semantic_h=24, semantic_w=32
)
FITTED = {
    "learned": SourceCalibration(1.5, -0.5, 2.0),
    "rule": SourceCalibration(0.25, 11.0, 4.0),
    "residual": SourceCalibration(1.0, 0.5, 0.5),
}


def calibrated_model() -> PlanS:
    torch.manual_seed(0)
    model = PlanS(CFG).eval()
    set_calibration(model, FITTED)
    return model


def test_fit_recovers_the_scale_and_offset_that_generated_the_choices():
    g = torch.Generator().manual_seed(0)
    n, a = 4000, 16
    cost = torch.randn(n, a, generator=g, dtype=torch.float64) * 3.0 - 2.0
    scores = torch.randn(n, a, generator=g, dtype=torch.float64)
    logits = scores - torch.nn.functional.softplus(0.7 * cost + 1.5)  # log softmax up to a constant, lambda = 1
    target = torch.multinomial(torch.softmax(logits, dim=1), 1, generator=g).squeeze(1)
    scale, offset = fit_scale_offset(cost, scores, target)
    assert scale == pytest.approx(0.7, abs=0.1) and offset == pytest.approx(1.5, abs=0.25)


def test_scorer_fuses_the_calibrated_cost_as_a_float64_reference_does():
    model = calibrated_model()
    raw = PlanS(CFG).eval()
    raw.load_state_dict(model.state_dict())
    for source, cal in FITTED.items():
        kw = example_inputs(CFG, source, batch=2)
        with torch.no_grad():
            out, ref = model.graphs[source](**kw), raw.graphs[source](**kw)
        c = cal.scale * ref.anchor_cost.double() + cal.offset
        fused = kw["scores"].double() + kw["lam"].double()[:, None] * torch.clamp(
            torch.log1p(-torch.sigmoid(c)), min=math.log(1e-6)
        )
        torch.testing.assert_close(out.anchor_cost.double(), c, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(out.fused_scores.double(), fused, rtol=1e-4, atol=1e-4)


def test_checkpoint_keeps_the_calibration_and_a_schema_1_file_loads_uncalibrated(tmp_path):
    model = calibrated_model()
    path = save_checkpoint(model, tmp_path / "m")
    loaded = get_calibration(load_checkpoint(path))
    for source, cal in FITTED.items():
        assert loaded[source].default_lambda == cal.default_lambda
        assert loaded[source].scale == pytest.approx(cal.scale) and loaded[source].offset == pytest.approx(cal.offset)
    save_file(load_file(str(path)), str(path), metadata={"config": CFG.to_json(), "schema_version": "1"})
    assert get_calibration(load_checkpoint(path)) == identity(model)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx")
    model = calibrated_model()
    export_preset(model, out)
    return model, out


def test_exported_rule_graph_computes_with_the_calibration_and_records_its_lambda(exported):
    model, out = exported
    sess = ort.InferenceSession(str(out / "wote" / "rule.onnx"), providers=["CPUExecutionProvider"])
    kw = example_inputs(CFG, "rule", batch=2)
    got = sess.run(["anchor_cost"], {k: v.numpy() for k, v in kw.items()})[0]
    with torch.no_grad():
        want = model.graphs["rule"](**kw).anchor_cost.numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    meta = sess.get_modelmeta().custom_metadata_map
    assert default_lambda_from_meta(meta, "rule") == FITTED["rule"].default_lambda


def test_service_serves_each_sources_calibrated_lambda_unless_the_request_names_one(exported):
    _, out = exported
    settings = Settings(model_dir=out, providers=["CPUExecutionProvider"], threads=1, grpc_port=0, warmup=False)
    api = serving_api("wote", settings)
    api.setup()
    for source, cal in FITTED.items():
        assert api.parse_parameters({"cost_source": source}).lam == cal.default_lambda
        assert api.parse_parameters({"cost_source": source, "lambda": 3.0}).lam == 3.0


def test_every_regime_gets_the_tables_it_would_collect_itself_and_its_own_host_scores():
    """Reference: the navsim validation scenes collected on their own, driving tables and all."""
    torch.manual_seed(0)
    model = PlanS(tiny_wote()).eval()
    shared = collect_regimes(model, VALID_SPLIT, 0, 12, 4)  # 12 scenes: some host is blind in stress only
    own = collect(model, VALID_SPLIT, 0, 12, 4, True, "navsim")
    got = shared["navsim"]
    for key in ("scores", "target", "anchors"):
        torch.testing.assert_close(got[key], own[key], rtol=0, atol=0)
    for source, cost in own["costs"].items():
        torch.testing.assert_close(got["costs"][source], cost, rtol=0, atol=0)
    for mine, theirs in zip(got["tables"], own["tables"], strict=True):
        assert mine.keys() == theirs.keys() and all(np.array_equal(mine[k], theirs[k]) for k in mine)
    assert all(np.array_equal(a.expert, b.expert) for a, b in zip(got["samples"], own["samples"], strict=True))
    assert list(shared) == list(REGIMES)
    assert not torch.equal(shared["stress"]["scores"], got["scores"])  # a host blind in stress only: its own scores
