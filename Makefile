# Quick start: `make demo` (set up, start the server, stream a sample) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TORCH_VERSION ?= 2.13.0
STAMP := $(VENV)/.installed
# `make demo` needs only the package and its core dependencies (no test, lint, video or viewer tools)
DEMO_STAMP := $(VENV)/.installed-demo
TORCH_STAMP := $(VENV)/.installed-torch-$(TORCH_VERSION)

.PHONY: setup demo test test-fast bench clean lint

$(TORCH_STAMP):
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# CPU build pinned here; on a GPU host install your own torch build first.
	$(PY) -m pip install -q torch==$(TORCH_VERSION)
	touch $@

$(STAMP): pyproject.toml $(TORCH_STAMP)
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

$(DEMO_STAMP): pyproject.toml $(TORCH_STAMP)
	$(PY) -m pip install -q -e .
	touch $@

setup: $(STAMP)

# ruff and mypy, configured in pyproject.toml ([tool.ruff], [tool.mypy]: rules and targets); both
# report, and lint fails if either finds something. mypy cannot see the install's package-dir
# mapping, so it reads server/ and client/ by their import names through the links made here.
lint: $(STAMP)
	mkdir -p build/mypy_path
	ln -sfn ../../server build/mypy_path/xstreamvggt_server
	ln -sfn ../../client build/mypy_path/xstreamvggt_client
	$(PY) -m ruff check .; ruff_rc=$$?; $(PY) -m mypy; mypy_rc=$$?; [ $$ruff_rc -eq 0 ] && [ $$mypy_rc -eq 0 ]

demo: $(DEMO_STAMP)
	$(PY) scripts/demo.py

test: $(STAMP)
	$(PY) -m pytest -q

# The fast lane (<= 60 s on 2 cores): no end-to-end, deployment-tool or GPU tests.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not deploy and not gpu"

clean:
	rm -rf $(VENV) demo_out
