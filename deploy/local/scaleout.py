#!/usr/bin/env python3
"""Local scale-out on loopback: N server replicas behind a real gRPC proxy (nginx or HAProxy).

    python deploy/local/scaleout.py --replicas 2 --proxy nginx --port 8080 -- --random-model tiny --max-sessions 2

Everything after `--` goes to each `xstreamvggt serve` (model, capacity, limits). Clients connect
to 127.0.0.1:PORT; the proxy spreads new sessions over the replicas round robin and a client
that is refused with RESOURCE_EXHAUSTED retries and lands on the next replica. Ctrl-C stops all.
The tests (tests/test_deploy_proxy.py) drive the same functions.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from xstreamvggt_server.launcher import ServerProcess, free_port

HERE = Path(__file__).resolve().parent
LOOPBACK = "127.0.0.1"


def _render_module():
    path = HERE.parent / "proxy" / "render.py"
    spec = importlib.util.spec_from_file_location("xsv_proxy_render", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def wait_until(predicate, timeout_s: float, what: str, proc: subprocess.Popen | None = None,
               log: Path | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            tail = log.read_text()[-3000:] if log and log.exists() else ""
            raise RuntimeError(f"{what}: process exited with {proc.returncode}\n{tail}")
        time.sleep(0.1)
    tail = log.read_text()[-3000:] if log and log.exists() else ""
    raise TimeoutError(f"{what}: not ready after {timeout_s:.0f} s\n{tail}")


@dataclass
class Process:
    """A child process with its log file; `stop()` is idempotent."""

    name: str
    proc: subprocess.Popen
    log: Path

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


@dataclass
class Replica:
    """One `xstreamvggt serve` replica (run by xstreamvggt_server.launcher) and its log file."""

    name: str
    server: ServerProcess
    log: Path

    @property
    def proc(self) -> subprocess.Popen:
        return self.server.proc

    @property
    def addr(self) -> str:
        return self.server.address

    @property
    def metrics_port(self) -> int:
        port = self.server.metrics_port
        if port is None:  # start_replica always asks for a metrics port
            raise RuntimeError(f"{self.name} serves no metrics")
        return port

    @property
    def metrics_url(self) -> str:
        url = self.server.metrics_url
        if url is None:
            raise RuntimeError(f"{self.name} serves no metrics")
        return url

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        return self.server.stop(sig, timeout_s)


def start_replica(name: str, workdir: Path, server_args: list[str], ready_timeout_s: float = 90.0) -> Replica:
    """Start `xstreamvggt serve` on free loopback ports (configured by its flags only, not by
    inherited XSV_* variables) and return once it serves; its output goes to `workdir/<name>.log`."""
    log = workdir / f"{name}.log"
    server = ServerProcess.start(["--metrics-host", LOOPBACK, "--metrics-port", "0", *server_args], host=LOOPBACK,
                                 port=0, timeout_s=ready_timeout_s, log_path=log, isolate_env=True)
    return Replica(name, server, log)


def proxy_available(kind: str) -> bool:
    return shutil.which(kind) is not None


def start_proxy(kind: str, workdir: Path, backends: list[str], port: int | None = None,
                stream_timeout_s: int = 3600, ready_timeout_s: float = 20.0) -> tuple[Process, int]:
    """Render the proxy config into `workdir`, start the proxy in the foreground, wait for its port.
    Returns the proxy process and its port."""
    render = _render_module()
    port = port or free_port(LOOPBACK)
    run_dir = workdir / f"{kind}-run"
    run_dir.mkdir(parents=True, exist_ok=True)
    listen = f"{LOOPBACK}:{port}"
    text = render.render(kind, listen, backends, stream_timeout_s=stream_timeout_s, runtime_dir=str(run_dir))
    log = workdir / f"{kind}.log"
    if kind == "nginx":
        conf = run_dir / "nginx.conf"
        conf.write_text(text)
        cmd = ["nginx", "-c", str(conf), "-p", str(run_dir), "-e", str(run_dir / "error.log"), "-g", "daemon off;"]
    else:
        conf = run_dir / "haproxy.cfg"
        conf.write_text(text)
        cmd = ["haproxy", "-db", "-f", str(conf)]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    p = Process(kind, proc, log)

    def listening() -> bool:
        with socket.socket() as s:
            return s.connect_ex((LOOPBACK, port)) == 0

    try:
        wait_until(listening, ready_timeout_s, f"proxy {kind}", proc, log)
    except BaseException:
        p.stop(signal.SIGKILL)
        raise
    return p, port


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    server_args = []
    if "--" in argv:
        i = argv.index("--")
        argv, server_args = argv[:i], argv[i + 1:]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replicas", type=int, default=2)
    parser.add_argument("--proxy", choices=("nginx", "haproxy"), default="nginx")
    parser.add_argument("--port", type=int, default=8080, help="proxy port on 127.0.0.1")
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "xstreamvggt-scaleout",
                        help="logs and rendered configs")
    args = parser.parse_args(argv)
    if args.replicas < 1:
        parser.error(f"--replicas must be at least 1, got {args.replicas}")
    if not proxy_available(args.proxy):
        print(f"scaleout: {args.proxy} is not installed (apt-get install {args.proxy})", file=sys.stderr)
        return 2
    args.workdir.mkdir(parents=True, exist_ok=True)
    replicas: list[Replica] = []
    children: list[Replica | Process] = []  # everything to stop, in start order
    try:
        for i in range(args.replicas):
            r = start_replica(f"replica{i + 1}", args.workdir.resolve(), server_args or ["--random-model", "tiny"])
            replicas.append(r)
            children.append(r)
            print(f"{r.name}: gRPC {r.addr}  metrics {r.metrics_url}")
        proxy, port = start_proxy(args.proxy, args.workdir.resolve(), [r.addr for r in replicas], args.port)
        children.append(proxy)
        print(f"{args.proxy}: gRPC {LOOPBACK}:{port} -> {', '.join(r.addr for r in replicas)}")
        print("Ctrl-C stops everything")
        while all(c.proc.poll() is None for c in children):
            time.sleep(0.5)
        return 1
    except KeyboardInterrupt:
        return 0
    except (RuntimeError, TimeoutError, ValueError) as e:  # a replica or the proxy did not come up
        print(f"scaleout: error: {e}", file=sys.stderr)
        return 2
    finally:
        for c in reversed(children):
            c.stop()


if __name__ == "__main__":
    sys.exit(main())
