"""Run `xstreamvggt serve` as a child process and know when it is ready.

One place for what the demo, the local scale-out tool and the end-to-end and deploy tests all
need: start a server on loopback (any free port), wait for its `server_start` log event (logged
after the gRPC port is bound and health is SERVING), read its address, and stop it with SIGTERM
(a graceful drain) or SIGKILL. Readiness is read from that event, so the server must log at INFO
(its default) or DEBUG. `health_status` asks any server (or proxy) for its grpc.health.v1 status;
`free_port` finds a port for a child that must be told one up front.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path


class ServerStartError(RuntimeError):
    """The server process exited or did not log `server_start` in time; the message holds its log tail."""


@dataclass
class ServerProcess:
    """A running `xstreamvggt serve` child. Use `ServerProcess.start(...)`, ideally as a context manager."""

    proc: subprocess.Popen
    address: str  # "host:port" the gRPC server listens on
    metrics_port: int | None
    start_event: dict
    _lines: list[str] = field(default_factory=list, repr=False)
    _pump: threading.Thread | None = field(default=None, repr=False)

    @property
    def port(self) -> int:
        return int(self.address.rsplit(":", 1)[1])

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def metrics_url(self) -> str | None:
        """`http://host:port/metrics` of the server's Prometheus endpoint (None when it has none)."""
        if self.metrics_port is None:
            return None
        host = self.address.rsplit(":", 1)[0]  # the replicas here serve both on the same host
        return f"http://{host}:{self.metrics_port}/metrics"

    def health(self, timeout_s: float = 1.0) -> str:
        """This server's grpc.health.v1 status name (see `health_status`)."""
        return health_status(self.address, timeout_s)

    def log_text(self) -> str:
        """Everything the server wrote to stdout/stderr so far."""
        return "".join(self._lines)

    def events(self, name: str | None = None) -> list[dict]:
        """The structured JSON log events so far, optionally only those named `name`."""
        out = []
        for line in list(self._lines):
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if isinstance(ev, dict) and (name is None or ev.get("event") == name):
                out.append(ev)
        return out

    @classmethod
    def start(cls, serve_args: list[str], host: str | None = "127.0.0.1", port: int | None = 0,
              timeout_s: float = 120.0, log_path: str | Path | None = None, env: dict[str, str] | None = None,
              cwd: str | Path | None = None, isolate_env: bool = False) -> ServerProcess:
        """Start `python -m xstreamvggt serve --host HOST --port PORT <serve_args>` and return once ready.

        `port=0` lets the server pick a free port (read back from its start event); `host=None` /
        `port=None` leave the flag out (the server then reads XSV_HOST / XSV_PORT, or its default).
        `env` is added to this process's environment; `isolate_env` first drops the inherited
        XSV_* variables, so that only `serve_args` and `env` configure the server. The server's
        output is kept in memory (`log_text()`) and, with `log_path`, also written there."""
        address = ([] if host is None else ["--host", host]) + ([] if port is None else ["--port", str(port)])
        cmd = [sys.executable, "-m", "xstreamvggt", "serve", *address, *serve_args]
        inherited = {k: v for k, v in os.environ.items() if not (isolate_env and k.startswith("XSV_"))}
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd,
                                env={**inherited, "PYTHONUNBUFFERED": "1", **(env or {})})
        lines: list[str] = []
        started: dict = {}
        ready = threading.Event()
        log_file = None
        if log_path is not None:
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
            log_file = open(log_path, "w")

        def pump() -> None:
            assert proc.stdout is not None  # started with stdout=PIPE
            for line in proc.stdout:
                lines.append(line)
                if log_file:
                    log_file.write(line)
                    log_file.flush()
                if not ready.is_set() and '"server_start"' in line:
                    try:
                        started.update(json.loads(line))
                    except ValueError:
                        continue
                    ready.set()
            if log_file:
                log_file.close()
            ready.set()  # process ended: wake the waiter

        reader = threading.Thread(target=pump, name=f"serve-log-{proc.pid}", daemon=True)
        reader.start()
        if not ready.wait(timeout_s) or not started:
            proc.kill()
            proc.wait()
            tail = "".join(lines[-40:])
            raise ServerStartError(f"`xstreamvggt serve` did not start (exit {proc.returncode}):\n{tail}")
        return cls(proc=proc, address=started["address"], metrics_port=started.get("metrics_port"),
                   start_event=started, _lines=lines, _pump=reader)

    def send_signal(self, sig: int) -> None:
        """Signal the server process (SIGTERM starts a graceful drain)."""
        self.proc.send_signal(sig)

    def wait(self, timeout_s: float | None = None) -> int:
        """Wait for the process to exit and its output to be read to the end; return its exit status.
        Raises `subprocess.TimeoutExpired` if it is still running after `timeout_s`."""
        code = self.proc.wait(timeout=timeout_s)
        if self._pump is not None:
            self._pump.join(5)
        return code

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        """Send `sig` (SIGTERM drains), wait up to `timeout_s`, then kill. Returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                return self.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.wait()

    def wait_for_event(self, name: str, timeout_s: float = 10.0) -> dict:
        """Block until the server logs an event called `name`; return it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = self.events(name)
            if found:
                return found[-1]
            time.sleep(0.05)
        raise TimeoutError(f"server logged no {name!r} event within {timeout_s} s")

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on `host` that nothing listens on right now (for a child that needs it up front)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def health_status(address: str, timeout_s: float = 1.0) -> str:
    """The grpc.health.v1 status name ("SERVING", "NOT_SERVING", ...) of the overall service at
    `address` ("host:port", plaintext), or the gRPC error code name when the check fails
    (e.g. "UNAVAILABLE" when nothing listens there)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(address) as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=timeout_s)
        except grpc.RpcError as e:
            return e.code().name
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
