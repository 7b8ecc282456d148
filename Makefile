# One command to set up and run the main job, one to set up and run the tests.
#   make deploy   -> creates .venv, installs minions + the local backend, trains CartPole-v1
#   make test     -> the same setup plus dev tools, then lint, types, proto drift and pytest
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
ARGS ?=

.PHONY: setup setup-dev deploy test lint lint-infra protos bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml backends/local/pyproject.toml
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

deploy: setup
	$(BIN)/minions deploy --backend local $(ARGS)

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

test: lint
	$(BIN)/python -m pytest -q $(ARGS)

protos: setup-dev
	$(BIN)/python scripts/gen_protos.py

bench: setup-dev
	$(BIN)/pip install -q -e '.[bench]'
	$(BIN)/python bench/cartpole_vs_sb3.py
	$(BIN)/python bench/overheads.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
