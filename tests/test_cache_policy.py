"""Policies on their own: the XStreamVGGT pruner against the reference inputs, and the
ablation baselines."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xstreamvggt.cache.policy import (
    FullPolicy,
    RandomPolicy,
    SlidingPolicy,
    XStreamPolicy,
    make_policy,
    max_stored_tokens,
)

README_F3_L0 = (list(range(40)) + [40, 42, 45, 46, 48, 49, 53, 54, 57, 58, 60, 62, 65, 68, 69, 72, 73, 84, 85, 95]
                + list(range(100, 140)))


@pytest.mark.parametrize("mode,cache", [("prune", 100), ("prune_quant", 100), ("prune_small", 12)])
def test_xstream_reproduces_reference_kept_rows(tiny_dir, mode, cache):
    d = np.load(tiny_dir / f"outputs_{mode}.npz")
    k = torch.from_numpy(d["prune_f3_l0_k_in"])[None]
    q = torch.from_numpy(d["prune_f3_l0_q_new"])[None]
    kept = XStreamPolicy(cache, pool_size=16, num_special=5).select(k.shape[2], 40, lambda: k, q)
    assert kept.dtype == torch.long
    assert kept.tolist() == d["kept_idx_f3_l0"].tolist()
    if mode == "prune":
        assert kept.tolist() == README_F3_L0


def test_pooled_queries_special_then_runs():
    q = torch.arange(2 * 40 * 3, dtype=torch.float32).reshape(1, 2, 40, 3)
    pooled = XStreamPolicy(100, pool_size=16, num_special=5).pooled_queries(q)
    assert pooled.shape == (1, 8, 3)  # 5 special + 35 patches -> 16, 16, 3
    p = pooled[0]
    head_mean = q[0].mean(0)
    assert torch.allclose(p[:5], head_mean[:5])
    assert torch.allclose(p[5], head_mean[5:21].mean(0))
    assert torch.allclose(p[7], head_mean[37:40].mean(0))
    # camera trunk: one token per step, nothing to pool
    assert XStreamPolicy(12).pooled_queries(q[:, :, :1]).shape == (1, 1, 3)
    # a batch of streams: row b is stream b's own pooling
    both = XStreamPolicy(100, pool_size=16, num_special=5).pooled_queries(torch.cat([q, -q]))
    assert torch.equal(both[0], p) and torch.equal(both[1], -p)


def test_xstream_scores_are_plain_dot_products():
    torch.manual_seed(0)
    H, N, T = 2, 6, 30
    k = torch.randn(1, H, T, 4)
    q = torch.randn(1, H, N, 4)
    pol = XStreamPolicy(14, pool_size=2, num_special=5)
    s = pol.middle_scores(T, N, lambda: k, q)
    qbar = torch.cat([q[0, :, :5], q[0, :, 5:6]], dim=1).mean(0)
    want = (qbar @ k[0, :, N:T - N].mean(0).T).mean(0)
    assert torch.allclose(s, want, atol=1e-6)
    kept = pol.select(T, N, lambda: k, q)
    middle = kept[N:-N] - N
    assert kept.numel() == 14 and set(middle.tolist()) == set(torch.topk(want, 2).indices.tolist())


def test_xstream_when_budget_below_two_frames():
    pol = XStreamPolicy(12)
    assert pol.max_stored(40) == 80
    assert pol.select(80, 40, None, None) is None      # frames 0 + 1: nothing to drop
    kept = pol.select(120, 40, None, None)             # keys are not even needed
    assert kept.tolist() == list(range(40)) + list(range(80, 120))
    assert pol.select(12, 1, None, None) is None       # camera trunk: N = 1


def test_sliding_keeps_most_recent():
    pol = SlidingPolicy(10)
    assert pol.select(10, 4, None, None) is None
    assert pol.select(14, 4, None, None).tolist() == list(range(4, 14))
    assert SlidingPolicy(3).select(8, 5, None, None).tolist() == list(range(3, 8))  # keeps the current frame


def test_random_is_seeded_and_protects_first_and_last():
    a = RandomPolicy(20, seed=1).select(60, 5, None, None)
    b = RandomPolicy(20, seed=1).select(60, 5, None, None)
    c = RandomPolicy(20, seed=2).select(60, 5, None, None)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a[:5].tolist() == list(range(5)) and a[-5:].tolist() == list(range(55, 60))
    assert a.numel() == 20 and bool((a[1:] > a[:-1]).all())


def test_full_keeps_everything_and_names():
    assert FullPolicy().select(10_000, 40, None, None) is None
    assert max_stored_tokens("full", 0, 40) is None
    assert max_stored_tokens("xstream", 2048, 1041) == 2082
    assert max_stored_tokens("xstream", 4096, 1041) == 4096
    assert max_stored_tokens("sliding", 2048, 1041) == 2048
    with pytest.raises(ValueError):
        make_policy("lru", 10)


def test_batched_scores_read_a_batch_window_in_place_and_own_windows_apart():
    from xstreamvggt.cache.policy import _rows_of_one_tensor

    batch = torch.randn(3, 2, 10, 4)
    rows = [batch[b:b + 1] for b in range(3)]
    assert _rows_of_one_tensor(rows) is batch
    assert _rows_of_one_tensor(rows[::-1]) is None  # not in batch order
    assert _rows_of_one_tensor(rows[:2]) is None    # not the whole tensor
    assert _rows_of_one_tensor([r.clone() for r in rows]) is None
    # the scores are the same either way
    torch.manual_seed(1)
    q = torch.randn(3, 2, 6, 4)
    p = XStreamPolicy(8, pool_size=2, num_special=1)
    together = XStreamPolicy.middle_scores_batch([p] * 3, 10, 2, [lambda r=r: r for r in rows], q)
    apart = XStreamPolicy.middle_scores_batch([p] * 3, 10, 2, [lambda r=r: r.clone() for r in rows], q)
    torch.testing.assert_close(together, apart, rtol=1e-6, atol=1e-6)
    assert together.shape == (3, 6)
