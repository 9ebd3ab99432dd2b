VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

RAY_VENV ?= .venv-ray
RAY_STAMP := $(RAY_VENV)/.installed

.PHONY: test test-all test-ray ray-env demo experiments lint bench clean

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

## test: the default test suite (slow tests excluded)
test: $(STAMP)
	$(PY) -m pytest -n 2 -q

## test-all: every test, the slow ones included
test-all: $(STAMP)
	$(PY) -m pytest -n 2 -q -m ""

## ray-env: .venv-ray with the [ray] extra (Ray RLlib pins gymnasium==1.2.2, so it lives apart)
ray-env: $(RAY_STAMP)

$(RAY_STAMP): pyproject.toml scripts/setup.sh
	VENV=$(RAY_VENV) EXTRAS=dev,ray bash scripts/setup.sh

## test-ray: the Ray tests (local Ray cluster, RLlib's PPO), in .venv-ray
test-ray: $(RAY_STAMP)
	$(RAY_VENV)/bin/python -m pytest -q -m "" tests/test_rllib.py tests/test_dataset_ray.py "tests/test_replay.py::test_parallel_precompute_is_bit_identical[ray]"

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
	rm -rf $(VENV) $(RAY_VENV) demo_out .pytest_cache
