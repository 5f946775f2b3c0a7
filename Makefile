# Two commands do all the set-up on a fresh clone: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# what make test needs: training and export (torch), the test tools, and Ray for tests/deploy/test_ray.py
EXTRAS := train,test,ray

.PHONY: run test lint typecheck grpc-stubs test-all clean bench-deps perf-deps bench-latency bench-load bench-perf bench-peers fuzz bench-soak bench-checks

$(VENV): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[$(EXTRAS)]'
	touch $(VENV)

run: $(VENV)
	@if ls weights/*.safetensors >/dev/null 2>&1; then $(BIN)/python -m export.cli --weights-dir weights --out models --if-stale; fi
	@test -f models/wote/learned.onnx -a -f models/resworld/coupler.onnx || { echo "make run: no exported graphs in models/ (and no weights/<preset>.safetensors to export)"; exit 1; }
	$(BIN)/plans-serve --host 127.0.0.1 --port 8000 --models wote,resworld --model-dir models

test: $(VENV) lint typecheck
	$(BIN)/pytest -q -m "not slow"

lint: $(VENV)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# mypy over service/ and model/contract.py ([tool.mypy] in pyproject.toml)
typecheck: $(VENV)
	$(BIN)/mypy

# service/grpc/descriptor.py from service/grpc/inference.proto (a test fails while it is stale)
grpc-stubs: $(VENV)
	$(BIN)/python -m service.grpc.regenerate

test-all: $(VENV)
	$(BIN)/pytest -q

# The full fuzz run (SECURITY.md): schemathesis >= 500 cases over every route, hypothesis on the decoders; minutes.
fuzz: $(VENV)
	$(BIN)/pytest -q -s -m slow tests/reliability

# Benchmarks (bench/, docs/bench.md): minutes each, not part of `make test`; results go to bench/results/.
bench-deps: $(VENV)
	@command -v wrk >/dev/null || { apt-get update -qq && apt-get install -y -qq wrk; }
	@test -x $(BIN)/py-spy || $(BIN)/pip install --quiet -e '.[$(EXTRAS),bench]'

# perf_analyzer (bench/perf_analyzer.py) in a venv of its own, never .venv: bench/perf-requirements.txt, libb64 from apt
perf-deps:
	@dpkg -s libb64-0d >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq libb64-0d; }
	@test -x .venv-perf/bin/perf_analyzer || { $(PY) -m venv .venv-perf && .venv-perf/bin/pip install --quiet -r bench/perf-requirements.txt; }

bench-latency: $(VENV)
	$(BIN)/plans-bench latency

bench-load: $(VENV) bench-deps
	$(BIN)/plans-bench load

bench-perf: $(VENV) bench-deps perf-deps
	$(BIN)/plans-bench perf

bench-peers: $(VENV) bench-deps
	$(BIN)/plans-bench peers

# 5% hostile requests mixed in (bench/hostile.py); shared memory on, so that its hostile kinds run too
bench-soak: $(VENV) bench-deps
	$(BIN)/plans-bench soak --service-env PLANS_SHARED_MEMORY=true

bench-checks: $(VENV)
	$(BIN)/plans-bench checks

clean:
	rm -rf $(VENV) build *.egg-info
