"""perf_analyzer as plans-bench's load generator: its input data decoded back with numpy, its CSV read by column,
the server's shared-memory policy letting its keys in, and (where `make perf-deps` installed it) the binary itself
against a real plans-serve over HTTP, gRPC and system shared memory, every request answered 200."""

from __future__ import annotations

import base64
import csv
import io

import httpx
import numpy as np
import pytest

from bench import perf_analyzer as pa
from bench import server as bench_server
from service.shm_region import Policy
from tests.helpers.tiny import make_inputs

# perf_analyzer 2.40's --verbose-csv header with server statistics, as it writes it (latencies in microseconds)
HEADER = (
    "Concurrency,Inferences/Second,Client Send,Network+Server Send/Recv,Server Queue,Server Compute Input,"
    "Server Compute Infer,Server Compute Output,Client Recv,p50 latency,p90 latency,p95 latency,p99 latency,"
    "Avg latency,request/response,response wait"
).split(",")
CONFIG_DTYPE = {"float32": np.float32, "float16": np.float32, "uint8": np.uint8, "int64": np.int64}  # by hand


def test_input_data_is_each_inputs_first_sample_in_the_configs_dtype():
    rng = np.random.default_rng(0)
    arrays = {
        "bev": rng.normal(size=(2, 3, 4, 5)).astype(np.float16),  # float16 on the wire: the config says FP32
        "ego": rng.normal(size=(2, 3)).astype(np.float32),
        "semantic": rng.integers(0, 8, size=(2, 6, 7), dtype=np.uint8),
        "best": rng.integers(-5, 5, size=(2, 1), dtype=np.int64),
    }
    (entry,) = pa.input_data(arrays)["data"]
    assert set(entry) == set(arrays)
    for name, array in arrays.items():
        got = np.frombuffer(base64.b64decode(entry[name]["b64"]), CONFIG_DTYPE[array.dtype.name].__name__)
        assert entry[name]["shape"] == list(array.shape[1:])
        np.testing.assert_array_equal(got.reshape(array.shape[1:]), array[0].astype(got.dtype), err_msg=name)


def test_the_csv_is_read_by_column_in_milliseconds():
    values = {column: float(i * 1000 + 7) for i, column in enumerate(HEADER)}
    text = io.StringIO()
    writer = csv.DictWriter(text, HEADER)
    writer.writeheader()
    writer.writerow(values)
    writer.writerow({column: 1.0 for column in HEADER})  # a second concurrency: not the first row's
    got = pa.parse_csv(text.getvalue())
    assert got["infer_per_s"] == values["Inferences/Second"] and got["concurrency"] == values["Concurrency"]
    assert got["p99_ms"] == values["p99 latency"] / 1e3 and got["avg_ms"] == values["Avg latency"] / 1e3
    assert got["server_queue_ms"] == values["Server Queue"] / 1e3
    assert got["server_compute_infer_ms"] == values["Server Compute Infer"] / 1e3
    client_only = [c for c in HEADER if not c.startswith("Server")]  # a server that reports no statistics
    text = io.StringIO()
    writer = csv.DictWriter(text, client_only)
    writer.writeheader()
    writer.writerow({column: 1.0 for column in client_only})
    assert "server_queue_ms" not in pa.parse_csv(text.getvalue())


def test_the_shm_prefix_lets_perf_analyzers_keys_in_and_no_others():
    """perf_analyzer's keys: "/" + input + "_<stream>_<step>", "/" + output; the server's own Policy decides."""
    policy = Policy(pa.SHM_KEY_PREFIX)
    for name in pa.TENSORS:
        policy.check_key(f"/{name}_0_0")
        policy.check_key(f"/{name}")
    for foreign in ("/other", "/plans_x", "/etc_passwd"):
        with pytest.raises(Exception, match="may not be registered"):
            policy.check_key(foreign)


def installed() -> bool:
    try:
        pa.binary()
    except RuntimeError:
        return False
    return True


def successes(url: str, model: str) -> tuple[int, int]:
    stats = httpx.get(f"{url}/v2/models/{model}/stats", timeout=10).json()["model_stats"][0]["inference_stats"]
    return stats["success"]["count"], stats["fail"]["count"]


@pytest.mark.skipif(not installed(), reason="perf_analyzer is not installed: make perf-deps (.venv-perf)")
@pytest.mark.parametrize("model", ["wote", "resworld"])
def test_perf_analyzer_exits_0_over_every_transport_and_every_request_is_answered(tiny, tmp_path, model):
    exe, env = pa.binary()
    plain = make_inputs(tiny.configs[model], batch=1)
    every = plain | {"history": make_inputs(tiny.configs[model], batch=1, history=True)["history"]}
    plain_data = pa.write_input_data(tmp_path / "plain.json", plain)
    data = pa.write_input_data(tmp_path / "all.json", every)  # its shared memory wants every input, optional ones too
    service_env = {"PLANS_SHARED_MEMORY": "true", "PLANS_SHM_KEY_PREFIX": pa.SHM_KEY_PREFIX, "PLANS_THREADS": "1"}
    with bench_server.service(tiny.model_dir, [model], tmp_path / "serve.log", service_env, workers=1) as srv:
        targets = {"http": f"127.0.0.1:{srv.port}", "grpc": f"127.0.0.1:{srv.env['PLANS_GRPC_PORT']}"}
        for transport, protocol in pa.PROTOCOLS.items():
            before = successes(srv.url, model)
            inputs = data if transport.endswith("-shm") else plain_data
            csv_path = tmp_path / f"{transport}.csv"
            cmd = pa.command(exe, targets[protocol], model, transport, inputs, 2, 500, csv_path)
            result = pa.run(cmd, env, csv_path, 120)
            after = successes(srv.url, model)
            assert result["returncode"] == 0, (transport, result["output"])
            assert result["infer_per_s"] > 0 and after[0] > before[0], transport
            assert after[1] == before[1], (transport, "some request was refused")


def test_ratios_put_shared_memory_over_its_in_process_reference_and_cpu_over_answered_requests():
    """By hand: perf_analyzer's http-shm at 300 req/s over in-process 400 samples/s is 0.75; gRPC 150 over HTTP
    200 is 0.75, HTTP over wrk 250 is 0.8; 3 CPU seconds over 1500 answered requests are 2 ms each, none answered
    is no figure; a preset without an in-process reference gets no shared-memory ratio."""
    from bench import perf

    measured = (("wrk", "http", 250.0), ("perf_analyzer", "http", 200.0), ("perf_analyzer", "grpc", 150.0))
    measured += (("perf_analyzer", "http-shm", 300.0),)
    rows = [
        {"preset": "wote", "concurrency": 16.0, "client": c, "transport": t, "infer_per_s": x} for c, t, x in measured
    ]
    got = perf.ratios(rows, {"wote": {"batch": 16, "samples_per_s": 400.0}})[0]
    assert got["perf_http_shm_over_ort"] == pytest.approx(0.75)
    assert got["perf_grpc_over_perf_http"] == pytest.approx(0.75) and got["perf_http_over_wrk"] == pytest.approx(0.8)
    assert perf.ratios(rows)[0]["perf_http_shm_over_ort"] is None
    assert perf.per_request(3.0, 1500) == {"server_cpu_s": 3.0, "requests": 1500, "server_cpu_ms": pytest.approx(2.0)}
    assert perf.per_request(3.0, 0)["server_cpu_ms"] is None
