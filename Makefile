# One virtual environment for everything. `make run` is the main job (the quick study),
# `make test` the suite.
VENV   ?= .venv
PYTHON ?= python3
PY     := $(VENV)/bin/python
# A CPU build of torch 2.13.0 is installed first, so that the project's `torch>=2.2`
# is already satisfied and pip never fetches a multi-GB CUDA build. Elsewhere, set
# TORCH_SPEC to the torch you want (e.g. `make setup TORCH_SPEC=torch`).
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup run test lint bench docs clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

run: setup
	$(VENV)/bin/fump study --preset quick

test: setup
	$(PY) -m pytest -n 2  # two processes (pytest-xdist): about half the time of one

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(VENV)/bin/fump bench sim

docs: setup  # docs/cli.md from the parser (tests/test_docs.py checks it)
	$(PY) -m experiments.cli_reference

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
