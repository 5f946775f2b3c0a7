# Two commands do all the set-up on a fresh clone: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run test test-all clean

$(VENV): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(VENV)

run: $(VENV)
	$(BIN)/plans

test: $(VENV)
	$(BIN)/pytest -q -m "not slow"

test-all: $(VENV)
	$(BIN)/pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
