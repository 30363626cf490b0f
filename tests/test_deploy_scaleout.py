"""deploy/local/scaleout.py as an operator runs it: a signal stops everything it started, a taken
proxy port or a child that dies is reported in one line, `--help` shows the `--` passthrough, and
a Python without the package gets one line naming the venv. All on loopback, the tiny random model,
every child stopped by its PID."""

from __future__ import annotations

import importlib.util
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.deploy  # deployment artifacts and tools (each test skips without its tool)

REPO = Path(__file__).resolve().parents[1]
SCALEOUT = REPO / "deploy" / "local" / "scaleout.py"
SERVE_ARGS = ["--random-model", "tiny", "--max-sessions", "1", "--drain-grace", "2"]


def _load():
    spec = importlib.util.spec_from_file_location("xsv_scaleout", SCALEOUT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["xsv_scaleout"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


scaleout = _load()


def _running(pid: int) -> bool:
    """The process exists and is not a zombie waiting to be reaped."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _descendants(pid: int) -> set[int]:
    """Every process below `pid` (children, their children: nginx's workers), from /proc."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parents[int(entry)] = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    found, todo = set(), [pid]
    while todo:
        top = todo.pop()
        below = {child for child, parent in parents.items() if parent == top}
        todo += below - found
        found |= below
    return found


def _kill(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


class Scaleout:
    """`scaleout.py` as a child process; its stdout lines are collected by a reader thread."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("XSV_")}
        self.proc = subprocess.Popen([sys.executable, str(SCALEOUT), "--replicas", "1", "--port",
                                      str(scaleout.free_port()), "--workdir", str(tmp_path), *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: queue.Queue = queue.Queue()
        self.out: list[str] = []
        threading.Thread(target=lambda: [self.lines.put(line) for line in self.proc.stdout], daemon=True).start()

    def wait_ready(self, timeout_s: float = 90) -> dict[str, int]:
        """Block until it says it runs; return {child name: pid} from its output."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            self.out.append(line)
            if "stops everything" in line:
                return {m.group(1): int(m.group(2))
                        for m in (re.match(r"(\w+): gRPC .* pid (\d+)$", s.strip()) for s in self.out) if m}
        raise AssertionError(f"scaleout did not come up: {''.join(self.out)}{self.stop()}")

    def stop(self) -> str:
        """Kill it if it still runs; return its stderr."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        return self.proc.stderr.read()


@pytest.mark.deploy("nginx")
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_the_replicas_and_the_proxy(sig, tmp_path):
    """`kill PID` (systemd, a supervisor, a closed terminal) stops the replicas and the proxy as
    Ctrl-C does, instead of leaving them running."""
    run = Scaleout(tmp_path, "--", *SERVE_ARGS)
    started: set[int] = set()
    try:
        named = run.wait_ready()
        started = _descendants(run.proc.pid)  # the replica, nginx's master and its workers
        assert set(named.values()) <= started and len(started) >= 3, (named, started)
        run.proc.send_signal(sig)
        assert run.proc.wait(60) == 0
        err = run.stop()
        assert f"scaleout: {signal.Signals(sig).name}: stopping" in err and "Traceback" not in err, err
        left = {pid: Path(f"/proc/{pid}/cmdline").read_bytes()[:80] for pid in started if _running(pid)}
        assert not left, f"still running after {signal.Signals(sig).name}: {left}"
    finally:
        run.stop()
        _kill(started)


@pytest.mark.deploy("nginx")
@pytest.mark.timeout(120)
def test_a_signal_while_a_replica_starts_stops_it_too(tmp_path):
    """SIGTERM while the first replica still loads (before scaleout has its handle): that child
    is stopped as well, not left behind."""
    run = Scaleout(tmp_path, "--", *SERVE_ARGS)
    started: set[int] = set()
    try:
        deadline = time.monotonic() + 30
        while not started and time.monotonic() < deadline:
            started = _descendants(run.proc.pid)  # the replica's process exists: it is importing torch
            time.sleep(0.02)
        assert started, "no replica process appeared"
        run.proc.send_signal(signal.SIGTERM)
        assert run.proc.wait(60) == 0
        assert not run.out and run.lines.empty(), "the signal came after the replica was up: not this case"
        assert "scaleout: SIGTERM: stopping" in run.stop()
        started |= _descendants(run.proc.pid)
        assert not [pid for pid in started if _running(pid)]
    finally:
        run.stop()
        _kill(started)


@pytest.mark.deploy("nginx")
@pytest.mark.timeout(120)
def test_a_child_that_dies_is_reported(tmp_path):
    """Exit 1 says which child died, with the end of its log, and stops the others."""
    run = Scaleout(tmp_path, "--", *SERVE_ARGS)
    started: set[int] = set()
    try:
        named = run.wait_ready()
        started = _descendants(run.proc.pid)
        os.kill(named["replica1"], signal.SIGKILL)
        assert run.proc.wait(60) == 1
        err = run.stop()
        assert err.startswith("scaleout: error: replica1 exited with status -9; stopping the rest"), err
        assert '"server_start"' in err, "the end of its log follows"
        assert not any(_running(pid) for pid in started)  # nginx stopped with its workers
    finally:
        run.stop()
        _kill(started)


@pytest.mark.deploy("nginx")
def test_a_taken_proxy_port_is_refused_in_one_line(tmp_path):
    """Another process listens on --port: refused at once, before any replica starts, naming it."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        start = time.monotonic()
        proc = subprocess.run([sys.executable, str(SCALEOUT), "--port", str(port), "--workdir", str(tmp_path)],
                              capture_output=True, text=True, timeout=60)
        assert time.monotonic() - start < 20
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert proc.stderr == f"scaleout: error: port {port} on 127.0.0.1 is already in use " \
                          "(another process listens there; pick a free --port)\n", proc.stderr


@pytest.mark.deploy("nginx")
@pytest.mark.timeout(60)
def test_proxy_readiness_needs_the_proxy_itself_listening(tmp_path, monkeypatch):
    """With the free-port check out of the way, a proxy that cannot bind (another socket holds the
    port) is not taken for ready because that socket answers: start_proxy fails with the proxy's log."""
    monkeypatch.setattr(scaleout, "port_in_use", lambda port, host="127.0.0.1": None)
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(RuntimeError, match=r"(?s)process exited with .*Address already in use"):
            proxy, _ = scaleout.start_proxy("nginx", tmp_path, ["127.0.0.1:1"], port)
            proxy.stop(signal.SIGKILL)  # only reached when the check is broken


@pytest.mark.deploy("haproxy")
@pytest.mark.timeout(60)
def test_proxy_readiness_sees_its_own_listening_socket(tmp_path):
    """And a proxy that does listen is ready (the /proc check finds its socket)."""
    proxy, port = scaleout.start_proxy("haproxy", tmp_path, ["127.0.0.1:1"])
    try:
        assert scaleout.listens(proxy.proc.pid, port) is True
        assert scaleout.listens(os.getpid(), port) is False
    finally:
        proxy.stop(signal.SIGKILL)


def test_help_shows_the_serve_passthrough():
    proc = subprocess.run([sys.executable, str(SCALEOUT), "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    usage = proc.stdout.split("\n\n")[0]
    assert usage.startswith("usage: scaleout.py") and usage.rstrip().endswith("[-- SERVE_ARGS ...]"), usage
    assert "Everything after `--` is passed to each replica's `xstreamvggt serve`" in proc.stdout
    assert "SIGTERM" in proc.stdout


def test_a_python_without_the_package_gets_one_line_naming_the_venv(tmp_path):
    """`python3 deploy/local/scaleout.py` with a Python that lacks the package (here the venv's
    own, with site-packages switched off: -S)."""
    proc = subprocess.run([sys.executable, "-S", str(SCALEOUT), "--help"], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 2 and proc.stdout == "", proc
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("scaleout: error: ") and "cannot import the xstreamvggt package" in lines[0]
    assert "make setup" in lines[0] and ".venv/bin/python deploy/local/scaleout.py" in lines[0]


def test_an_unusable_workdir_is_one_line(tmp_path):
    if not scaleout.proxy_available("nginx"):
        pytest.skip("nginx not installed")
    blocker = tmp_path / "file"
    blocker.write_text("")
    proc = subprocess.run([sys.executable, str(SCALEOUT), "--port", str(scaleout.free_port()),
                           "--workdir", str(blocker / "sub")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith(f"scaleout: error: cannot use --workdir {blocker / 'sub'}: "), proc.stderr
