"""The GPU path (`bench/gpu.sh` runs it): both presets at batch 1, 8, 32 on the CPU provider, CUDA
(plain `run`, and CUDA graphs + IO binding), and TensorRT fp16, each only where this machine really
runs it (a provider that falls back to CPU is reported unavailable, not timed). Every provider's
outputs are checked against the CPU provider's: fp32 within 1e-4, fp16 within 1e-2, as the largest
absolute difference relative to the output's largest magnitude. Bounded in time as a whole."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from bench import graphs, report
from bench.gpu_engine import BoundEngine, ProviderOptions
from bench.timing import Budget, summarize, time_calls
from model.contract import PARITY_TOLERANCE
from service.engine import CPU, CUDA, TENSORRT

BATCHES = (1, 8, 32)
TOLERANCE = {p: PARITY_TOLERANCE[p] for p in ("fp32", "fp16")}  # the export's parity bounds
# name -> (providers, options, IO binding, precision)
CONFIGS = {
    "cpu": ((CPU,), ProviderOptions(), False, "fp32"),
    "cuda": ((CUDA,), ProviderOptions(), False, "fp32"),
    "cuda graph+iobinding": ((CUDA,), ProviderOptions(cuda_graph=True), True, "fp32"),
    "tensorrt fp16": (
        (TENSORRT, CUDA),
        ProviderOptions(trt_fp16=True, trt_cache_dir="runs/bench/trt-cache"),
        False,
        "fp16",
    ),
}


def card() -> str:
    """The GPU's name from nvidia-smi, or 'no NVIDIA GPU'."""
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True, timeout=20
        )
        return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else "no NVIDIA GPU"
    except (OSError, subprocess.TimeoutExpired):
        return "no NVIDIA GPU"


def rel_error(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> float:
    """Largest |got - want| / max |want| over the float outputs."""
    errs = [
        float(np.max(np.abs(got[n].astype(np.float64) - w)) / max(float(np.max(np.abs(w))), 1e-12))
        for n, w in want.items()
        if w.dtype.kind == "f"
    ]
    return max(errs, default=0.0)


def measure(
    name: str, path: Path, feeds: dict[str, np.ndarray], want: dict[str, np.ndarray] | None, budget: Budget
) -> dict:
    """One provider config at one batch: availability, error against CPU, median and p99."""
    providers, options, bound, precision = CONFIGS[name]
    engine = BoundEngine(path, providers=(*providers, CPU), options=options, warmup=False)
    if engine.fallback:
        return {"status": f"unavailable (runs on {engine.provider})"}
    run = (lambda: engine.run_bound(feeds)) if bound else (lambda: engine.run(feeds))
    got = run()
    s = summarize(time_calls(run, budget))
    if want is None:  # the CPU provider: the reference the others are checked against
        return s | {"status": "reference", "outputs": got}
    err = rel_error(got, want)
    ok = err <= TOLERANCE[precision]
    return s | {
        "status": "ok" if ok else f"MISMATCH (rel err {err:.1e} > {TOLERANCE[precision]:g})",
        "rel_err": err,
        "outputs": got,
    }


def _hard_limit(signum: int, frame: object) -> None:
    raise TimeoutError("SIGTERM at the script's hard time limit")


def cell(
    name: str,
    path: Path,
    feeds: dict[str, np.ndarray],
    want: dict[str, np.ndarray] | None,
    budget: Budget,
    stop_at: float,
) -> dict:
    """One provider at one batch size, unless the deadline passed; a provider that fails says why."""
    if time.monotonic() > stop_at:
        return {"status": "skipped (deadline)"}
    if name != "cpu" and want is None:
        return {"status": "skipped (no CPU reference)"}
    try:
        return measure(name, path, feeds, want, budget)
    except Exception as exc:  # a provider that fails on this graph or shape: say so, go on
        return {"status": f"failed: {type(exc).__name__}: {str(exc)[:120]}"}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--presets", default="wote,resworld")
    p.add_argument("--batches", default=",".join(map(str, BATCHES)))
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--tiny", action="store_true", help="tiny configs (a smoke run)")
    p.add_argument("--seconds", type=float, default=2.0, help="at most this long per cell")
    p.add_argument("--deadline", type=float, default=420.0, help="seconds for the whole run; later cells are skipped")
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    args = p.parse_args(argv)
    stop_at = time.monotonic() + args.deadline
    budget = Budget(iters=100, seconds=args.seconds, warmup=3)
    signal.signal(signal.SIGTERM, _hard_limit)
    models = {p: graphs.prepare(p, args.tiny) for p in args.presets.split(",")}
    cells = [(p, b) for p in models for b in map(int, args.batches.split(","))]
    feeds = {(p, b): graphs.feeds(models[p], b) for p, b in cells}  # made once: resworld's B=32 is 1.3 GB
    want: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    rows = []
    try:
        for name in args.configs.split(","):  # provider by provider: the slow TensorRT builds come last
            for preset, batch in cells:
                r = cell(
                    name, models[preset].onnx_path, feeds[(preset, batch)], want.get((preset, batch)), budget, stop_at
                )
                if name == "cpu" and "outputs" in r:
                    want[(preset, batch)] = r["outputs"]
                r.pop("outputs", None)
                rows.append({"preset": preset, "batch": batch, "config": name, **r})
                print(
                    f"{preset:9s} B={batch:<3d} {name:22s} {r.get('median_ms', float('nan')):9.3f} ms  {r['status']}",
                    flush=True,
                )
    except TimeoutError as exc:  # gpu.sh's hard limit: report what was measured
        print(f"stopped: {exc}", flush=True)
    rows.sort(key=lambda r: (list(models).index(r["preset"]), r["batch"]))
    base = {(r["preset"], r["batch"]): r["median_ms"] for r in rows if r["config"] == "cpu" and "median_ms" in r}
    for r in rows:
        if "median_ms" in r and (r["preset"], r["batch"]) in base:
            r["speedup_vs_cpu"] = base[(r["preset"], r["batch"])] / r["median_ms"]
    result = report.header(["gpu", *(argv or [])]) | {"card": card(), "tolerance": TOLERANCE, "rows": rows}
    cols = [
        ("preset", "preset", ""),
        ("B", "batch", "d"),
        ("provider", "config", ""),
        ("median ms", "median_ms", ".3f"),
        ("p99 ms", "p99_ms", ".3f"),
        ("x CPU", "speedup_vs_cpu", ".2f"),
        ("rel err", "rel_err", ".1e"),
        ("status", "status", ""),
    ]
    result["command"] = "bash bench/gpu.sh " + " ".join(argv or [])
    name = "gpu-" + result["card"].lower().replace(" ", "-")
    report.write(args.out, name, result, f"Card: {result['card']}\n\n" + report.table(rows, cols))
    print(json.dumps({"card": result["card"], "json": str(args.out / f"{name}.json")}))
    print(f"\nCard: {result['card']}\n" + report.table(rows, cols))


if __name__ == "__main__":
    main()
