# The two README commands: `make demo` (set-up + main job) and `make test` (set-up + tests).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test clean
setup: $(STAMP)

# Re-install only when the project's own dependency list changes (idempotent and quick otherwise).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev,studies]"
	touch $(STAMP)

demo: setup
	MPLBACKEND=Agg $(BIN)/georef-fg run scenarios/urban_canyon_artificial.toml --out results/urban_canyon

test: setup
	MPLBACKEND=Agg $(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) results .pytest_cache
