"""Install requirements into the running Python's environment with the least free disk a big install needs.

`pip install torch==2.8.0` downloads every wheel of the CUDA build before it installs the first one: about
3 GB of wheels beside about 6.5 GB installed (measured on a 2-core dev machine like CI's: +10.8 GB at its peak). This
script asks pip to resolve the whole set first (`--dry-run --report`, which reads the index's metadata and
downloads no wheel), then installs the resolved packages one at a time with no cache, so that at most one wheel
lies on disk beside what is already installed.

    .venv-torch-floor/bin/python scripts/pip_install_lean.py torch==2.8.0

It exits non-zero with pip's own message if any step fails, and refuses to start (exit 3) when the disk has less
free space than --need-gb, checked on the environment's own filesystem (or --where's) and on the temporary directory
pip unpacks into. --check-only makes that check alone, for a caller deciding whether to make the environment at all.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path


def _pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", *args], check=True)


def resolve(requirements: list[str]) -> list[str]:
    """The exact `name==version` pins pip would install for `requirements`, in pip's install order."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        _pip("install", "-q", "--no-cache-dir", "--dry-run", "--ignore-installed", "--report", str(report),
             *requirements)
        chosen = json.loads(report.read_text())["install"]
    return [f"{item['metadata']['name']}=={item['metadata']['version']}" for item in chosen]


def free_gb(path: str) -> float:
    """Free space of the filesystem holding `path`, in GB (10^9 bytes)."""
    return shutil.disk_usage(path).free / 1e9


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("requirements", nargs="*", help="pip requirement specifiers, e.g. torch==2.8.0")
    parser.add_argument("--need-gb", type=float, default=0.0,
                        help="refuse to start with less free disk than this (GB)")
    parser.add_argument("--where", default=sysconfig.get_paths()["purelib"],
                        help="a directory on the filesystem the install goes to (default: this environment's)")
    parser.add_argument("--check-only", action="store_true", help="check the free disk only; install nothing")
    args = parser.parse_args(argv)

    places = {"the install's filesystem": args.where, "the temporary directory": tempfile.gettempdir()}
    for what, path in places.items():
        have = free_gb(path)
        if have < args.need_gb:
            print(f"pip_install_lean: {' '.join(args.requirements) or 'the install'} needs {args.need_gb:.1f} GB "
                  f"of free disk; {what} ({path}) has {have:.1f} GB", file=sys.stderr)
            return 3
    if args.check_only:
        return 0
    if not args.requirements:
        parser.error("name at least one requirement")
    try:
        pins = resolve(args.requirements)
        for pin in pins:
            # pip checks the set as a whole below; --no-deps keeps each step to one wheel
            _pip("install", "-q", "--no-cache-dir", "--no-deps", pin)
        _pip("check")
    except subprocess.CalledProcessError as exc:
        print(f"pip_install_lean: `{' '.join(exc.cmd[1:])}` failed (exit {exc.returncode})", file=sys.stderr)
        return exc.returncode
    print(f"pip_install_lean: installed {len(pins)} packages one at a time", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
