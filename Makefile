# irisnav: `make demo` and `make test` are all a newcomer needs (they create .venv themselves).
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TRAIN_STAMP := $(VENV)/.installed-train
# keep Rerun's and onnxruntime's per-user files inside the project
export XDG_CONFIG_HOME := $(CURDIR)/.cache/xdg/config
export XDG_DATA_HOME := $(CURDIR)/.cache/xdg/data
export XDG_CACHE_HOME := $(CURDIR)/.cache/xdg/cache
export OMP_NUM_THREADS ?= 1

.PHONY: venv venv-train test test-fast test-train test-distributed demo lint bench clean

venv: $(STAMP)

# the pipeline, its tools and its tests: no torch (PyTorch is for training the detector only)
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	@touch $@

# the [train] extra (torch, onnx) for `irisnav train-detector` and tests/training/
venv-train: $(TRAIN_STAMP)

$(TRAIN_STAMP): $(STAMP)
	$(PY) -m pip install -q -e ".[dev,train]"
	@touch $@

test: venv
	@$(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests: that is a failure here"; exit 1; fi; \
	exit $$rc

# the detector's training code that needs torch (not part of `make test`: tests/training/ is left out there)
test-train: venv-train
	$(PY) -m pytest -q tests/training

# this issue's suite alone: three machines as network namespaces over mutual TLS, faults, fuzzed
# decoders. Needs root (CI runs as root); the fixtures apt-get install iproute2 / openssl if missing.
test-distributed: venv
	$(PY) -m pytest -q tests/test_distributed_*.py tests/test_fuzz_*.py

test-fast: venv
	@start=$$(date +%s); $(PY) -m pytest -q -m "not slow"; rc=$$?; \
	echo "make test-fast: $$(( $$(date +%s) - start )) s (slow tests left out: make test runs them)"; exit $$rc

demo: venv
	$(PY) -m irisnav demo deploy/local.toml --duration 20 --rrd demo.rrd --mcap demo.mcap

# ruff, mypy, and the import contracts of pyproject.toml (the layers of docs/ARCHITECTURE.md §4)
lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy schemas services irisnav
	$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf .cache demo.rrd demo.mcap .pytest_cache .mypy_cache .ruff_cache
