#!/usr/bin/env python3
r"""Local scale-out on loopback: N server replicas behind a real gRPC proxy (nginx or HAProxy).

    .venv/bin/python deploy/local/scaleout.py --replicas 2 --proxy nginx --port 8080 -- \
        --random-model tiny --max-sessions 2

Run it with the project's virtual environment (`make setup` makes `.venv`): it starts the replicas
with the same Python, which must have the xstreamvggt package. Everything after `--` goes to each
`xstreamvggt serve` (model, capacity, limits). Clients connect to 127.0.0.1:PORT; the proxy spreads
new sessions over the replicas round robin and a client that is refused with RESOURCE_EXHAUSTED
retries and lands on the next replica. Ctrl-C, SIGTERM or SIGHUP stops all.
The tests (tests/test_deploy_proxy.py, tests/test_deploy_scaleout.py) drive the same functions.
"""

from __future__ import annotations

import argparse
import errno
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

try:
    from xstreamvggt_server.launcher import ServerProcess, free_port
except ImportError as _missing:
    if __name__ != "__main__":
        raise
    print(f"scaleout: error: {sys.executable} cannot import the xstreamvggt package ({_missing}); run this with "
          "the project's virtual environment: `make setup`, then `.venv/bin/python deploy/local/scaleout.py`",
          file=sys.stderr)
    sys.exit(2)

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


def port_in_use(port: int, host: str = LOOPBACK) -> str | None:
    """Why `host:port` cannot be listened on (e.g. another process holds it), or None when it can."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the proxies do: TIME_WAIT is no obstacle
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                return f"port {port} on {host} is already in use (another process listens there; pick a free --port)"
            return f"cannot listen on {host}:{port}: {e.strerror or e}"
    return None


def listens(pid: int, port: int) -> bool | None:
    """Whether process `pid` holds a TCP socket listening on `port` (Linux /proc), None where that
    cannot be read."""
    inodes = set()
    try:
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            if not os.path.exists(table):
                continue
            with open(table) as f:
                for row in f.readlines()[1:]:
                    cols = row.split()  # sl local_address rem_address st ... uid timeout inode
                    if cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                        inodes.add(cols[9])
        fds = os.listdir(f"/proc/{pid}/fd")
    except (OSError, IndexError, ValueError):
        return None
    for fd in fds:
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:[") and link[8:-1] in inodes:
            return True
    return False


def _log_tail(log: Path, chars: int = 3000) -> str:
    return log.read_text(errors="replace")[-chars:] if log.exists() else ""


def start_proxy(kind: str, workdir: Path, backends: list[str], port: int | None = None,
                stream_timeout_s: int = 3600, ready_timeout_s: float = 20.0) -> tuple[Process, int]:
    """Render the proxy config into `workdir`, start the proxy in the foreground, wait for its port.
    Returns the proxy process and its port. Raises RuntimeError when `port` is taken or the proxy
    exits before it listens (the message names the port, or holds the proxy's log tail)."""
    render = _render_module()
    port = port or free_port(LOOPBACK)
    busy = port_in_use(port)
    if busy:
        raise RuntimeError(f"proxy {kind}: {busy}")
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
        # the proxy itself must hold the listening socket: one that fails to bind (and exits, or
        # retries first as nginx does) must not pass for ready because another process answers there
        if proc.poll() is not None:
            return False
        owned = listens(proc.pid, port)
        if owned is not None:
            return owned
        with socket.socket() as s:  # no /proc: at least something answers and the proxy still runs
            return s.connect_ex((LOOPBACK, port)) == 0 and proc.poll() is None

    try:
        wait_until(listening, ready_timeout_s, f"proxy {kind} on {listen}", proc, log)
    except BaseException:
        p.stop(signal.SIGTERM, timeout_s=5)  # SIGTERM: nginx's master takes its workers down with it
        raise
    return p, port


class Stop(Exception):
    """SIGTERM or SIGHUP arrived: stop everything, as Ctrl-C does."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def _child_pids() -> set[int]:
    """PIDs of this process's children (Linux /proc; empty elsewhere)."""
    me, out = os.getpid(), set[int]()
    try:
        entries = os.listdir("/proc")
    except OSError:
        return out
    for entry in entries:
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    stat = f.read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == me:  # field 4, after "(comm)": the parent's pid
                out.add(int(entry))
    return out


def _reap(pids: set[int], timeout_s: float = 10.0) -> None:
    """SIGTERM children this process has no handle on (a replica a signal interrupted while it was
    starting), then SIGKILL what is left after `timeout_s`."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout_s
        while pids and time.monotonic() < deadline:
            for pid in list(pids):
                try:
                    done, _ = os.waitpid(pid, os.WNOHANG)
                except ChildProcessError:  # already reaped (by its Popen)
                    done = pid
                if done:
                    pids.discard(pid)
            time.sleep(0.05)
        if not pids:
            return


def start_replica_or_reap(name: str, workdir: Path, server_args: list[str]) -> Replica:
    """`start_replica`, but a child it leaves behind when interrupted (Ctrl-C, Stop) is stopped too."""
    before = _child_pids()
    try:
        return start_replica(name, workdir, server_args)
    except BaseException:
        _reap(_child_pids() - before)
        raise


EPILOG = """\
Everything after `--` is passed to each replica's `xstreamvggt serve` (see `xstreamvggt serve --help`):
model, capacity, limits. Without it the replicas run the random tiny model (`--random-model tiny`).

  .venv/bin/python deploy/local/scaleout.py --replicas 2 --proxy nginx --port 8080 -- \\
      --random-model tiny --max-sessions 2

Ctrl-C, SIGTERM or SIGHUP stops the proxy and the replicas. Logs and rendered configs are in --workdir.
"""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--replicas", type=int, default=2)
    parser.add_argument("--proxy", choices=("nginx", "haproxy"), default="nginx")
    parser.add_argument("--port", type=int, default=8080, help="proxy port on 127.0.0.1")
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "xstreamvggt-scaleout",
                        help="logs and rendered configs")
    parser.usage = parser.format_usage().removeprefix("usage: ").strip() + " [-- SERVE_ARGS ...]"
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    server_args = []
    if "--" in argv:
        i = argv.index("--")
        argv, server_args = argv[:i], argv[i + 1:]
    parser = _parser()
    args = parser.parse_args(argv)
    if args.replicas < 1:
        parser.error(f"--replicas must be at least 1, got {args.replicas}")
    if not 0 < args.port < 65536:
        parser.error(f"--port must be 1..65535, got {args.port}")
    if not proxy_available(args.proxy):
        print(f"scaleout: {args.proxy} is not installed (apt-get install {args.proxy})", file=sys.stderr)
        return 2
    busy = port_in_use(args.port)
    if busy:  # before the replicas start: nothing to wait for or to stop
        print(f"scaleout: error: {busy}", file=sys.stderr)
        return 2
    try:
        args.workdir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"scaleout: error: cannot use --workdir {args.workdir}: {e.strerror or e}", file=sys.stderr)
        return 2
    replicas: list[Replica] = []
    children: list[Replica | Process] = []  # everything to stop, in start order
    stopping = False

    def on_signal(signum: int, _frame) -> None:
        if not stopping:  # once: a second signal must not cut the clean-up short
            raise Stop(signum)

    previous = {}
    if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
        previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}
    try:
        for i in range(args.replicas):
            r = start_replica_or_reap(f"replica{i + 1}", args.workdir.resolve(),
                                      server_args or ["--random-model", "tiny"])
            replicas.append(r)
            children.append(r)
            print(f"{r.name}: gRPC {r.addr}  metrics {r.metrics_url}  pid {r.proc.pid}", flush=True)
        proxy, port = start_proxy(args.proxy, args.workdir.resolve(), [r.addr for r in replicas], args.port)
        children.append(proxy)
        print(f"{args.proxy}: gRPC {LOOPBACK}:{port} -> {', '.join(r.addr for r in replicas)}  pid {proxy.proc.pid}")
        print("Ctrl-C (or SIGTERM) stops everything", flush=True)
        while all(c.proc.poll() is None for c in children):
            time.sleep(0.5)
        dead = next(c for c in children if c.proc.poll() is not None)
        print(f"scaleout: error: {dead.name} exited with status {dead.proc.returncode}; stopping the rest "
              f"(its log: {dead.log})\n{_log_tail(dead.log)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    except Stop as e:
        print(f"scaleout: {e}: stopping the proxy and the replicas", file=sys.stderr, flush=True)
        return 0
    except (RuntimeError, TimeoutError, ValueError, OSError) as e:  # a replica or the proxy did not come up
        print(f"scaleout: error: {e}", file=sys.stderr)
        return 2
    finally:
        stopping = True
        for c in reversed(children):
            c.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
