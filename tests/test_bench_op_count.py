"""The kernel-op count of bench/bench_step_ops.py (also bench_compiled_ops.py and bench/gpu on CPU): what it
calls a kernel must be what would launch one on a GPU, or the before/after ratios of issue 11 mean little."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def kernels_of(monkeypatch):
    """`fn -> names of the kernel ops one call of fn dispatches`, by the benches' rule."""
    monkeypatch.syspath_prepend(str(REPO / "bench"))
    bench = importlib.import_module("bench_step_ops")

    def kernels(fn) -> list[str]:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            fn()
        no_kernel = set(bench.NO_KERNEL_OPS)
        return [e.name for e in prof.events() if bench.is_kernel(e, no_kernel)]

    return kernels


def test_ops_that_allocate_their_output_count_once(kernels_of):
    x, idx = torch.randn(8, 4), torch.tensor([0, 2, 5])
    # index_select and where allocate through aten::empty below them: still one kernel each
    assert kernels_of(lambda: x.index_select(0, idx)) == ["aten::index_select"]
    assert len(kernels_of(lambda: torch.where(x > 0, x, 0.0))) == 2  # the comparison and the select
    assert len(kernels_of(lambda: torch.mm(x, x.t()))) == 1


def test_views_allocations_and_no_op_conversions_count_none(kernels_of):
    x = torch.randn(8, 4)
    assert kernels_of(lambda: x.view(4, 8).transpose(0, 1).unsqueeze(0)[:, 1:]) == []
    assert kernels_of(lambda: x.t().reshape(32)) == ["aten::copy_"]  # a reshape that must copy does launch
    assert kernels_of(lambda: torch.empty(16, 16)) == []
    assert kernels_of(lambda: x.to(torch.float32)) == []  # returns x itself
    assert kernels_of(lambda: x.contiguous()) == []


def test_a_real_conversion_counts_its_copy_once(kernels_of):
    x = torch.randn(8, 4)
    assert kernels_of(lambda: x.half()) == ["aten::copy_"]
    assert kernels_of(lambda: x.t().contiguous()) == ["aten::copy_"]
    # a fused op counts once, however many ops it is made of in Python
    assert len(kernels_of(lambda: torch.nn.functional.layer_norm(x, (4,)))) == 1
