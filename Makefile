PY := .venv/bin/python
OUT ?= demo-out

.PHONY: setup demo test test-fast lint bench

setup:
	bash scripts/setup.sh

# toy tree -> build-dataset (toy preset, 2 workers) -> status; the build exits 3 because the
# toy tree carries malformed entries on purpose, which `tetrapipe demo` reports and accepts
demo: setup
	$(PY) -m tetrapipe demo $(OUT)

test: setup
	$(PY) -m pytest -q

# for development: everything but the tests marked slow (CI runs the whole suite)
test-fast: setup
	$(PY) -m pytest -q -m "not slow"

# the layer contracts (pyproject [tool.importlinter]) and ruff
lint: setup
	.venv/bin/lint-imports
	.venv/bin/ruff check .

bench: setup
	$(PY) bench/marching.py
	$(PY) bench/fit.py
