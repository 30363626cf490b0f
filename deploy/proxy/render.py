#!/usr/bin/env python3
"""Render the gRPC proxy configurations (nginx or HAProxy) for a set of server replicas.

    python deploy/proxy/render.py nginx   --listen 0.0.0.0:8080 --backend HOST:PORT ... [-o FILE]
    python deploy/proxy/render.py haproxy --listen 0.0.0.0:8080 --backend HOST:PORT ... [-o FILE]

Any Python 3 runs it (standard library only). Templates live beside this file (`nginx.conf.tmpl`,
`haproxy.cfg.tmpl`) and use `{{NAME}}` placeholders, so that nginx's own `$variables` need no escaping.

nginx's pid file, logs and temp folders default to the layout of Debian's nginx package (pid
/run/nginx.pid, as its systemd unit's PIDFile expects; logs in /var/log/nginx; temp files in
/var/lib/nginx), for `-o /etc/nginx/nginx.conf`. `--runtime-dir DIR` puts all of them under DIR (a
private nginx, `nginx -c DIR/nginx.conf -p DIR`); `--pid-file` and `--log-dir` set those alone.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
TEMPLATES = {"nginx": HERE / "nginx.conf.tmpl", "haproxy": HERE / "haproxy.cfg.tmpl"}
DEFAULT_STREAM_TIMEOUT_S = 3600  # one hour without a byte before a proxy gives up on a session
_ADDR = re.compile(r"^(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


def _check_addr(addr: str) -> str:
    m = _ADDR.match(addr)
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ValueError(f"not a HOST:PORT address: {addr!r}")
    return addr


# Debian's nginx package (nginx -V: --pid-path, --http-log-path, --http-*-temp-path)
SYSTEM_RUNTIME_DIR = "/var/lib/nginx"
SYSTEM_PID_FILE = "/run/nginx.pid"
SYSTEM_LOG_DIR = "/var/log/nginx"


def render(kind: str, listen: str, backends: list[str], stream_timeout_s: int = DEFAULT_STREAM_TIMEOUT_S,
           runtime_dir: str = SYSTEM_RUNTIME_DIR, pid_file: str | None = None, log_dir: str | None = None) -> str:
    """The proxy configuration text for `kind` ('nginx' | 'haproxy'). nginx only: `runtime_dir`
    holds its temp folders, and its pid file and logs too unless `pid_file` / `log_dir` say where."""
    if kind not in TEMPLATES:
        raise ValueError(f"unknown proxy {kind!r}; choose {', '.join(TEMPLATES)}")
    if not backends:
        raise ValueError("give at least one --backend")
    if stream_timeout_s < 1:
        raise ValueError("--stream-timeout must be >= 1 second")
    _check_addr(listen)
    for b in backends:
        _check_addr(b)
    values = {
        "LISTEN": listen,
        "STREAM_TIMEOUT": f"{int(stream_timeout_s)}s",
        "RUNTIME_DIR": runtime_dir,
        "PID_FILE": pid_file or f"{runtime_dir}/nginx.pid",
        "LOG_DIR": log_dir or runtime_dir,
        "UPSTREAM_SERVERS": "\n".join(f"        server {b} max_fails=1 fail_timeout=5s;" for b in backends),
        "BACKEND_SERVERS": "\n".join(f"    server replica{i} {b}" for i, b in enumerate(backends, 1)),
    }
    text = TEMPLATES[kind].read_text()
    text = re.sub(r"\{\{([A-Z_]+)\}\}", lambda m: values[m.group(1)], text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=sorted(TEMPLATES))
    parser.add_argument("--listen", required=True, help="HOST:PORT the proxy accepts gRPC (h2c) on")
    parser.add_argument("--backend", action="append", required=True, help="replica HOST:PORT (repeat)")
    parser.add_argument("--stream-timeout", type=int, default=DEFAULT_STREAM_TIMEOUT_S,
                        help="seconds of silence on a session before the proxy closes it")
    parser.add_argument("--runtime-dir",
                        help=f"nginx: temp folders, and the pid file and logs unless set below (default: "
                             f"{SYSTEM_RUNTIME_DIR}, with the pid file and logs where Debian's nginx keeps them)")
    parser.add_argument("--pid-file", help=f"nginx: pid file (default: {SYSTEM_PID_FILE}, or RUNTIME_DIR/nginx.pid "
                                           "with --runtime-dir)")
    parser.add_argument("--log-dir", help=f"nginx: error.log and access.log (default: {SYSTEM_LOG_DIR}, or "
                                          "RUNTIME_DIR with --runtime-dir)")
    parser.add_argument("-o", "--output", help="write here instead of stdout")
    args = parser.parse_args(argv)
    private = args.runtime_dir is not None
    runtime_dir = args.runtime_dir or SYSTEM_RUNTIME_DIR
    pid_file = args.pid_file or (None if private else SYSTEM_PID_FILE)
    log_dir = args.log_dir or (None if private else SYSTEM_LOG_DIR)
    try:
        text = render(args.kind, args.listen, args.backend, args.stream_timeout, runtime_dir, pid_file, log_dir)
    except ValueError as e:
        print(f"render.py: error: {e}", file=sys.stderr)
        return 2
    if args.output:
        try:
            Path(args.output).write_text(text)
        except OSError as e:
            print(f"render.py: error: cannot write {args.output}: {e.strerror or e}", file=sys.stderr)
            return 2
    else:
        sys.stdout.write(text)
    return 0

if __name__ == "__main__":
    sys.exit(main())
