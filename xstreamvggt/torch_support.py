"""Which PyTorch releases this package runs on (the one owner of that floor), and how many cores torch
may use here (`usable_cores`).

`pyproject.toml` states the same floor (`torch>=...`, tests/test_torch_support.py keeps the two equal) and CI
runs the torch-sensitive tests on it (`make test-torch-floor`). Older releases are not tested, and the ones
tried fail: on torch 2.4.1 the eager step of a batch of 4+ INT4 sessions raises once key groups merge
(`torch.func.vmap` has no batching rule for `scatter_reduce` there), and dynamo breaks the steady-state step
into dozens of graphs.
The pip requirement keeps a normal install above the floor; this check covers the rest (`--no-deps`
installs, an image's own torch, an uninstalled checkout on PYTHONPATH).
"""

from __future__ import annotations

import os
import re

import torch

MIN_TORCH = (2, 8)  # the oldest release CI tests on; also the Docker image's base (deploy/docker)


def release(version: str) -> tuple[int, int]:
    """(major, minor) of a torch version string: '2.8.0+cu128' -> (2, 8), '2.10.0a0+git1234' -> (2, 10)."""
    m = re.match(r"(\d+)\.(\d+)", version)
    if m is None:
        raise ValueError(f"cannot read the torch version {version!r}")
    return int(m.group(1)), int(m.group(2))


def check_torch(version: str | None = None) -> None:
    """Raise ValueError naming the installed and the needed torch if `version` (default: the installed
    torch's) is older than MIN_TORCH."""
    version = torch.__version__ if version is None else version
    if release(version) < MIN_TORCH:
        need = ".".join(map(str, MIN_TORCH))
        raise ValueError(
            f"xstreamvggt needs torch >= {need}, but this is torch {version}: older releases are untested, and "
            f"2.4 fails on batches of 4+ INT4 sessions (torch.func.vmap has no scatter_reduce rule) and breaks "
            f"the compiled step into many graphs. Install torch >= {need} (a CUDA build from https://pytorch.org "
            f"on a GPU host, else pip install 'torch>={need}')")


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, as `taskset` or a container's cpuset
    narrows it; all the machine's cores where the platform has no affinity call)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
