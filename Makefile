# Two entry points a newcomer needs: `make demo` (sets up, then runs the one-command demo) and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup test demo bench lint

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,train,sweep]'
	touch $@

test: setup
	$(BIN)/python -m pytest -q

demo: setup
	$(BIN)/pipeline demo --force

bench: setup
	$(BIN)/python benchmarks/system_speed.py

lint: setup
	$(BIN)/ruff check pipeline stages schemas tests benchmarks
