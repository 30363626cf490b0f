# Quick start: `make demo` (set up, start the server, stream a sample) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TORCH_VERSION ?= 2.13.0
STAMP := $(VENV)/.installed
# `make demo` needs only the package and its core dependencies (no test, lint, video or viewer tools)
DEMO_STAMP := $(VENV)/.installed-demo
TORCH_STAMP := $(VENV)/.installed-torch-$(TORCH_VERSION)
# The oldest torch the package admits (xstreamvggt/torch_support.py), in a venv of its own, for the tests whose
# outcome depends on the torch release: bit-identity to the reference, the vmapped cache pass, dynamo's graph
# of the step, checkpoints and snapshots (torch.load), and of the slow compile tests two that torch 2.4 fails
# (all of these files pass on 2.8; the slow rest would add about 17 minutes).
TORCH_FLOOR ?= 2.8.0
FLOOR_VENV := .venv-torch-floor
FLOOR_STAMP := $(FLOOR_VENV)/.installed-torch-$(TORCH_FLOOR)
FLOOR_TESTS := tests/test_model_aggregator.py tests/test_cache_reference.py tests/test_cache_batching.py \
	tests/test_cache_graph.py tests/test_compile.py tests/test_session.py tests/test_snapshot.py tests/test_weights.py
FLOOR_COMPILE_TESTS := tests/test_compile.py::test_a_batch_runs_its_cache_code_once_in_the_graph \
	tests/test_compile.py::test_graph_slots_replay_the_same_tensors_whichever_sessions_form_the_batch

# Test processes (pytest-xdist). Most of the suite's time is single-threaded Python (dynamo tracing the
# compile tests, servers and clients on loopback), so 2 processes take the suite on 2 cores from 31 to
# 16-18 minutes. The cores are shared out: each process runs torch on cores / TEST_WORKERS threads
# (tests/conftest.py). 0: one process, no xdist (for a debugger or -x).
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist worksteal)

.PHONY: setup demo test test-fast test-torch-floor floor-room bench clean lint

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
	$(PY) -m pytest -q $(XDIST)

# The fast lane (about a minute on 2 cores): no end-to-end, deployment-tool or GPU tests.
test-fast: $(STAMP)
	$(PY) -m pytest -q $(XDIST) -m "not slow and not deploy and not gpu"

# PyPI has no CPU build of torch $(TORCH_FLOOR): pip takes its CUDA build (6.5 GB in the venv with its CUDA
# libraries), which runs on a machine without a GPU too. A plain `pip install` of it peaked at 10.8 GB of disk;
# installed one wheel at a time (scripts/pip_install_lean.py) it peaks at 6.9 GB, and the whole
# floor venv step (with the test extra) at 7.2 GB.
FLOOR_DISK_GB ?= 8
$(FLOOR_STAMP): pyproject.toml
	test -x $(FLOOR_VENV)/bin/python || $(PYTHON) -m venv $(FLOOR_VENV)
	$(FLOOR_VENV)/bin/python -m pip install -q --upgrade pip
	$(FLOOR_VENV)/bin/python scripts/pip_install_lean.py --need-gb $(FLOOR_DISK_GB) torch==$(TORCH_FLOOR)
	# the runner only: the dev extra's viewers, UI and deploy tools would add 1.7 GB that these tests never import
	$(FLOOR_VENV)/bin/python -m pip install -q -e '.[test]'
	# nothing the project asks for may have upgraded it
	$(FLOOR_VENV)/bin/python -c "import torch, sys; sys.exit(None if torch.__version__.split('+')[0] == '$(TORCH_FLOOR)' \
	    else 'the floor venv holds torch ' + torch.__version__ + ', not $(TORCH_FLOOR)')"
	touch $@

# Succeeds when the floor venv is installed or the disk has room for it (CI skips the floor leg otherwise).
floor-room:
	@test -f $(FLOOR_STAMP) || $(PYTHON) scripts/pip_install_lean.py --check-only --need-gb $(FLOOR_DISK_GB) --where .

test-torch-floor: $(FLOOR_STAMP)
	$(FLOOR_VENV)/bin/python -m pytest -q -p no:cacheprovider $(XDIST) -m "not slow" $(FLOOR_TESTS)
	$(FLOOR_VENV)/bin/python -m pytest -q -p no:cacheprovider $(XDIST) $(FLOOR_COMPILE_TESTS)

clean:
	rm -rf $(VENV) $(FLOOR_VENV) demo_out
