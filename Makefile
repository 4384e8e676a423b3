# Every set-up step a fresh machine needs lives here, so `make test` is the one
# command a new user (and CI) types.
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PY ?= python3
# This machine's pip config lists local wheel folders that may be absent; hide that noise only.
QUIET := 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo lint venv sysdeps clean

sysdeps:
	@bash scripts/ensure_sysdeps.sh

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip $(QUIET)
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(QUIET)
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster]' $(QUIET)
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q tests; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

demo: $(STAMP)
	PY=$(BIN)/python bash scripts/make_demo.sh
	$(BIN)/python -m pytest -q tests/render/test_demo.py

lint: $(STAMP)
	$(BIN)/ruff check pointweave ingest synth pipelines tests scripts benchmarks examples

clean:
	rm -rf $(VENV) build *.egg-info
