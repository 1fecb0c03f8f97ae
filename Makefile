# exo-hlc: `make run` (the whole controller, simulated) and `make test` do all set-up themselves.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# torch first, pinned: a bare `torch` requirement could pull a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: setup bytecode run test test-hil test-fast lint bench eval train clean

$(STAMP): pyproject.toml
	@bash deploy/system-packages.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH)
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)

# Every `exo` process imports the project's modules at start: compiled once here, not by each start
# where bytecode is not written (PYTHONDONTWRITEBYTECODE; a one-shot `exo pilot command` spent 0.1 s
# of its 0.4 s of CPU compiling, docs/benchmarks.md). Only changed files are recompiled.
bytecode: $(STAMP)
	@$(PY) -m compileall -q -j 0 shared exo services bridge_can recorder bench tests > /dev/null

run: bytecode
	$(VENV)/bin/exo up --sim

test: bytecode
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -rs --durations=20

# The SocketCAN suite (tests/hil) on vcan0 natively, else in a user-mode Linux guest (docs/hil.md).
# Not part of `test` until it passes reliably in the one-CPU guest of this machine.
test-hil: bytecode
	$(PY) tests/hil/run.py

test-fast: bytecode
	$(PY) -m pytest -q -rs -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: bytecode
	$(VENV)/bin/exo bench --json bench/results.json

eval: $(STAMP)
	$(VENV)/bin/exo eval --data ../shared/data/*.parquet --json out/eval.json --plots out/eval

train: $(STAMP)
	$(VENV)/bin/exo train all --data ../shared/data/schreiber2019_strides.parquet ../shared/data/moissenet2019_knee_cycles.parquet --out models/ --report out/train

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
