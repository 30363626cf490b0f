"""Shared test fixtures: paths to the read-only reference data beside the checkout."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REFERENCE = SHARED / "reference"
TINY = REFERENCE / "tiny"
EXAMPLE_BUILDING = SHARED / "data" / "example_building"


def _worker_threads() -> int | None:
    """torch threads for one pytest-xdist worker: the cores this machine gives the run, shared out
    (None outside xdist). Under `make test`'s 2 workers on 2 cores, each worker on torch's default of
    2 threads would make OpenMP threads spin against each other: the fast lane took 190 s that way,
    87 s in one process and 63 s on 2 workers of 1 thread."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers < 1:
        return None
    from xstreamvggt.torch_support import usable_cores

    return max(1, usable_cores() // workers)


def pytest_configure(config: pytest.Config) -> None:
    threads = _worker_threads()
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
        # the CLIs and servers the tests start inherit it, so they compute as this worker does
        os.environ["OMP_NUM_THREADS"] = str(threads)


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Skip, with the reason, a test whose marker names what this machine lacks:
    `@pytest.mark.deploy("nginx", ...)` needs those executables on PATH, `@pytest.mark.gpu` a CUDA
    device. (`make test-fast` deselects both markers and `slow`; `make test` runs everything.)"""
    for mark in item.iter_markers(name="deploy"):
        missing = [tool for tool in mark.args if shutil.which(tool) is None]
        if missing:
            pytest.skip(f"needs {', '.join(missing)} on PATH (not installed here)")
    if item.get_closest_marker("gpu") is not None:
        import torch

        if not torch.cuda.is_available():
            pytest.skip("needs a CUDA device")


@pytest.fixture(scope="session")
def tiny_dir() -> Path:
    if not TINY.is_dir():
        pytest.fail(f"reference data missing: {TINY} (CI places ../shared beside the checkout)")
    return TINY


@pytest.fixture(scope="module")
def model(tiny_dir):
    """The tiny reference model (official tiny weights), in eval mode, loaded once per test module.
    A module that needs another model defines its own `model` fixture, which takes precedence."""
    from xstreamvggt.weights import load_model

    return load_model(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors").eval()


def make_test_certificates(folder: Path) -> Path:
    """A CA plus a server (localhost, 127.0.0.1) and a client certificate in `folder`, made with the
    openssl CLI: ca.pem, server.pem/.key, client.pem/.key. Skips the test without openssl."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl not installed")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True, cwd=folder)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=xsv-test-ca")
    (folder / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name, cn in (("server", "localhost"), ("client", "xsv-client")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")
    return folder
