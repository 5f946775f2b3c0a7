"""Peer model servers for `plans-bench peers`: KServe's Python server, LitServe and Triton (through PyTriton)
around the same ONNX graph.

Each adapter is a script run by its own interpreter in its own virtual environment
(`.venv-peers/<peer>`, from the pinned `<peer>-requirements.txt` beside it), so it imports
neither this project nor its pins. `PEERS` says how the bench starts each one.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
VENVS = Path(".venv-peers")


@dataclass(frozen=True)
class Peer:
    """A peer server: its adapter script, its venv, the protocol it speaks and its readiness route."""

    name: str
    protocol: str  # "v2" (KServe V2 binary) or "json" (the v1 JSON body)
    ready_route: str  # may name the model: "{model}"
    package: str = ""  # the pinned package the peer is (default: its name)
    base_python: str = sys.executable  # the interpreter its venv is made from
    column_scalars: bool = False  # a per-sample scalar output comes back as (B, 1), not (B,)

    @property
    def script(self) -> Path:
        return HERE / f"{self.name}_server.py"

    @property
    def requirements(self) -> Path:
        return HERE / f"{self.name}-requirements.txt"

    @property
    def python(self) -> Path:
        return VENVS / self.name / "bin" / "python"

    def ready_path(self, model: str) -> str:
        return self.ready_route.format(model=model)

    def infer_path(self, model: str) -> str:
        return f"/v2/models/{model}/infer" if self.protocol == "v2" else "/predict"

    def command(
        self, onnx_path: Path, model: str, port: int, max_batch_size: int, batch_timeout_ms: float, threads: int
    ) -> list[str]:
        return [
            str(self.python),
            str(self.script),
            "--model-path",
            str(onnx_path),
            "--name",
            model,
            "--port",
            str(port),
            "--max-batch-size",
            str(max_batch_size),
            "--batch-timeout-ms",
            str(batch_timeout_ms),
            "--threads",
            str(threads),
        ]


PEERS = {
    p.name: p
    for p in (
        Peer("kserve", "v2", "/v2/health/ready"),
        Peer("litserve", "json", "/health"),
        # Triton's Python backend stub links the system's libpython3.11:
        # a venv of another 3.11 build fails at model load
        Peer(
            "triton",
            "v2",
            "/v2/models/{model}/ready",
            package="nvidia-pytriton",
            base_python="/usr/bin/python3.11",
            column_scalars=True,
        ),
    )
}


def ensure_venv(peer: Peer, timeout_s: float = 1200.0) -> Path:
    """The peer's interpreter, (re)creating its virtual environment from the pinned requirements when they changed."""
    import hashlib
    import subprocess

    stamp = VENVS / peer.name / ".requirements-sha256"
    want = hashlib.sha256(peer.requirements.read_bytes()).hexdigest()
    if peer.python.exists() and stamp.exists() and stamp.read_text() == want:
        return peer.python
    print(f"creating {VENVS / peer.name} from {peer.requirements} (once)", flush=True)
    subprocess.run([peer.base_python, "-m", "venv", "--clear", str(VENVS / peer.name)], check=True, timeout=120)
    subprocess.run(
        [str(peer.python), "-m", "pip", "install", "--quiet", "-r", str(peer.requirements)],
        check=True,
        timeout=timeout_s,
    )
    stamp.write_text(want)
    return peer.python
