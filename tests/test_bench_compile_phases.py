"""bench/bench_compile_phases.py: its phases are counters this torch keeps, and its rows split a graph's
compile time into phases that add up."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "bench"))
    return importlib.import_module("bench_compile_phases")


def _sums(**seconds):
    """Counter sums as the probe prints them: {counter: [seconds, calls]}."""
    names = {"compile": "_compile.compile_inner", "user": "OutputGraph.call_user_compiler",
             "fx": "compile_fx_inner", "run": "GraphLowering.run", "sched": "Scheduler.__init__",
             "codegen": "Scheduler.codegen", "wait": "async_compile.wait", "files": "compile_file"}
    return {names[k]: [v, 1] for k, v in seconds.items()}


def test_a_row_per_compiling_frame_with_phases_that_add_up(bench):
    first = _sums(compile=100, user=90, fx=80, run=10, sched=10, codegen=30, wait=20, files=5)
    frames = [{"wall": 105.0, "sums": first},
              {"wall": 0.5, "sums": first},  # no counter moved: a frame that ran the compiled graph
              {"wall": 52.0, "sums": {**_sums(compile=150, user=135, fx=120, run=15, sched=20, codegen=50, wait=30),
                                      "compile_file": [7.0, 8]}}]
    rows = bench.graph_rows("packed INT4", frames)
    assert [r[:2] for r in rows] == [["packed INT4", 0], ["packed INT4", 2]]
    # frame 2's share: dynamo 50-45, AOT 45-40, lowering 5, scheduler 10, codegen 20, C++ wait 10
    assert rows[1][3:9] == ["5.0", "5.0", "5.0", "10.0", "20.0", "10.0"]
    assert rows[1][9] == f"{52.0 - 55.0:.1f}" and rows[1][10] == 7  # other = wall - phases; files built since
    assert sum(float(x) for x in rows[0][3:10]) == pytest.approx(105.0)
    # the totals sum each column over the compiling frames
    assert bench.totals(rows) == [["packed INT4", "157", "15", "15", "15", "20", "50", "30", "12", "8"]]


@pytest.mark.slow
def test_the_phases_are_counters_this_torch_keeps(bench, monkeypatch, tmp_path):
    import torch._dynamo.utils as dynamo_utils
    import torch._inductor.config as inductor_config

    # a cold compile, as the bench's: a cached graph or kernel skips the phases it would count
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    torch._dynamo.reset()
    dynamo_utils.compilation_time_metrics.clear()
    fn = torch.compile(lambda x: (x.sin() * 2).relu().sum(-1), backend="inductor")
    with inductor_config.patch(fx_graph_cache=False):
        fn(torch.rand(8, 8))
    kept = set(dynamo_utils.compilation_time_metrics)
    wanted = {key for _, pair in bench.PHASES for key in pair if key} | {"compile_file"}
    assert wanted <= kept, sorted(wanted - kept)
