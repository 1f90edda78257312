# Two commands for users: `make demo` (the main job) and `make test`. Both bootstrap .venv.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The controller's compiled kernels (numba's cache), rebuilt when a controller module changes.
KERNELS := $(VENV)/.kernels

.PHONY: setup demo test lint bench results robustness clean

# The controller table of docs/results.md: every surface, constant and sine force, each with the
# adaptive controller (no disturbances) and the two baselines side by side; two episodes at a time.
SURFACES := flat slope step half_circle wave
CONTROLLERS := adaptive fixed_stiff fixed_compliant
RESULTS := runs/results

setup: $(STAMP) $(KERNELS)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (comply needs Python 3.11)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

$(KERNELS): $(STAMP) $(wildcard services/controller/*.py) common/messages.py
	$(BIN)/python -m services.controller.service
	touch $(KERNELS)

demo: setup
	$(BIN)/comply demo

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

results: setup
	mkdir -p $(RESULTS)
	for s in $(SURFACES); do for v in "" _sine; do for c in $(CONTROLLERS); do \
	  echo "$$s$$v $$c"; done; done; done | xargs -P 2 -n 2 sh -c \
	  '$(BIN)/comply eval deploy/scenarios/$$0.toml --controller $$1 --detector none --json $(RESULTS)/$$0-$$1.json >/dev/null || exit 255'
	$(BIN)/comply report $(RESULTS)/*.json

clean:
	rm -rf $(VENV) runs .pytest_cache
