# Two commands from a fresh clone: `make run` and `make test`. Each creates .venv on first use,
# installs what it needs, then does its job; later runs skip the install while pyproject.toml
# is unchanged.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
DEV    := $(VENV)/.installed-dev

.PHONY: run test lint typecheck unit bench bench-geometry bench-pose clean

$(DEV): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $@

## run: serve the bundled demo scene over REST on 127.0.0.1:8000 (gRPC comes later)
run: $(DEV)
	$(BIN)/reloc serve --scenes scene_maps --host 127.0.0.1 --port 8000

## test: lint, type-check and the whole test suite
test: lint typecheck unit

lint: $(DEV)
	$(BIN)/ruff check .

typecheck: $(DEV)
	$(BIN)/mypy

unit: $(DEV)
	$(BIN)/pytest

## bench-geometry: IoU and projection throughput -> bench/results/geometry.{md,json}
bench-geometry: $(DEV)
	$(BIN)/python -m bench.geometry

## bench-pose: pose accuracy vs noise/outliers and time per frame -> bench/results/pose.{md,json}
bench-pose: $(DEV)
	$(BIN)/python -m bench.pose

bench: bench-geometry bench-pose

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis
