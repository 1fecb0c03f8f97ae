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

# Ruff, the host suite, then the SocketCAN suite (tests/hil: natively on vcan0, else in a user-mode
# Linux guest on virtual time, docs/hil.md). Both always run; the output ends with where the HIL suite
# ran, both summary lines (or its SKIPPED line) and each failure with its first error line; the
# status fails if either failed. Where the guest's kernel is not cached yet it is built beside the host suite under
# SCHED_IDLE (only the CPU the suite leaves).
TEST_LOGS := $(VENV)/test-logs
SUMMARY_LINE := '^[0-9]+ [a-z]+.* in [0-9.]+s|^HIL suite SKIPPED'
FAILED_LINE := '^(FAILED|ERROR) '
# Each failure's first `E` line, after its section's name: pytest's own short summary is cut to the
# terminal's width ("- Asser..."), which hid what failed in CI's tail.
FIRST_ERROR := awk '/^_+ .+ _+$$/ {sub(/^_+ /, ""); sub(/ _+$$/, ""); name = $$0; next} \
	name != "" && /^E / {sub(/^E +/, ""); print "  " name ": " substr($$0, 1, 300); name = ""}'
test: bytecode
	$(VENV)/bin/ruff check .
	@mkdir -p $(TEST_LOGS); host=0; hil=0; \
	chrt --idle 0 $(PY) tests/hil/kernel.py --if-needed > $(TEST_LOGS)/hil-kernel.log 2>&1 & kernel=$$!; \
	$(PY) -m pytest -q -rfEs --durations=20 2>&1 | tee $(TEST_LOGS)/host.log; host=$${PIPESTATUS[0]}; \
	wait $$kernel; grep -v "files compiled" $(TEST_LOGS)/hil-kernel.log; \
	$(PY) tests/hil/run.py 2>&1 | tee $(TEST_LOGS)/hil.log; hil=$${PIPESTATUS[0]}; \
	grep -m 1 '^HIL: ' $(TEST_LOGS)/hil.log; \
	echo "host suite: $$(grep -E $(SUMMARY_LINE) $(TEST_LOGS)/host.log | tail -n 1)"; \
	grep -E $(FAILED_LINE) $(TEST_LOGS)/host.log | cut -c 1-400; $(FIRST_ERROR) $(TEST_LOGS)/host.log; \
	grep -E $(SUMMARY_LINE) $(TEST_LOGS)/hil.log | tail -n 1 | sed -E 's/^([0-9])/HIL suite: \1/'; \
	grep -E $(FAILED_LINE) $(TEST_LOGS)/hil.log | cut -c 1-400; $(FIRST_ERROR) $(TEST_LOGS)/hil.log; \
	[ $$host -eq 0 ] && [ $$hil -eq 0 ]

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
