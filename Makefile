# Quick start: `make demo` (set up, start the server, stream a sample) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TORCH_VERSION ?= 2.13.0
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-fast bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# CPU build pinned here; on a GPU host install your own torch build first.
	$(PY) -m pip install -q torch==$(TORCH_VERSION)
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py

test: $(STAMP)
	$(PY) -m pytest -q

# The fast lane (<= 60 s on 2 cores): no end-to-end, deployment-tool or GPU tests.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not deploy and not gpu"

clean:
	rm -rf $(VENV) demo_out
