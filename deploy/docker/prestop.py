#!/usr/bin/env python3
"""Kubernetes preStop hook: drain the server before the pod goes away.

1. Wait `--delay` seconds, so that the headless Service's DNS and any proxy drop this pod
   and send new sessions elsewhere first.
2. Send SIGTERM to PID 1 of the container (the image's dumb-init, which forwards it to the
   server): the server reports NOT_SERVING, refuses new sessions with UNAVAILABLE, finishes
   in-flight frames, tells its clients, and exits within its drain grace (`--drain-grace` of
   `xstreamvggt serve`); dumb-init exits with it.
3. Wait for PID 1 to exit, at most `--timeout` seconds; if it still runs then, say so and exit 1.

The pod's terminationGracePeriodSeconds must exceed delay + drain grace + the server's shutdown
after the grace (about 11 s: gRPC stop, thread joins); the kubelet counts the hook's time against
it and sends its own SIGTERM afterwards, a no-op by then.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delay", type=float, default=5.0, help="seconds before SIGTERM")
    parser.add_argument("--timeout", type=float, default=50.0, help="seconds to wait for the exit")
    parser.add_argument("--pid", type=int, default=1, help="server process id")
    args = parser.parse_args(argv)
    time.sleep(max(0.0, args.delay))
    try:
        os.kill(args.pid, signal.SIGTERM)
    except ProcessLookupError:
        return 0
    deadline = time.monotonic() + args.timeout
    while _alive(args.pid) and time.monotonic() < deadline:
        time.sleep(0.5)
    if _alive(args.pid):
        # the kubelet records a failed hook (FailedPreStopHook event) and goes on to stop the pod
        print(f"prestop: process {args.pid} is still running {args.timeout:g} s after SIGTERM; not drained",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
