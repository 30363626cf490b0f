"""How to install an optional extra (video, opencv, plot, rerun, ros, foxglove), for the
distribution that is running this code.

The package ships in two distributions: the main `xstreamvggt` (which bundles it) and the
torch-free `xstreamvggt-client` (installed from `./client`, not from PyPI). A hint has to name the
one installed: `pip install 'xstreamvggt-client[rerun]'` fails everywhere, and `./client[...]`
next to the main distribution would install the package a second time (docs/client.md: one or the
other in an environment, not both). Every "needs X" message takes its command from `install_hint`.
"""

from __future__ import annotations

import importlib.metadata
import re
from functools import lru_cache

MAIN = "xstreamvggt"
CLIENT = "xstreamvggt-client"

# The client distribution's extras (client/pyproject.toml, which tests/test_client_extras.py checks
# this against): what to install directly where the main distribution has no such extra.
CLIENT_EXTRAS: dict[str, tuple[str, ...]] = {
    "video": ("imageio>=2.34", "imageio-ffmpeg>=0.5"),
    "opencv": ("opencv-python-headless>=4.8",),
    "plot": ("matplotlib>=3.8",),
    "rerun": ("rerun-sdk>=0.23",),
    "ros": ("rosbags>=0.10",),
    "foxglove": ("foxglove-sdk>=0.16",),
}


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()  # PEP 503 normalisation


@lru_cache(maxsize=1)
def running_distribution() -> str:
    """`MAIN` when the main distribution provides `xstreamvggt_client`, else `CLIENT` (an install of
    ./client, or a checkout on sys.path, which has no metadata: the client's hints fit it best)."""
    try:
        providers = importlib.metadata.packages_distributions().get("xstreamvggt_client", [])
    except Exception:  # a broken dist-info elsewhere in the environment: no reason to fail a hint
        providers = []
    return MAIN if MAIN in {_canonical(p) for p in providers} else CLIENT


@lru_cache(maxsize=1)
def main_extras() -> frozenset[str]:
    """The extras the installed main distribution declares (empty when it is not installed)."""
    try:
        return frozenset(importlib.metadata.metadata(MAIN).get_all("Provides-Extra") or ())
    except importlib.metadata.PackageNotFoundError:
        return frozenset()


def install_hint(extra: str, distribution: str | None = None) -> str:
    """The pip command that adds the optional `extra` to `distribution` (default: the running one).

    Main distribution: `pip install 'xstreamvggt[EXTRA]'`, or the client extra's requirements where
    it has no such extra; client distribution: `pip install './client[EXTRA]'` (docs/client.md)."""
    if extra not in CLIENT_EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; one of {', '.join(CLIENT_EXTRAS)}")
    if (distribution or running_distribution()) == MAIN:
        if extra in main_extras():
            return f"pip install '{MAIN}[{extra}]'"
        return "pip install " + " ".join(f"'{r}'" for r in CLIENT_EXTRAS[extra])
    return f"pip install './client[{extra}]'"
