# Two entry points, each complete on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CORE_STAMP := $(VENV)/.installed-core

.PHONY: setup demo demo-warp test lint format bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# torch first, pinned, so that the package's "torch>=2.1" is already satisfied and no other
# (multi-GB CUDA) build is pulled; then the package, editable. The demo needs only that; the tests
# and the docs add the dev and docs extras.
$(CORE_STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e .
	touch $(CORE_STAMP)

$(STAMP): $(CORE_STAMP)
	$(PY) -m pip install --quiet -e ".[dev,docs]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(CORE_STAMP)
	$(PY) examples/mdass_scared.py

demo-warp: $(CORE_STAMP)
	$(PY) examples/warp_demo.py

test: setup
	$(VENV)/bin/ruff check selfsup_depth tests bench examples
	$(VENV)/bin/ruff format --check selfsup_depth
	$(VENV)/bin/mypy selfsup_depth
	$(PY) -m pytest -q
	$(VENV)/bin/mkdocs build --strict --quiet --site-dir $(VENV)/site

lint: setup
	$(VENV)/bin/ruff check selfsup_depth tests bench examples
	$(VENV)/bin/ruff format --check selfsup_depth
	$(VENV)/bin/mypy selfsup_depth

format: setup
	$(VENV)/bin/ruff format selfsup_depth

bench: setup
	$(PY) bench/warp.py

clean:
	rm -rf $(VENV) site
