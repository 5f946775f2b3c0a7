"""The GPU benchmark's engine (bench/gpu_engine.py): IO binding reuses its buffers per shape and copies results
out, CUDA graphs fall back to plain binding where CUDA does not run, and the provider options ONNX Runtime gets."""

import logging

import pytest

from bench.gpu_engine import BoundEngine, ProviderOptions
from service import engine as engine_module
from service.engine import CPU, CUDA, TENSORRT
from tests.service.test_engine import assert_matches_reference, random_feeds, tiny_scorer


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return tiny_scorer(tmp_path_factory.mktemp("gpu-engine") / "learned.onnx")


def test_run_bound_reuses_buffers_for_one_shape_and_rebinds_for_another(model_path):
    engine = BoundEngine(model_path)
    first, second, other = random_feeds(2, 5, 1), random_feeds(2, 5, 2), random_feeds(3, 7, 3)
    out1 = engine.run_bound(first)
    binding = engine._bound
    out2 = engine.run_bound(second)
    assert engine._bound is binding  # same shapes: same bound buffers, new values copied in
    assert_matches_reference(out1, first)  # the first result was copied out, not overwritten by the second run
    assert_matches_reference(out2, second)
    assert_matches_reference(engine.run_bound(other), other)
    assert engine._bound is not binding


def test_asking_for_cuda_reports_the_provider_really_used(model_path, caplog, monkeypatch):
    monkeypatch.setattr(engine_module, "_warned", set())  # the skip warning is once per process
    with caplog.at_level(logging.WARNING, logger="plans.engine"):
        engine = BoundEngine(model_path, providers=(CUDA, CPU), options=ProviderOptions(cuda_graph=True))
    info = engine.describe() | {"cuda_graph": engine.cuda_graph}
    assert info["provider"] == engine.session.get_providers()[0]
    if engine.provider == CUDA:  # a machine with working CUDA libraries
        assert not info["fallback"] and info["cuda_graph"]
    else:  # this machine: onnxruntime-gpu without CUDA libraries: CUDA is skipped, with one warning line
        assert info["provider"] == CPU and info["requested_providers"] == [CPU] and not info["cuda_graph"]
        assert "not usable on this machine" in caplog.text and "CUDAExecutionProvider" in caplog.text
        feeds = random_feeds(2, 5, 4)
        assert_matches_reference(engine.run_bound(feeds), feeds)  # run_bound still works, without CUDA graphs


def test_provider_options_carry_the_cuda_and_tensorrt_settings(tmp_path):
    options = ProviderOptions(
        cudnn_conv_algo_search="EXHAUSTIVE", cuda_graph=True, trt_fp16=True, trt_cache_dir=str(tmp_path)
    )
    assert options.for_provider(CUDA) == {
        "device_id": "0",
        "cudnn_conv_algo_search": "EXHAUSTIVE",
        "enable_cuda_graph": "1",
    }
    trt = options.for_provider(TENSORRT)
    assert (
        trt["trt_fp16_enable"] == "True"
        and trt["trt_engine_cache_enable"] == "True"
        and trt["trt_engine_cache_path"] == str(tmp_path)
    )
    assert "trt_engine_cache_path" not in ProviderOptions().for_provider(TENSORRT)
    assert options.for_provider(CPU) == {}
    with pytest.raises(ValueError, match="cudnn_conv_algo_search"):
        ProviderOptions(cudnn_conv_algo_search="FASTEST")
