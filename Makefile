# advrl: `make setup run` sets up and runs the main job; `make test` sets up and runs the tests.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
PYTHON  := $(BIN)/python
TORCH   ?= torch==2.13.0
export SDL_VIDEODRIVER ?= dummy
export PYTHONHASHSEED ?= 0
# the test processes (pytest-xdist; auto: one per CPU core), each test file in one of them
TEST_WORKERS ?= auto
# `make tensorboard TB_HOST=0.0.0.0` serves every interface
TB_HOST ?= localhost

.PHONY: setup test test-full bench check-results lint tensorboard run clean

# torch first (the CPU wheel on this disk), then the project: installing the project first
# would pull a multi-GB CUDA build of torch.
$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --upgrade pip
	$(PYTHON) -m pip install --quiet "$(TORCH)"
	$(PYTHON) -m pip install --quiet -e ".[dev]"
	touch $@

setup: $(BIN)/.installed

test: setup
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile

# the slow tests too, the Ray launcher's included (the ray extra: ~250 MB, installed once)
$(BIN)/.ray-installed: $(BIN)/.installed
	$(PYTHON) -m pip install --quiet -e ".[dev,ray]"
	touch $@

test-full: setup $(BIN)/.ray-installed
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile -m "slow or not slow"

bench: setup
	$(PYTHON) benchmarks/bench_renderer.py
	$(PYTHON) benchmarks/bench_geometry.py
	$(PYTHON) benchmarks/bench_attack.py

# the headline commands at small budgets against docs/results.md's figures, within its tolerances
check-results: setup
	$(PYTHON) experiments/check_results.py

lint: setup
	$(BIN)/ruff check advrl tests benchmarks examples

tensorboard: setup
	$(BIN)/tensorboard --logdir outputs --host $(TB_HOST)

run: setup
	$(PYTHON) -m advrl.run +experiment=straight

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
