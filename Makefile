# `make train` and `make test` set themselves up: a local virtual environment in .venv with
# torch pinned (an unpinned torch pulls the newest multi-GB CUDA build; TORCH picks another) and d2sr.
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.d2sr-installed
ARGS ?=

.PHONY: train test test-fast bench soak gpu-check lint format proto clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH)  # unquoted: TORCH may carry pip options (--index-url)
	$(PY) -m pip install --quiet -e ".[dev,panda]"  # panda: the Panda tasks are tested too
	touch $(STAMP)

train: $(STAMP)  ## train D2SR on FetchPush-v4 on this machine (embedded Zenoh peers, no router)
	$(VENV)/bin/d2sr train --profile cpu $(ARGS)

test: $(STAMP)  ## lint, format check and the whole test suite
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -m "not bench and not soak" --durations=25 $(ARGS)  # the slowest tests named: where CI's time goes

test-fast: $(STAMP)  ## lint, format check and the tests not marked slow (training runs, faults, load, deploy): ~260 s of CPU
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -m "not slow and not bench and not soak" $(ARGS)

bench: $(STAMP)  ## benchmarks: each prints what it measured (about 35 min on 2 cores, README's Benchmarks; SB3 for the end-to-end one)
	$(PY) -m pip install --quiet $(TORCH) -e ".[dev,sb3]"
	$(PY) -m pytest -m bench -s tests/bench $(ARGS)

soak: $(STAMP)  ## the chaos soak: two FetchReach runs side by side (~20 min), one killed with SIGKILL every 60-120 s; prints what survived
	$(PY) -m pytest -m soak -s tests/test_soak.py $(ARGS)

gpu-check: $(STAMP)  ## on a GPU machine, under 10 min: placement, CUDA vs CPU, host syncs, checkpoints across devices, benchmarks, a short CUDA run; without CUDA one line, exit 0
	$(PY) tools/gpu_check.py $(ARGS)

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

proto: $(STAMP)  ## regenerate src/d2sr/v1 from proto/
	$(PY) tools/gen_proto.py

clean:
	rm -rf $(VENV) .pytest_cache
