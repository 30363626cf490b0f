"""The torch floor (xstreamvggt/torch_support.py): one number, stated the same in every place that needs it."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
import torch

from xstreamvggt.torch_support import MIN_TORCH, check_torch, release, usable_cores
from xstreamvggt.weights import ModelSource

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("version,want", [("2.8.0+cu128", (2, 8)), ("2.13.0+cpu", (2, 13)),
                                          ("2.10.0a0+git1f2e3d4", (2, 10)), ("3.0", (3, 0))])
def test_release_reads_major_and_minor(version, want):
    assert release(version) == want


def test_an_unreadable_version_is_an_error():
    with pytest.raises(ValueError, match="cannot read the torch version 'nightly'"):
        release("nightly")


@pytest.mark.parametrize("version", ["2.4.1+cu121", "2.7.1", "1.13.1"])
def test_an_older_torch_is_refused_naming_both_versions(version):
    with pytest.raises(ValueError, match=rf"needs torch >= 2\.8, but this is torch {re.escape(version)}: "):
        check_torch(version)


@pytest.mark.parametrize("version", ["2.8.0", "2.8.0+cu128", "2.11.0+cu130", "2.10.0a0+git1f2e3d4", "3.1.0"])
def test_the_floor_and_newer_are_accepted(version):
    check_torch(version)


def test_the_model_source_check_refuses_an_old_torch_before_loading(monkeypatch):
    source = ModelSource(random_preset="tiny")
    source.validate()  # this torch (CI's) is above the floor
    monkeypatch.setattr(torch, "__version__", "2.6.0+cu124")
    with pytest.raises(ValueError, match="this is torch 2.6.0"):
        source.validate()
    with pytest.raises(ValueError, match="this is torch 2.6.0"):
        source.load("cpu")


def test_pyproject_states_the_same_floor():
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    (torch_dep,) = [d for d in deps if re.match(r"torch\b", d)]
    m = re.fullmatch(r"torch>=(\d+)\.(\d+)", torch_dep.replace(" ", ""))
    assert m is not None, torch_dep
    assert (int(m.group(1)), int(m.group(2))) == MIN_TORCH


def test_ci_tests_on_the_floor_and_the_docker_image_is_above_it():
    floor = re.search(r"^TORCH_FLOOR \?= (\S+)$", (REPO / "Makefile").read_text(), re.M)
    assert floor is not None and release(floor.group(1)) == MIN_TORCH
    assert "make test-torch-floor" in (REPO / ".ci" / "run").read_text()
    base = re.search(r"^FROM pytorch/pytorch:(\S+)-cuda", (REPO / "deploy/docker/Dockerfile").read_text(), re.M)
    assert base is not None and release(base.group(1)) >= MIN_TORCH


def test_usable_cores_follow_the_affinity_mask_else_the_machine(monkeypatch):
    monkeypatch.setattr("os.sched_getaffinity", lambda _pid: {3, 7})
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert usable_cores() == 2
    monkeypatch.delattr("os.sched_getaffinity")  # macOS, Windows
    assert usable_cores() == 16
    monkeypatch.setattr("os.cpu_count", lambda: None)
    assert usable_cores() == 1


def test_xdist_workers_share_the_cores_out(monkeypatch):
    import conftest

    monkeypatch.setattr("os.sched_getaffinity", lambda _pid: set(range(8)))
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    assert conftest._worker_threads() is None
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "2")
    assert conftest._worker_threads() == 4
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "16")
    assert conftest._worker_threads() == 1
