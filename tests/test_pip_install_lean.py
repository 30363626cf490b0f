"""scripts/pip_install_lean.py: it installs what pip resolved, one pinned wheel per pip call and no cache, and
refuses to start on a disk without the room asked for."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from collections import namedtuple
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
Usage = namedtuple("Usage", "total used free")


@pytest.fixture
def lean(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    return importlib.import_module("pip_install_lean")


@pytest.fixture
def pip_calls(lean, monkeypatch):
    """Records each pip command line; a `--report` dry run writes a report resolving torch to two packages."""
    calls: list[list[str]] = []

    def fake_run(cmd, check):
        assert cmd[:3] == [sys.executable, "-m", "pip"] and check
        args = cmd[3:]
        calls.append(args)
        if "--report" in args:
            report = {"install": [{"metadata": {"name": "torch", "version": "2.8.0"}},
                                  {"metadata": {"name": "nvidia-cublas-cu12", "version": "12.8.4.1"}}]}
            Path(args[args.index("--report") + 1]).write_text(json.dumps(report))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(lean.subprocess, "run", fake_run)
    return calls


def test_each_resolved_package_is_installed_alone_pinned_and_uncached(lean, pip_calls):
    assert lean.main(["torch==2.8.0"]) == 0
    dry_run, *installs, check = pip_calls
    assert "--dry-run" in dry_run and "--ignore-installed" in dry_run and dry_run[-1] == "torch==2.8.0"
    assert installs == [["install", "-q", "--no-cache-dir", "--no-deps", "torch==2.8.0"],
                        ["install", "-q", "--no-cache-dir", "--no-deps", "nvidia-cublas-cu12==12.8.4.1"]]
    assert check == ["check"]  # the set as a whole is consistent, though each step skipped its dependencies


def test_too_little_free_disk_stops_before_pip_runs_and_names_the_shortfall(lean, pip_calls, monkeypatch, capsys):
    monkeypatch.setattr(lean.shutil, "disk_usage", lambda path: Usage(100e9, 97e9, 3e9))
    assert lean.main(["--need-gb", "7.5", "torch==2.8.0"]) == 3
    assert pip_calls == []
    err = capsys.readouterr().err
    assert "needs 7.5 GB of free disk" in err and "has 3.0 GB" in err
    # the check alone answers the same, and with room it succeeds without installing anything
    assert lean.main(["--check-only", "--need-gb", "7.5"]) == 3
    monkeypatch.setattr(lean.shutil, "disk_usage", lambda path: Usage(100e9, 90e9, 10e9))
    assert lean.main(["--check-only", "--need-gb", "7.5"]) == 0
    assert pip_calls == []


def test_a_failing_pip_step_is_reported_with_its_exit_code(lean, monkeypatch, capsys):
    def failing_run(cmd, check):
        raise subprocess.CalledProcessError(1, cmd)

    monkeypatch.setattr(lean.subprocess, "run", failing_run)
    assert lean.main(["torch==2.8.0"]) == 1
    assert "failed (exit 1)" in capsys.readouterr().err
