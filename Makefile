# Everyday verbs. Every target sets up .venv first (torch pinned to the CPU build, then the rest),
# with the exact versions of constraints.txt, the lock the test suite last passed with.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0
PYTEST_ARGS ?= -m "not slow and not sweep"
# train.py's flags for `make train`, e.g. make train ARGS="--algo mat --env halfcheetah6x1 --seed 1"
ARGS ?= --env ant8x1
# every pip call of the install targets (the extras' scripts included) obeys the lock
export PIP_CONSTRAINT := $(CURDIR)/constraints.txt

.PHONY: help install extras test test-all slow sweep-check lint type check bench train clean lock upgrade-check

help:  ## list these targets
	@awk 'BEGIN {FS = ":.*## "} /^[a-zA-Z_-]+:.*## / {printf "  %-14s %s\n", $$1, $$2}' $(MAKEFILE_LIST)

$(BIN)/.installed: setup.cfg pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e ".[test,sweep,video]"
	touch $@

install: $(BIN)/.installed  ## .venv with the test, sweep and video extras at constraints.txt's versions

extras: install  ## Google Research Football (Debian packages + cached C++ build) and SMAX (jaxmarl)
	. $(BIN)/activate && bash scripts/install_football.sh && bash scripts/install_smax.sh

lock:  ## rewrite constraints.txt from .venv (after `make extras` and a passing `make test`)
	$(BIN)/python scripts/write_lock.py > constraints.txt.new && mv constraints.txt.new constraints.txt

upgrade-check:  ## the quick suite on the newest versions setup.cfg allows (scratch venv, no lock); reports drift
	env -u PIP_CONSTRAINT bash scripts/upgrade_check.sh

test: install  ## the default suite (minutes on 2 cores)
	$(BIN)/python -m pytest -n 2 $(PYTEST_ARGS)

slow: install  ## slow learning checks only (the sweep tests run alone: sweep-check)
	$(BIN)/python -m pytest -m "slow and not sweep" -n 2 -rP

sweep-check: install  ## the Ray Tune sweep tests (grid speed-up, resume, search, Ctrl-C), alone on the machine
	$(BIN)/python -m pytest -p no:xdist -m sweep -rs tests/test_sweep.py tests/test_package.py

test-all: install  ## every test, slow and sweep ones included
	$(BIN)/python -m pytest -n 2

lint: install  ## ruff
	$(BIN)/ruff check sb3_rpmat envs tests benchmarks scripts train.py evaluate.py sweep.py

type: install  ## mypy
	$(BIN)/mypy

check: lint type test  ## lint, type and test

bench: install  ## speed benchmarks (~4 min): print tables, write benchmarks/results/*.json; BENCH_ARGS="--quick" or "--device cuda"
	$(BIN)/python benchmarks/env_throughput.py
	$(BIN)/python benchmarks/generation.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/training.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/minibatch.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/rollout.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/memory.py $(BENCH_ARGS)

train: install  ## train.py $(ARGS) (default: RPMAT on MA-MuJoCo Ant 8x1), e.g. ARGS="--env order_game -n 2e5"
	$(BIN)/python train.py $(ARGS)

clean:  ## remove .venv and the caches
	rm -rf $(VENV) *.egg-info .pytest_cache .mypy_cache .ruff_cache
