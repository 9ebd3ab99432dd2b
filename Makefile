VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-all demo experiments lint bench clean

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

## test: the default test suite (slow tests excluded)
test: $(STAMP)
	$(PY) -m pytest -n 2 -q

## test-all: every test, the slow ones included
test-all: $(STAMP)
	$(PY) -m pytest -n 2 -q -m ""

## demo: the main job on the built-in defaults
demo: $(STAMP)
	$(VENV)/bin/bennu-hd demo --out demo_out

## experiments: render, train and evaluate the paper's experiments 1 and 2 (docs/results)
experiments: $(STAMP)
	BIN=$(VENV)/bin/bennu-hd bash scripts/experiments.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(STAMP)
	$(PY) bench/bench_alhat.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
