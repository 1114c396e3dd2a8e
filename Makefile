# Set-up and the two entry points. Both create .venv if missing and install into it what they need:
# `make demo` the package and its run-time dependencies; `make test` also the dev extra (pytest and
# the tests' own needs) and the scale extra (Ray, PostgreSQL's driver: docs/scaling.md), so that
# the scale-out's tests run too.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.pbts-installed
TEST_STAMP := $(VENV)/.pbts-test-installed
NOTEBOOKS_STAMP := $(VENV)/.pbts-notebooks-installed

# PyTorch's CPU build, asked for by name (+cpu) from PyTorch's CPU index: PyPI's torch is the CUDA
# build, some GB more. It is installed first, alone (--no-deps: its dependencies come with the
# project's, from the usual index), so that only "torch" is looked up on TORCH_INDEX. One retry
# rather than pip's five: where that index cannot be reached (offline, the wheel in pip's
# find-links) pip moves on after a second and one warning, not ten seconds of them.
TORCH_VERSION ?= 2.13.0
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH_PIP_OPTIONS ?= --retries 1 --timeout 30
# pytest's workers: the suite on every core (pytest-xdist, in the dev extra); -n 0 runs it in one process.
PYTEST_WORKERS ?= auto

.PHONY: demo test bench experiments lab notebooks sysdeps sysdeps-demo install install-test clean egm-proto

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_PIP_OPTIONS) --no-deps --extra-index-url $(TORCH_INDEX) "torch==$(TORCH_VERSION)+cpu"
	$(PY) -m pip install -q -e .
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install -q -e ".[dev,scale,notebooks]"
	touch $(TEST_STAMP)

$(NOTEBOOKS_STAMP): $(STAMP)
	$(PY) -m pip install -q -e ".[notebooks]"
	touch $(NOTEBOOKS_STAMP)

install: $(STAMP)

install-test: $(TEST_STAMP)

# Optional system packages: Graphviz (diagram SVG) and EGL (rendering) for the demo; for the tests
# also Chromium (Meshcat screenshot test) and PostgreSQL (distributed search tests).
sysdeps-demo:
	-bash scripts/install-system-deps.sh demo

sysdeps:
	-bash scripts/install-system-deps.sh test

demo: $(STAMP) sysdeps-demo
	$(VENV)/bin/pbts demo --out runs/demo --overwrite

test: $(TEST_STAMP) sysdeps
	$(PY) -m pytest -q -n $(PYTEST_WORKERS)

# The paper's experiments, and docs/results.md from them (about 10 minutes: docs/results.md gives
# the last run's time, 9.6 min).
experiments: $(STAMP)
	$(VENV)/bin/pbts experiment all --out runs/experiments --overwrite --report docs/results.md

# JupyterLab on the notebooks, on the loopback interface (it prints the address with its token;
# as root, in a container, it needs --allow-root).
lab: $(NOTEBOOKS_STAMP) sysdeps-demo
	$(VENV)/bin/jupyter lab --ip=127.0.0.1 --no-browser $(if $(filter 0,$(shell id -u)),--allow-root) notebooks/

# Every notebook executed in full and exported with its outputs (the diagrams, the Meshcat
# replays, the plots) to docs/notebooks/NAME.html.
notebooks: $(NOTEBOOKS_STAMP) sysdeps-demo
	cd notebooks && $(abspath $(VENV))/bin/jupyter nbconvert --to html --execute --ExecutePreprocessor.timeout=3600 \
		--output-dir ../docs/notebooks *.ipynb

bench: $(STAMP)
	$(VENV)/bin/pbts bench --out runs/bench.json --report docs/performance.md --speed-paths docs/speed_paths.json

# pbts_drake/abb/egm_pb2.py from egm.proto, by grpcio-tools' protoc in a throwaway venv (not .venv).
PROTOC_VENV ?= /tmp/pbts-protoc-venv
GRPCIO_TOOLS ?= 1.86.0
egm-proto:
	test -x $(PROTOC_VENV)/bin/python || $(PYTHON) -m venv $(PROTOC_VENV)
	$(PROTOC_VENV)/bin/python -m pip install -q "grpcio-tools==$(GRPCIO_TOOLS)"
	cd pbts_drake/abb && $(abspath $(PROTOC_VENV))/bin/python -m grpc_tools.protoc -I. --python_out=. egm.proto
	sed -i '1i # Generated from egm.proto by `make egm-proto` (grpcio-tools $(GRPCIO_TOOLS)); do not edit.' \
		pbts_drake/abb/egm_pb2.py

clean:
	rm -rf runs build *.egg-info
