# Everyday verbs. Every target sets up .venv first (torch pinned to the CPU build, then the rest),
# with the exact versions of constraints.txt, the lock the test suite last passed with.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0
PYTEST_ARGS ?= -m "not slow and not sweep"
# every pip call of the install targets (the extras' scripts included) obeys the lock
export PIP_CONSTRAINT := $(CURDIR)/constraints.txt

.PHONY: install extras test test-all slow sweep-check lint type check bench train clean lock upgrade-check

$(BIN)/.installed: setup.cfg pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e ".[test,sweep,video]"
	touch $@

install: $(BIN)/.installed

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
	$(BIN)/python -m pytest -p no:xdist -m sweep -rs tests/test_sweep.py

test-all: install
	$(BIN)/python -m pytest -n 2

lint: install
	$(BIN)/ruff check sb3_rpmat envs tests benchmarks scripts train.py evaluate.py sweep.py

type: install
	$(BIN)/mypy

check: lint type test

bench: install  ## speed benchmarks (~4 min): print tables, write benchmarks/results/*.json; BENCH_ARGS="--quick" or "--device cuda"
	$(BIN)/python benchmarks/env_throughput.py
	$(BIN)/python benchmarks/generation.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/training.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/minibatch.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/rollout.py $(BENCH_ARGS)
	$(BIN)/python benchmarks/memory.py $(BENCH_ARGS)

train: install  ## the main job: RPMAT on MA-MuJoCo Ant 8x1 with the default settings
	$(BIN)/python train.py --env ant8x1

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .mypy_cache .ruff_cache
