#!/usr/bin/env bash
# The GPU path: both presets at batch 1, 8, 32 on CPU, CUDA (plain, and CUDA graphs + IO binding) and
# TensorRT fp16, each only where available, outputs checked against CPU; a short table last.
# Installs nothing and reaches no network: it uses the project's .venv (onnxruntime-gpu runs every
# provider) and the graphs under runs/bench/models (exported here first if absent, with the CPU torch).
# Usage: bash bench/gpu.sh [--tiny] [--presets wote,resworld] [--batches 1,8,32] [--deadline SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PY:-.venv/bin/python}"
export PIP_NO_INDEX=1 PIP_DISABLE_PIP_VERSION_CHECK=1 HF_HUB_OFFLINE=1
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
else
  echo "nvidia-smi not found: only the CPU rows will be measured"
fi
# 480 s hard limit for the whole script (the Python side stops starting new cells at --deadline, 420 s).
exec timeout --signal=TERM --kill-after=10 480 "$PY" -m bench.gpu "$@"
