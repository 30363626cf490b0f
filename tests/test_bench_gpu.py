"""bench/gpu/run.sh, the one-shot GPU benchmark, end to end on the CPU (`--smoke`, eager rows): a session
lent a GPU gets one try at it, so it must run as written, write its table, and say which rows it cut."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def _run(out: Path, *args: str) -> subprocess.CompletedProcess:
    # run.sh keeps compiled kernels in the checkout's build/ unless told otherwise: a test writes only in tmp
    env = {**os.environ, "PYTHON": sys.executable, "XSV_BENCH_RESULTS": str(out),
           "TORCHINDUCTOR_CACHE_DIR": str(out / "compile-cache")}
    # --device cpu: on a GPU host too, the asserts below are about the CPU path (no pools, no sync counts)
    return subprocess.run(["bash", str(REPO / "bench/gpu/run.sh"), "--smoke", "--no-compile", "--device", "cpu", *args],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def _bench(monkeypatch):
    """bench/gpu/bench_gpu.py as a module (its directory on sys.path for the test)."""
    monkeypatch.syspath_prepend(str(REPO / "bench" / "gpu"))
    return importlib.import_module("bench_gpu")


def _rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()
            if line.startswith("| eager")]


@pytest.mark.slow  # the tiny model streams ~30 frames in all; ~10 s
def test_gpu_benchmark_smoke_writes_every_row(tmp_path):
    r = _run(tmp_path, "--sessions", "1,2", "--grpc-sessions", "2", "--split-sessions", "3")
    assert r.returncode == 0, r.stderr[-3000:]
    text = (tmp_path / "gpu_smoke.md").read_text()
    rows = _rows(text)
    assert [(row[1], row[2]) for row in rows] == [("in-process", "1"), ("in-process", "2"), ("sealed", "3"),
                                                  ("gRPC", "2")]
    for row in rows:
        assert float(row[3]) > 0 and float(row[4]) >= float(row[3]), row  # frames/s per session, aggregate
        assert float(row[6]) >= float(row[5]) > 0, row  # p99 >= p50
    assert all(row[11] == "-" for row in rows)  # CUDA-graph pools: CUDA only
    assert rows[0][12].isdigit() and int(rows[0][12]) > 0  # kernel ops of one profiled step
    assert all(row[13] == "-" for row in rows)  # host syncs: CUDA's sync debug mode only
    assert "failed" not in text and "Incomplete" not in text
    assert "grpcio" in text and "protobuf" in text  # the software line
    assert not list(tmp_path.glob("*.tmp"))  # written whole
    assert (tmp_path / "gpu_smoke.png").stat().st_size > 10_000 and "(gpu_smoke.png)" in text  # its picture


@pytest.mark.slow
def test_gpu_benchmark_skips_rows_past_its_budget_and_rejects_bad_counts(tmp_path):
    r = _run(tmp_path, "--sessions", "1", "--grpc-sessions", "2", "--budget-s", "0.001")
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _rows((tmp_path / "gpu_smoke.md").read_text())
    assert len(rows) == 3 and all("skipped: 0 s time budget spent" in row[-1] for row in rows), rows
    assert [row[1] for row in rows] == ["in-process", "sealed", "gRPC"]  # --smoke's sealed row: 3 sessions

    for flags, message in ((["--sessions", "0,8"], "session counts must be >= 1"),
                           (["--budget-s", "-5"], "--budget-s must be > 0, got -5.0"),
                           (["--grpc-sessions", "-1"], "--grpc-sessions must be >= 0, got -1"),
                           (["--split-sessions", "2"], "--split-sessions must be >= 0 and not one of --sessions"),
                           (["--sessions", "1,3"], "not one of --sessions, got 3")):  # --smoke's default, 3
        bad = _run(tmp_path, *flags)
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


@pytest.mark.slow  # starts the tiny model; a few seconds
def test_the_watchdog_ends_a_run_that_would_overrun_and_leaves_its_page(tmp_path):
    """The device tool kills a command at its limit without a trace, and a compile cannot be cut between
    frames: the watchdog ends the run first, with the page written (how far it got) and a status of its own."""
    r = _run(tmp_path, "--sessions", "1", "--grpc-sessions", "0", "--split-sessions", "0", "--hard-limit-s", "1")
    assert r.returncode == 3, (r.returncode, r.stderr[-3000:])
    assert "watchdog: 1 s limit reached" in r.stderr and "Traceback" not in r.stderr, r.stderr[-3000:]
    text = (tmp_path / "gpu_smoke.md").read_text()
    assert "Incomplete" in text and "Stopped by the watchdog 1 s after the start" in text, text
    assert not list(tmp_path.glob("*.tmp"))  # written whole

    bad = _run(tmp_path, "--hard-limit-s", "-1")
    assert bad.returncode == 2 and "--hard-limit-s must be >= 0" in bad.stderr, bad.stderr


@pytest.mark.slow  # one eager row of the tiny model; a few seconds
def test_a_model_that_does_not_load_or_a_failed_prefill_is_on_the_page(tmp_path, monkeypatch):
    """What fails before the rows is on the page, not only in the log: a model that does not load ends the
    run (status 1), and a prefill that fails (here a bare `assert`, which has no message) leaves the rows to
    start from new sessions."""
    bench = _bench(monkeypatch)
    monkeypatch.setattr(bench, "RESULTS", tmp_path)
    flags = ["--smoke", "--device", "cpu", "--no-compile", "--sessions", "1", "--grpc-sessions", "0",
             "--split-sessions", "0"]

    def no_weights(self, device, dtype=None):
        raise OSError("no such file: checkpoints.pth")

    with monkeypatch.context() as m:
        m.setattr(bench.ModelSource, "load", no_weights)
        assert bench.main(flags) == 1
    text = (tmp_path / "gpu_smoke.md").read_text()
    assert "**The model did not load: OSError: no such file: checkpoints.pth**" in text and "no row yet" in text

    def failing_prefill(model, plan):
        raise AssertionError

    monkeypatch.setattr(bench, "prefill", failing_prefill)
    threads: list[str] = []  # the thread of every step: the warm-up on the main one, as in the server
    step_sessions = bench.step_sessions
    monkeypatch.setattr(bench, "step_sessions",
                        lambda *a, **k: (threads.append(threading.current_thread().name), step_sessions(*a, **k))[1])
    assert bench.main(flags) == 0
    text = (tmp_path / "gpu_smoke.md").read_text()
    assert "**The prefill failed (AssertionError): the in-process rows start from new sessions.**" in text
    rows = _rows(text)
    assert len(rows) == 1 and float(rows[0][3]) > 0, rows  # the row measured frames all the same
    assert "frames from new sessions" in text
    # the measured frames on another thread, as the server's batching worker replays what its warm-up recorded
    measured = bench.SMOKE_PLAN.frames
    assert threads[-measured:] == ["bench-measure"] * measured and set(threads[:-measured]) == {"MainThread"}


def test_on_another_thread_runs_there_and_raises_here(monkeypatch):
    bench = _bench(monkeypatch)
    seen: list[int] = []
    bench.on_another_thread(lambda: seen.append(threading.get_ident()))
    assert seen and seen[0] != threading.get_ident()

    def fails():
        raise KeyError("on the worker")

    with pytest.raises(KeyError, match="on the worker"):
        bench.on_another_thread(fails)


def test_a_note_names_an_exception_without_a_message_and_inductors_cudagraph_skips(monkeypatch):
    """A row's note must not fail on an exception with no message (a bare `assert` inside torch): that
    would end the run. And a compile row says why inductor did not make a CUDA graph, which torch logs on a
    log that does not print by default (2.8: perf hints; 2.13: cudagraphs)."""
    import logging

    bench = _bench(monkeypatch)
    assert bench.first_line(AssertionError()) == "AssertionError"
    assert bench.first_line(RuntimeError("first\nsecond")) == "RuntimeError: first"
    assert bench.first_line(ValueError("x" * 300), 10) == "ValueError: " + "x" * 10
    assert bench.joined("a", "", "b") == "a; b" and bench.joined("", "") == ""

    from torch._inductor.cudagraph_utils import log_cudagraph_skip_and_bump_counter

    skips = bench.CudagraphSkips().install()
    try:
        assert skips.note_since(0) == ""
        log_cudagraph_skip_and_bump_counter("skipping cudagraphs due to mutated inputs (2 instances)")
        assert skips.note_since(0) == ("inductor's CUDA-graph warnings (1): skipping cudagraphs due to mutated inputs "
                                       "(2 instances)")
        assert skips.note_since(1) == ""
    finally:
        for name in skips.LOGGERS:
            logging.getLogger(name).removeHandler(skips)


def test_host_syncs_are_counted_by_call_site_and_the_debug_mode_restored(monkeypatch):
    """The GPU run's sync count, off CUDA: what `set_sync_debug_mode("warn")` would report (one warning per
    synchronising call, at the Python line that made it) is counted per line, other warnings pass on, and
    the mode goes back to "default" also when the step raises."""
    bench = _bench(monkeypatch)
    modes: list[str] = []
    monkeypatch.setattr(torch.cuda, "set_sync_debug_mode", modes.append)
    monkeypatch.setattr(bench, "sync", lambda device: None)
    cuda = torch.device("cuda")

    def step():
        for _ in range(2):
            warnings.warn(bench.SYNC_WARNING, stacklevel=1)
        warnings.warn(bench.SYNC_WARNING, stacklevel=1)
        warnings.warn("not a sync", DeprecationWarning, stacklevel=1)

    with pytest.warns(DeprecationWarning, match="not a sync"):
        syncs = bench.host_syncs_per_step(step, cuda)
    assert syncs.count == 3 and [n for _, n in syncs.sites] == [2, 1], syncs
    assert all(site.startswith("tests/test_bench_gpu.py:") for site, _ in syncs.sites)
    assert len({site for site, _ in syncs.sites}) == 2 and str(syncs).count(" x") == 2
    assert modes == ["warn", "default"]

    modes.clear()
    assert bench.host_syncs_per_step(lambda: None, cuda).count == 0 and modes == ["warn", "default"]

    def fails():
        raise RuntimeError("the step failed")

    modes.clear()
    with pytest.raises(RuntimeError, match="the step failed"):
        bench.host_syncs_per_step(fails, cuda)
    assert modes == ["warn", "default"]
    assert bench.host_syncs_per_step(step, torch.device("cpu")) is None  # no CUDA: not measured


def test_peak_memory_counts_what_the_cuda_graph_pools_hold_beyond_the_allocator(monkeypatch):
    """A CUDA-graph replay allocates nothing, so `max_memory_allocated` misses the activations the graphs keep
    in their pools: the peak adds the pools' bytes beyond their live tensors, and the row shows what they
    hold (off CUDA: not measured)."""
    bench = _bench(monkeypatch)
    from xstreamvggt.compile import GraphPoolBytes

    mib = 2**20
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda device: 100 * mib)
    monkeypatch.setattr(bench, "graph_pool_bytes", lambda device: GraphPoolBytes(held=30 * mib, allocated=8 * mib))
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert bench.peak(cuda) == 122 * mib and bench.pool_held(cuda) == 30 * mib
    assert bench.peak(cpu) is None and bench.pool_held(cpu) is None
    row = bench.Row("compile", "in-process", 1, latencies=[0.01] * 4, wall_s=0.04, frames_per_session=4,
                    peak=122 * mib, predicted=120 * mib, workspace=40 * mib, graph_pool=30 * mib)
    cells = bench.fmt_row(row)
    assert cells[7:12] == ["122.0", "120.0", "+1.7%", "40.0", "30.0"], cells


def test_the_plot_draws_what_a_gpu_run_measures(tmp_path, monkeypatch):
    """The picture of a GPU run's rows, off the GPU (rows as a run makes them): throughput lines per mode, gRPC
    as points, the targets, and peak against predicted memory; a skipped row draws nothing."""
    bench = _bench(monkeypatch)
    import matplotlib.pyplot as plt

    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figures.append(fig), close(fig)))
    gib = 2**30
    rows = [bench.Row(mode, "in-process", n, latencies=[0.01] * 4, wall_s=0.04 * n, frames_per_session=4,
                      peak=(n + 1) * gib, predicted=(n + 2) * gib) for mode in ("eager", "compile") for n in (1, 8)]
    rows.append(bench.Row("eager", "gRPC", 8, latencies=[0.01] * 16, wall_s=2.0))
    rows.append(bench.Row("compile", "gRPC", 8, note="skipped: 450 s time budget spent"))
    path = bench.plot(rows, tmp_path / "gpu.png", "a test", targets=True)
    assert path == tmp_path / "gpu.png" and path.stat().st_size > 10_000 and not list(tmp_path.glob("*.tmp"))
    fps, mem = figures[-1].axes
    labels = fps.get_legend_handles_labels()[1]
    assert labels == ["eager, in process", "eager, gRPC", "compile, in process",
                      "target: 120 aggregate (8+ sessions)", "target: 30 (1 session)"], labels
    eager = fps.lines[0]
    assert list(eager.get_xdata()) == [1, 8] and list(eager.get_ydata()) == [100.0, 100.0]  # 4 frames in 0.04 s
    assert list(fps.lines[1].get_ydata()) == [8.0]  # gRPC: 16 frames in 2 s, all clients together
    peak, predicted = mem.lines[:2]
    assert list(peak.get_ydata()) == [2.0, 9.0] and list(predicted.get_ydata()) == [3.0, 10.0]
    assert len(mem.lines) == 4 and not mem.texts and fps.get_ylim()[0] == 0

    figures.clear()  # before the first row, or without CUDA: the panels say why they are empty
    bench.plot(rows[-1:], tmp_path / "gpu.png", "a test", targets=False)
    fps, mem = figures[-1].axes
    assert [t.get_text() for t in fps.texts + mem.texts] == ["no row measured yet", "memory is measured on CUDA only"]


def test_the_grpc_rows_note_says_how_the_compiled_step_ran_its_passes(monkeypatch):
    """A compile row over gRPC says how its passes ran (CUDA-graph replays, compiled kernels, eager) and how
    many batches the sealed step split, counted over the row alone; an eager row says nothing of it."""
    bench = _bench(monkeypatch)

    assert bench.passes_note(None, None) == ""
    before = {"graph": 1, "compiled": 2, "eager": 0, "split": 0}
    after = {"graph": 41, "compiled": 5, "eager": 1, "split": 2}
    assert bench.passes_note(before, after) == "passes: 40 graph, 3 compiled, 1 eager; 2 batches split"
    assert bench.passes_note(None, after) == "passes: 41 graph, 5 compiled, 1 eager; 2 batches split"
