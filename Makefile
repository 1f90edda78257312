# Two commands for users: `make demo` (the main job) and `make test`. Both bootstrap .venv.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench results clean

# The controller table of docs/results.md: every surface, constant and sine force, adaptive
# controller without disturbances, and the three controllers side by side on flat and slope.
SURFACES := flat slope step half_circle wave
RESULTS := runs/results

setup: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (comply needs Python 3.11)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(BIN)/comply demo

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: setup
	$(BIN)/python -m bench.run_all

results: setup
	mkdir -p $(RESULTS)
	for s in $(SURFACES); do for v in "" _sine; do \
	  $(BIN)/comply eval deploy/scenarios/$$s$$v.toml --json $(RESULTS)/$$s$$v-adaptive.json >/dev/null || exit 1; \
	done; done
	for s in flat slope_sine; do for c in fixed_stiff fixed_compliant; do \
	  $(BIN)/comply eval deploy/scenarios/$$s.toml --controller $$c --json $(RESULTS)/$$s-$$c.json >/dev/null || exit 1; \
	done; done
	$(BIN)/comply report $(RESULTS)/*.json

clean:
	rm -rf $(VENV) runs .pytest_cache
