"""The container's command, run here: it serves a tiny model dir, passes its own HEALTHCHECK, stops on SIGTERM.

The command, its arguments and its environment are read from the Dockerfile's runtime stage (built
as the CPU image), with only the host, port and model dir changed; every installed module that `pip install .`
would not bring (torch, the training and test tools: tests/deploy/project_deps.py) and the parts of our packages that
the image does not copy are made unimportable.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.client import Client
from service.engine import Engine
from tests.deploy import dockerfile as df
from tests.deploy import project_deps as pk
from tests.helpers.net import free_port


def absent_from_image() -> set[str]:
    """Modules the runtime image lacks: those of distributions that pyproject's base requirements do not install,
    and our packages or modules it does not copy."""
    include = tomllib.loads((df.ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"][
        "include"
    ]
    sources = [
        src.rstrip("/")
        for i in df.stage("runtime")
        if i.keyword == "COPY" and "--from=" not in i.args
        for src in i.args.split()[:-1]
    ]
    absent = pk.modules_outside(pk.image_distributions())
    for package in (p.rstrip("*") for p in include):
        files = [s for s in sources if s.split("/")[0] == package]
        if package in files:  # the whole package is copied
            continue
        shipped = {Path(f).stem for f in files}
        absent |= (
            {f"{package}.{m.stem}" for m in (df.ROOT / package).glob("*.py") if m.stem not in shipped}
            if files
            else {package}
        )
    return absent


BIN = Path(sys.executable).parent
READY_TIMEOUT_S = 90.0
BLOCKER = """
import importlib.abc, sys
class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name in ABSENT or name.split(".")[0] in ABSENT:
            raise ModuleNotFoundError(f"{name} is not in the serving image")
sys.meta_path.insert(0, Blocked())
"""


def container_command(port: int) -> list[str]:
    """ENTRYPOINT + CMD of the runtime stage, listening on 127.0.0.1:port instead of 0.0.0.0:8000."""
    final = {i.keyword: i for i in df.stage("runtime")}
    argv = final["ENTRYPOINT"].exec_form() + final["CMD"].exec_form()
    argv[argv.index("--host") + 1] = "127.0.0.1"
    argv[argv.index("--port") + 1] = str(port)
    return [str(BIN / argv[0]), *argv[1:]]


def healthcheck(port: int) -> int:
    """The Dockerfile's HEALTHCHECK command against `port`; its exit status."""
    probe = {i.keyword: i for i in df.stage("runtime")}["HEALTHCHECK"].exec_form()
    argv = [
        sys.executable if probe[0] == "python3" else probe[0],
        *(a.replace(":8000/", f":{port}/") for a in probe[1:]),
    ]
    return subprocess.run(argv, capture_output=True, timeout=30).returncode


def container_env(model_dir: Path, blocker_dir: Path) -> dict[str, str]:
    """This machine's environment less PLANS_*, plus the image's ENV (CPU build) with the tiny model dir."""
    image = df.env("runtime", args={"PROVIDERS": "CPUExecutionProvider"})
    env = {k: v for k, v in os.environ.items() if not k.startswith("PLANS_")}
    env |= {k: v for k, v in image.items() if k not in ("PATH", "VIRTUAL_ENV")}
    env |= {"PLANS_MODEL_DIR": str(model_dir), "PLANS_MAX_QUEUE_DELAY_MS": "400", "PYTHONPATH": str(blocker_dir)}
    return env


def wait_ready(proc: subprocess.Popen, url: str, log: Path) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"plans-serve exited {proc.returncode}:\n{log.read_text()}"
        try:
            if httpx.get(f"{url}/v2/health/ready", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    pytest.fail(f"not ready after {READY_TIMEOUT_S} s:\n{log.read_text()}")


def random_feeds(engine: Engine, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random inputs of the graph's own shapes (batch 1); lam = 1, the wire default."""
    feeds = {
        k: rng.standard_normal(v.shape).astype(v.dtype) if v.dtype.kind == "f" else v
        for k, v in engine.example_feeds().items()
    }
    feeds["lam"] = np.ones(1, np.float32)
    return feeds


def inflight(url: str) -> float:
    for line in httpx.get(f"{url}/metrics", timeout=5).text.splitlines():
        if line.startswith('plans_inflight_requests{model="wote"}'):
            return float(line.split()[-1])
    return 0.0


def test_container_command_serves_passes_healthcheck_and_drains_on_sigterm(
    tiny_model_dir: Path, tmp_path: Path
) -> None:
    absent = absent_from_image()
    assert set(pk.TRAINING) <= absent  # the blocker blocks what it is for
    (tmp_path / "sitecustomize.py").write_text(f"ABSENT = {set(absent)!r}\n" + BLOCKER)
    port, log = free_port(), tmp_path / "serve.log"
    url = f"http://127.0.0.1:{port}"
    with log.open("w") as out:
        proc = subprocess.Popen(
            container_command(port),
            env=container_env(tiny_model_dir, tmp_path),
            cwd=tmp_path,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_ready(proc, url, log)
        assert healthcheck(port) == 0
        engine = Engine(tiny_model_dir / "wote" / "learned.onnx", warmup=False)
        feeds = random_feeds(engine, np.random.default_rng(0))
        expected = engine.run(feeds)
        inputs = {k: v for k, v in feeds.items() if k != "lam"}
        got = Client(url).predict("wote", **inputs, lam=1.0, cost_source="learned")
        for name in ("cost_map", "anchor_cost", "fused_scores", "best_anchor"):
            np.testing.assert_allclose(got[name], expected[name], rtol=1e-5, atol=1e-6, err_msg=name)

        # SIGTERM while a request waits in the batcher (queue delay 400 ms): it still gets its answer
        answers: list[dict[str, np.ndarray]] = []
        worker = threading.Thread(target=lambda: answers.append(Client(url).predict("wote", **inputs, lam=1.0)))
        worker.start()
        deadline = time.monotonic() + 10
        while inflight(url) < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        worker.join(timeout=30)
        # uvicorn drains, runs the lifespan shutdown, then re-raises the SIGTERM it caught, so the
        # status is 0 or "terminated by SIGTERM" (Docker shows 143) depending on plans-serve's handler
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM), log.read_text()
        assert "Application shutdown complete" in log.read_text()
        assert len(answers) == 1 and np.array_equal(answers[0]["best_anchor"], got["best_anchor"])
        assert "is not in the serving image" not in log.read_text()
        assert healthcheck(port) != 0  # nothing listens any more
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
