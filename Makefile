# Two commands for users: `make demo` (the main job) and `make test`. Both bootstrap .venv.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The controller's compiled kernels (numba's cache), rebuilt when a controller module changes.
KERNELS := $(VENV)/.kernels

.PHONY: setup demo test lint bench results robustness clean

RESULTS := runs/results

setup: $(STAMP) $(KERNELS)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (comply needs Python 3.11)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,browser]'
	touch $(STAMP)

$(KERNELS): $(STAMP) $(wildcard services/controller/*.py) common/messages.py
	$(BIN)/python -m services.controller.service
	touch $(KERNELS)

demo: setup
	$(BIN)/comply demo --config comply.toml

test: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/ruff format --check .

bench: setup
	$(BIN)/python -m bench.run_all

# Sampled normal and disturbed episodes in one table (docs/eval.md, "Robustness").
N ?= 10
SEED ?= 0
robustness: setup
	$(BIN)/comply robustness --n $(N) --seed $(SEED) --out runs/robustness

# docs/results.md: every table from the lockstep episodes behind it (comply/results.py; about
# 40 min on 2 cores, two episodes at a time).
results: setup
	$(BIN)/comply results --jobs 2 --out $(RESULTS)

clean:
	rm -rf $(VENV) runs .pytest_cache
