"""NVIDIA's perf_analyzer as a load generator: its input data, its command line, its CSV.

perf_analyzer (C++, the `tritonclient==2.40.0` wheel's `bin/perf_analyzer`; newer wheels no longer ship it) reads
the model's configuration and metadata from the server, sends one request per concurrent slot over HTTP or gRPC
(optionally with its inputs and outputs in system shared memory), and reports client throughput and latency, and the
server's own queue and compute split from the statistics extension. `make perf-deps` installs it into
`.venv-perf` (never `.venv`) from bench/perf-requirements.txt: it needs Debian's `libb64-0d` and `libcudart.so.12`,
which the `nvidia-cuda-runtime-cu12` wheel carries (its `lib/` goes on LD_LIBRARY_PATH; no GPU is used).
"""

from __future__ import annotations

import base64
import csv
import io
import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from bench.loadgen import wait_bounded
from model.contract import COUPLER_OUTPUTS, INPUT_NAMES, LAMBDA_INPUT, SCORER_OUTPUTS

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-perf"  # `make perf-deps`
CUDART = "lib/python3*/site-packages/nvidia/cuda_runtime/lib"  # libcudart.so.12, inside VENV (a glob)
# perf_analyzer names its regions after the tensors, its keys "/" + name (+ "_0_0" for an input): the server must
# let those keys in (PLANS_SHM_KEY_PREFIX takes several prefixes, comma-separated)
TENSORS = tuple(dict.fromkeys(n for n in INPUT_NAMES + SCORER_OUTPUTS + COUPLER_OUTPUTS if n != LAMBDA_INPUT))
SHM_KEY_PREFIX = ",".join("/" + name for name in TENSORS)
PROTOCOLS = {"http": "http", "grpc": "grpc", "http-shm": "http", "grpc-shm": "grpc"}  # transport -> its -i
# the CSV's columns (perf_analyzer -f FILE --verbose-csv) -> ours; latencies are microseconds there
CLIENT_COLUMNS = {"Inferences/Second": "infer_per_s", "Avg latency": "avg_ms"} | {
    f"p{q} latency": f"p{q}_ms" for q in (50, 90, 95, 99)
}
SERVER_COLUMNS = {
    "Server Queue": "server_queue_ms",
    "Server Compute Input": "server_compute_input_ms",
    "Server Compute Infer": "server_compute_infer_ms",
    "Server Compute Output": "server_compute_output_ms",
}


def binary(venv: Path = VENV) -> tuple[Path, dict[str, str]]:
    """The executable and the environment it runs in, or a message that says how to install it."""
    exe = venv / "bin" / "perf_analyzer"
    if not exe.is_file():
        raise RuntimeError(f"perf_analyzer is not installed at {exe}: `make perf-deps`")
    libs = [*map(str, venv.glob(CUDART)), os.environ.get("LD_LIBRARY_PATH", "")]
    return exe, {**os.environ, "LD_LIBRARY_PATH": ":".join(p for p in libs if p)}


def input_data(arrays: dict[str, np.ndarray]) -> dict:
    """perf_analyzer's `--input-data` JSON for one request: each input's first sample as base64 little-endian
    bytes with its shape without the batch axis (perf_analyzer stacks `-b` copies of it). Every dtype is sent as
    the model configuration declares it, so float16 arrays are widened to float32 (the graphs' type)."""
    entry = {}
    for name, array in arrays.items():
        sample = np.ascontiguousarray(array[0], dtype=np.float32 if array.dtype == np.float16 else array.dtype)
        raw = sample.astype(sample.dtype.newbyteorder("<"), copy=False).tobytes()
        entry[name] = {"b64": base64.b64encode(raw).decode("ascii"), "shape": list(sample.shape)}
    return {"data": [entry]}


def write_input_data(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(input_data(arrays)))
    return path


def command(
    exe: Path, target: str, model: str, transport: str, data: Path, concurrency: int, window_ms: int, csv_path: Path
) -> list[str]:
    """One closed-loop measurement at `concurrency`: time windows of `window_ms`, up to 5, the last three within 50%
    of each other (a shared machine is noisy; perf_analyzer's default 10% rarely settles on it)."""
    cmd = [str(exe), "-m", model, "-i", PROTOCOLS[transport], "-u", target, "--input-data", str(data)]
    cmd += ["--concurrency-range", str(concurrency), "--measurement-interval", str(window_ms)]
    cmd += ["--stability-percentage", "50", "--max-trials", "5", "-f", str(csv_path), "--verbose-csv"]
    return cmd + (["--shared-memory", "system"] if transport.endswith("-shm") else [])


def parse_csv(text: str) -> dict[str, float]:
    """The first row of perf_analyzer's CSV: inferences/s, client latencies and (when the server reported
    statistics) its queue and compute split, in ms."""
    rows = list(csv.DictReader(io.StringIO(text)))
    if not rows:
        raise RuntimeError(f"perf_analyzer wrote no measurement:\n{text[-2000:]}")
    row = rows[0]
    out = {"concurrency": float(row["Concurrency"]), "infer_per_s": float(row["Inferences/Second"])}
    for column, key in (CLIENT_COLUMNS | SERVER_COLUMNS).items():
        if column in row and key != "infer_per_s":
            out[key] = float(row[column]) / 1e3
    return out


def run(cmd: list[str], env: dict[str, str], csv_path: Path, limit_s: float) -> dict:
    """Run one measurement (killed past `limit_s`): its parsed row, exit status, output tail and CPU seconds."""
    with tempfile.TemporaryFile() as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        usage = wait_bounded(proc, limit_s)
        out.seek(0)
        text = out.read().decode(errors="replace")
    result = {"returncode": proc.returncode, "client_cpu_s": usage.ru_utime + usage.ru_stime, "output": text[-2000:]}
    if proc.returncode == 0:
        result |= parse_csv(csv_path.read_text())
    return result
