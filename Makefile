# Fresh-clone entry points: `make demo` and `make test` create .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
PACKAGES := mitk_ops schemas store tasks flows deployments browser

# An editable install leaves the project's modules uncompiled: where the environment sets
# PYTHONDONTWRITEBYTECODE, every command would compile them again at its start (~0.05-0.1 s).
# compileall writes the bytecode a regular install would (and skips what is up to date).
$(BIN)/mitk: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/python -m compileall -q $(PACKAGES)
	touch $@

.PHONY: install demo test test-fast lint bench
install: $(BIN)/mitk

demo: install
	$(BIN)/mitk demo --store mitk-demo-store

# pytest-xdist: one worker per core (at most 4: each full-size worker peaks near 1.7 GB); a
# module's tests stay on one worker, so its module-scoped fixtures are computed once
PYTEST_PARALLEL := -n auto --maxprocesses 4 --dist loadscope

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q $(PYTEST_PARALLEL)

test-fast: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q $(PYTEST_PARALLEL) -m "not slow"

bench: install
	$(BIN)/python bench/bench_cli.py
	$(BIN)/python bench/bench_stack.py
	$(BIN)/python bench/bench_zoo.py --split validation --n 30
	$(BIN)/python bench/bench_pds.py
	$(BIN)/python bench/bench_shadow.py
	$(BIN)/python bench/bench_shadow_accuracy.py
	$(BIN)/python bench/bench_shadow_accuracy.py --size 1024
	$(BIN)/python bench/bench_shadow_bound.py
	$(BIN)/python bench/bench_stereo.py
	$(BIN)/python bench/bench_browser.py
	$(BIN)/python bench/bench_plan.py
