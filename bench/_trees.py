"""Running a probe script against another revision's `xstreamvggt`, for side-by-side before/after benches."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def export(rev: str, into: str) -> Path:
    """The `xstreamvggt` package of `rev`, exported into the folder `into`."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "xstreamvggt"], capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)
    return Path(into)


def run_in_tree(tree: Path, script: str, *args: str) -> dict:
    """Run `python -c script args...` with `tree`'s `xstreamvggt` first on the path; returns the JSON object
    the script prints on its last line."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, env=env, cwd=tree,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])
