"""grpc.health.v1 on the gRPC port, asked with grpcio-health-checking's own client stub: SERVING once warm for the
server ("") and the inference service, NOT_SERVING from the first moment of a drain, over Check and Watch."""

from __future__ import annotations

import os
import signal
import time

import grpc
import pytest
from fastapi.testclient import TestClient
from grpc_health.v1 import health_pb2, health_pb2_grpc

from bench import server as bench_server
from service.app import create_app
from tests.helpers.net import Upload, free_port
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import msgpack_body

NAMES = ("", "inference.GRPCInferenceService")  # what a probe asks for: the server, the service by its full name
SERVING, NOT_SERVING = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING
TIMEOUT_S = 10.0


def check(stub: health_pb2_grpc.HealthStub, name: str) -> int:
    return stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=TIMEOUT_S).status


def test_serving_once_warm_and_not_serving_from_the_first_moment_of_a_drain(tiny):
    port = free_port()
    app = create_app(make_settings(tiny, grpc_port=port))
    with TestClient(app), grpc.insecure_channel(f"127.0.0.1:{port}") as channel:  # the lifespan: warm, then gRPC
        stub = health_pb2_grpc.HealthStub(channel)
        assert [check(stub, name) for name in NAMES] == [SERVING, SERVING]
        with pytest.raises(grpc.RpcError) as unknown:
            check(stub, "no.such.Service")
        assert unknown.value.code() == grpc.StatusCode.NOT_FOUND
        watches = [stub.Watch(health_pb2.HealthCheckRequest(service=name), timeout=TIMEOUT_S) for name in NAMES]
        assert [next(w).status for w in watches] == [SERVING, SERVING]
        app.state.drain.begin()  # what SIGTERM's handler does
        assert [check(stub, name) for name in NAMES] == [NOT_SERVING, NOT_SERVING]  # at once, no wait
        assert [next(w).status for w in watches] == [NOT_SERVING, NOT_SERVING]  # each Watch is told
        for w in watches:
            w.cancel()


def test_a_real_plans_serve_is_not_serving_while_it_drains_and_exits_0(tiny, tmp_path):
    """SIGTERM with an upload half sent: the drain waits for it, and meanwhile the gRPC health says NOT_SERVING
    (the inference RPCs are refused then, so a probe must not send traffic there); the upload is then answered."""
    env = {"PLANS_DRAIN_TIMEOUT_S": "30", "PLANS_THREADS": "1"}
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", env, workers=1) as srv:
        address = f"127.0.0.1:{srv.env['PLANS_GRPC_PORT']}"
        with grpc.insecure_channel(address) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            assert [check(stub, name) for name in NAMES] == [SERVING, SERVING]
            upload = Upload(srv.port, msgpack_body(make_inputs(tiny.configs["wote"], batch=1)))
            upload.send(len(upload.head) + 100)  # begun: the drain must wait for it
            time.sleep(0.3)  # the bytes have reached the server
            os.kill(srv.proc.pid, signal.SIGTERM)
            deadline = time.monotonic() + TIMEOUT_S
            while check(stub, "") == SERVING and time.monotonic() < deadline:  # until the signal is handled
                time.sleep(0.02)
            assert [check(stub, name) for name in NAMES] == [NOT_SERVING, NOT_SERVING]
            assert srv.proc.poll() is None  # still draining: the upload holds it
        upload.send()
        status, _, _ = upload.response()
        assert status == 200
        assert srv.proc.wait(timeout=40) == 0
