# The two commands of the README: `make demo` (the main job) and `make test`.
# Both create and fill a virtual environment in the checkout on first use.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_DIR ?= demo-data

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[station,dev]'
	$(PY) -m pip install --quiet torch==2.13.0  # exactly: a looser pin pulls a multi-GB CUDA build
	command -v chromium >/dev/null || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium)  # the console's browser tests
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/python scripts/demo.py --dir $(DEMO_DIR)

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder  # slow files first: tests/conftest.py

bench: $(STAMP)
	$(PY) bench/sampler.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache .mypy_cache .ruff_cache
