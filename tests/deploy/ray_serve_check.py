"""Run by tests/deploy/test_ray.py inside network and PID namespaces of its own (only loopback exists there).

Starts a local Ray instance, deploys deploy/ray/serve_app.py with two replicas, sends concurrent
predictions through Ray's HTTP proxy on 127.0.0.1 and checks each against a direct engine run.
Exits non-zero with the reason on any failure. Usage: ray_serve_check.py MODEL_DIR
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
os.environ |= {
    "RAY_USAGE_STATS_ENABLED": "0",  # no usage report
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # a single-node instance: every Ray process uses 127.0.0.1
    # Serve's proxy must say it is ready within 5 s, three times, else it is killed and restarted: on a busy
    # 2-core machine it was not, every time (serve.start itself waits up to 60 s for it)
    "RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S": "60",
    "RAY_SERVE_PROXY_HEALTH_CHECK_TIMEOUT_S": "60",
    "PYTHONPATH": os.pathsep.join(
        filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])
    ),  # replicas import deploy.ray
}
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import ray  # noqa: E402
from ray import serve  # noqa: E402

from deploy.ray.serve_app import build  # noqa: E402
from service.client import Client  # noqa: E402
from service.engine import Engine  # noqa: E402

PORT = 8000  # free by construction: nothing else lives in this namespace
READY_TIMEOUT_S = 120.0
REQUESTS = 8


def wait_ready(url: str) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/v2/health/ready", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"not ready through the proxy after {READY_TIMEOUT_S} s: {serve.status()}")


def random_feeds(engine: Engine, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random float inputs (zeros elsewhere) of the graph's shapes; lam = 0.5."""
    feeds = {
        k: rng.standard_normal(v.shape).astype(v.dtype) if v.dtype.kind == "f" else v
        for k, v in engine.example_feeds(batch).items()
    }
    return feeds | {"lam": np.full(batch, 0.5, np.float32)}


def check(model_dir: Path) -> None:
    url = f"http://127.0.0.1:{PORT}"
    serve.start(http_options={"host": "127.0.0.1", "port": PORT})
    args = {
        "model_dir": str(model_dir),
        "models": "wote",
        "providers": "CPUExecutionProvider",
        "threads": "1",
        "num_replicas": "2",
        "num_gpus": "0",
        "num_cpus": "0.5",
    }
    serve.run(build(args), name="plans", route_prefix="/", blocking=False)
    wait_ready(url)
    states = serve.status().applications["plans"].deployments["plans"].replica_states
    assert states == {"RUNNING": 2}, states

    engine = Engine(model_dir / "wote" / "learned.onnx", warmup=False)
    rng = np.random.default_rng(0)
    requests = [random_feeds(engine, 1 + i % 3, rng) for i in range(REQUESTS)]
    with ThreadPoolExecutor(4) as pool:
        answers = list(
            pool.map(
                lambda f: Client(url).predict("wote", **{k: v for k, v in f.items() if k != "lam"}, lam=0.5), requests
            )
        )
    for feeds, got in zip(requests, answers, strict=True):
        want = engine.run(feeds)
        for name in ("anchor_cost", "fused_scores", "best_anchor"):
            np.testing.assert_allclose(got[name], want[name], rtol=1e-5, atol=1e-6, err_msg=name)
    status = httpx.post(
        f"{url}/v1/models/nope/predict", content=b"{}", headers={"Content-Type": "application/json"}
    ).status_code
    assert status == 404, status
    print(f"ok: {REQUESTS} requests answered by {states}")


def main(model_dir: Path) -> None:
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # Ray's unix sockets need a short path
    ray.init(
        num_cpus=2,
        num_gpus=0,
        include_dashboard=False,
        object_store_memory=100 << 20,
        _node_ip_address="127.0.0.1",
        _temp_dir=temp,
    )
    try:
        check(model_dir)
    finally:
        serve.shutdown()
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
