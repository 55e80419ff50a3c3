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
	@# mypy beside the tests (49 s cold): the two test workers leave about a third of the two
	@# cores idle (they wait on sockets and daemons); the tests' slow files start first
	@# (tests/conftest.py), and a failure of either fails the target.
	@types_log=$$(mktemp); \
	$(PY) -m mypy > "$$types_log" 2>&1 & types_pid=$$!; \
	echo "$(PY) -m mypy (beside the tests)"; \
	echo "$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder"; \
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder; tests=$$?; \
	wait $$types_pid; types=$$?; cat "$$types_log"; rm -f "$$types_log"; \
	[ $$tests -eq 0 ] && [ $$types -eq 0 ]

bench: $(STAMP)
	$(PY) bench/sampler.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache .mypy_cache .ruff_cache
