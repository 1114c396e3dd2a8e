# Set-up and the two entry points. Both create .venv if missing and install the project into it.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.pbts-installed

.PHONY: demo test bench experiments sysdeps install clean egm-proto

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

# torch is pinned first so that pip takes the CPU wheel, not a CUDA build.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "torch==2.13.0"
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

# Optional system packages: Graphviz (diagram SVG), Chromium (Meshcat screenshot test), EGL (rendering).
sysdeps:
	-bash scripts/install-system-deps.sh

demo: $(STAMP) sysdeps
	$(VENV)/bin/pbts demo --out runs/demo --overwrite

test: $(STAMP) sysdeps
	$(PY) -m pytest -q

# The paper's experiments, and docs/results.md from them (about 15 minutes on 2 cores).
experiments: $(STAMP)
	$(VENV)/bin/pbts experiment all --out runs/experiments --overwrite --report docs/results.md

bench: $(STAMP)
	$(VENV)/bin/pbts bench --out runs/bench.json --report docs/performance.md --speed-paths docs/speed_paths.json

# pbts_drake/hardware/egm_pb2.py from egm.proto, by grpcio-tools' protoc in a throwaway venv (not .venv).
PROTOC_VENV ?= /tmp/pbts-protoc-venv
GRPCIO_TOOLS ?= 1.86.0
egm-proto:
	test -x $(PROTOC_VENV)/bin/python || $(PYTHON) -m venv $(PROTOC_VENV)
	$(PROTOC_VENV)/bin/python -m pip install -q "grpcio-tools==$(GRPCIO_TOOLS)"
	cd pbts_drake/hardware && $(abspath $(PROTOC_VENV))/bin/python -m grpc_tools.protoc -I. --python_out=. egm.proto
	sed -i '1i # Generated from egm.proto by `make egm-proto` (grpcio-tools $(GRPCIO_TOOLS)); do not edit.' \
		pbts_drake/hardware/egm_pb2.py

clean:
	rm -rf runs build *.egg-info
