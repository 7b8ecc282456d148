# One command to set up and run the main job, one to set up and run the tests.
#   make deploy   -> creates .venv, installs minions + the local backend, trains CartPole-v1
#   make test     -> the same setup plus dev tools, then lint, types, proto drift and pytest
#   make setup TORCH_INDEX=cpu -> install torch from PyTorch's CPU wheel index first (no CUDA)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
ARGS ?=

# torch's version is pinned once, in pyproject.toml; this reads it from there.
TORCH_VERSION := $(shell sed -n 's/^ *"torch==\([^"]*\)".*/\1/p' pyproject.toml)
# Opt in with TORCH_INDEX=cpu (or cu126, ...: any of https://download.pytorch.org/whl/NAME)
# or TORCH_INDEX_URL=URL to install that torch build before the rest; pip then keeps it,
# as it satisfies the pin (on a new .venv: `make clean` first to switch). Unset, pip takes
# torch from PyPI, which on Linux is the CUDA build (several GB).
TORCH_INDEX ?=
TORCH_INDEX_URL ?= $(if $(TORCH_INDEX),https://download.pytorch.org/whl/$(TORCH_INDEX))

.PHONY: setup setup-dev deploy test lint lint-infra protos bench browser clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml backends/local/pyproject.toml
	$(if $(TORCH_INDEX_URL),$(if $(TORCH_VERSION),,$(error no "torch==VERSION" pin found in \
		pyproject.toml))$(BIN)/pip install -q --index-url $(TORCH_INDEX_URL) torch==$(TORCH_VERSION))
	$(BIN)/pip install -q -e . -e backends/local
	touch $@

# The cloud backends and their emulators' test dependencies: tests run all of them.
$(STAMP)-dev: $(STAMP) backends/azure/pyproject.toml backends/aws/pyproject.toml \
		backends/ray/pyproject.toml
	$(BIN)/pip install -q -e '.[dev]' -e 'backends/azure[test]' -e 'backends/aws[test]' \
		-e 'backends/ray[test]'
	touch $@

setup: $(STAMP)

setup-dev: $(STAMP)-dev

# `minions deploy` exits 1 when a run stops before its target (round limit, budget): a
# finished run, not a failed make. Bad input (2) and interrupts (130) pass through.
deploy: setup
	@$(BIN)/minions deploy --backend local $(ARGS); rc=$$?; \
	if [ $$rc -eq 1 ]; then echo "make deploy: the run stopped before its target (minions" \
		"exit code 1: round limit or budget, see the summary above)" >&2; exit 0; fi; \
	exit $$rc

# Infra templates and images, linted from a venv of their own (checkov pins many packages).
INFRA_VENV ?= .venv-infra
$(INFRA_VENV)/.installed:
	$(PY) -m venv $(INFRA_VENV)
	$(INFRA_VENV)/bin/pip install -q checkov==3.3.30 cfn-lint==1.58.0
	touch $@

lint-infra: $(INFRA_VENV)/.installed
	$(INFRA_VENV)/bin/checkov -d infra --compact --quiet --skip-download
	if ls infra/aws/*.yaml >/dev/null 2>&1; then $(INFRA_VENV)/bin/cfn-lint infra/aws/*.yaml; fi

lint: setup-dev lint-infra
	$(BIN)/ruff check minions backends tests bench scripts
	$(BIN)/mypy
	$(BIN)/python scripts/gen_protos.py --check

# The report test drives Debian's headless Chromium (/usr/bin/chromium).
browser:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; \
	else \
		echo "make test needs chromium (the report test's headless browser): run" \
			"'sudo apt-get update && sudo apt-get install -y chromium' (Debian)," \
			"or run make as root, and retry" >&2; exit 1; \
	fi

# The suite on PYTEST_WORKERS pytest-xdist workers: its tests mostly wait on runtime
# processes and gRPC (about 0.9 of 2 cores busy), so 2 workers on 2 cores take about
# half the time of one. Steal work so the longest tests do not end up last on a worker.
# ARGS="-n 0" runs it in one process.
PYTEST_WORKERS ?= 2
test: lint browser
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal $(ARGS)

protos: setup-dev
	$(BIN)/python scripts/gen_protos.py

bench: setup-dev
	$(BIN)/pip install -q -e '.[bench]'
	$(BIN)/python bench/cartpole_vs_sb3.py
	$(BIN)/python bench/overheads.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
