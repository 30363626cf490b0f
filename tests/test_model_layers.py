"""Transformer layers and 2D RoPE, checked against direct re-derivations of their definitions."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from xstreamvggt.cache.base import LayerCache
from xstreamvggt.model.layers import Attention, Block, Mlp
from xstreamvggt.model.rope import RotaryPositionEmbedding2D, patch_positions


def test_patch_positions_layout():
    pos = patch_positions(2, 3, num_special=5, batch=2)
    assert pos.shape == (2, 11, 2)
    assert pos[:, :5].eq(0).all()
    assert pos[0, 5:].tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]]


def test_rope_matches_pairwise_rotation_definition():
    torch.manual_seed(0)
    D, base = 16, 100.0
    x = torch.randn(1, 2, 4, D, dtype=torch.float64)
    pos = torch.tensor([[[0, 0], [1, 3], [4, 2], [7, 7]]])
    out = RotaryPositionEmbedding2D(base)(x, pos)
    d = D // 2
    expected = torch.empty_like(x)
    for axis in range(2):  # first half: row, second half: column
        for j in range(d // 2):
            theta = pos[0, :, axis].double() * float(torch.tensor(base ** (-2 * j / d), dtype=torch.float32))
            a, b = x[..., axis * d + j], x[..., axis * d + j + d // 2]
            expected[..., axis * d + j] = a * torch.cos(theta) - b * torch.sin(theta)
            expected[..., axis * d + j + d // 2] = b * torch.cos(theta) + a * torch.sin(theta)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)


def test_rope_scores_depend_only_on_relative_position():
    torch.manual_seed(1)
    rope = RotaryPositionEmbedding2D(100.0)
    q, k = torch.randn(1, 1, 1, 32), torch.randn(1, 1, 1, 32)

    def score(pq, pk):
        return (rope(q, torch.tensor([[pq]])) * rope(k, torch.tensor([[pk]]))).sum()

    torch.testing.assert_close(score([2, 5], [1, 1]), score([4, 9], [3, 5]), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(score([2, 5], [1, 1]), score([5, 2], [1, 1]), atol=1e-3)


def test_rope_low_precision_uses_float32_angles():
    torch.manual_seed(2)
    x = torch.randn(1, 2, 6, 64)
    pos = torch.randint(0, 40, (1, 6, 2))
    rope = RotaryPositionEmbedding2D(100.0)
    out = rope(x.bfloat16(), pos)
    assert out.dtype == torch.bfloat16
    assert torch.equal(out, rope(x.bfloat16().float(), pos).bfloat16())


def test_mlp_uses_exact_gelu():
    torch.manual_seed(3)
    mlp = Mlp(8, 16)
    x = torch.randn(4, 8)
    h = mlp.fc1(x)
    expected = mlp.fc2(0.5 * h * (1 + torch.erf(h / math.sqrt(2))))
    torch.testing.assert_close(mlp(x), expected, rtol=0, atol=1e-6)


class RecordingCache(LayerCache):
    """Appends everything; records the calls so the protocol can be checked."""

    def __init__(self, k0=None, v0=None):
        self.k, self.v, self.calls = k0, v0, []

    def update(self, k, v):
        self.calls.append(("update", tuple(k.shape), k.dtype, v.dtype))
        self._new = (k if self.k is None else torch.cat([self.k, k], 2),
                     v if self.v is None else torch.cat([self.v, v], 2))
        return self._new

    def after_attention(self, q):
        self.calls.append(("after_attention", tuple(q.shape), q.dtype))
        self.k, self.v = self._new

    @property
    def num_tokens(self):
        return 0 if self.k is None else self.k.shape[2]

    def nbytes(self):
        return 0

    def reset(self):
        self.k = self.v = None


def test_attention_with_caches_attends_over_stored_tokens_per_element():
    torch.manual_seed(4)
    attn = Attention(32, 2, qk_norm=True, rope=RotaryPositionEmbedding2D()).eval()
    past = [torch.randn(1, 2, 3, 16) for _ in range(2)], [torch.randn(1, 2, 3, 16) for _ in range(2)]
    caches = [RecordingCache(past[0][0], past[1][0]), RecordingCache()]  # element 1 starts fresh
    x = torch.randn(2, 5, 32)
    pos = patch_positions(2, 2, 1, 2)
    out = attn(x, pos, caches)

    q, k, v = attn.qkv(x).reshape(2, 5, 3, 2, 16).permute(2, 0, 3, 1, 4)
    q, k = attn.rope(attn.q_norm(q), pos), attn.rope(attn.k_norm(k), pos)
    K0, V0 = torch.cat([past[0][0], k[:1]], 2), torch.cat([past[1][0], v[:1]], 2)
    o0 = F.scaled_dot_product_attention(q[:1], K0, V0)
    o1 = F.scaled_dot_product_attention(q[1:], k[1:], v[1:])
    expected = attn.proj(torch.cat([o0, o1]).transpose(1, 2).reshape(2, 5, 32))
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)
    assert [c[0] for c in caches[0].calls] == ["update", "after_attention"]
    assert caches[0].calls[0][1] == (1, 2, 5, 16) and caches[0].num_tokens == 8
    assert caches[1].num_tokens == 5
    with pytest.raises(ValueError, match="caches"):
        attn(x, pos, caches[:1])


def test_attention_hands_cache_one_dtype_under_autocast():
    attn = Attention(32, 2, qk_norm=True, rope=RotaryPositionEmbedding2D())
    cache = RecordingCache()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        attn(torch.randn(1, 5, 32), patch_positions(2, 2, 1, 1), [cache])
    assert cache.calls[0][2:] == (torch.bfloat16, torch.bfloat16)
    assert cache.calls[1][2] == torch.bfloat16


def test_block_keys_and_optional_layerscale():
    keys = list(Block(16, 2, init_values=0.5, qk_norm=True).state_dict())
    assert keys == ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias",
                    "attn.q_norm.weight", "attn.q_norm.bias", "attn.k_norm.weight", "attn.k_norm.bias",
                    "attn.proj.weight", "attn.proj.bias", "ls1.gamma", "norm2.weight", "norm2.bias",
                    "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias", "ls2.gamma"]
    assert not any("gamma" in k or "q_norm" in k for k in Block(16, 2, init_values=None).state_dict())


def test_block_is_pre_norm_with_layerscale():
    torch.manual_seed(5)
    blk = Block(16, 2, init_values=0.5, norm_eps=1e-6).eval()
    x = torch.randn(2, 7, 16)
    y = x + 0.5 * blk.attn(blk.norm1(x))
    y = y + 0.5 * blk.mlp(blk.norm2(y))
    torch.testing.assert_close(blk(x), y, rtol=0, atol=1e-6)
    assert blk.norm1.eps == 1e-6


def test_equal_cache_lengths_run_as_one_attention_call(monkeypatch):
    # one thread: a multi-threaded GEMM may split a batch of 3 differently from a batch of 1 (last-bit
    # differences in the projections), and this test compares batched and separate runs bit for bit
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _one_attention_call(monkeypatch)
    finally:
        torch.set_num_threads(threads)


def _one_attention_call(monkeypatch):
    torch.manual_seed(5)
    attn = Attention(32, 2, qk_norm=True, rope=RotaryPositionEmbedding2D()).eval()
    past = [(torch.randn(1, 2, 6, 16), torch.randn(1, 2, 6, 16)) for _ in range(3)]
    x = torch.randn(3, 5, 32)
    pos = patch_positions(2, 2, 1, 3)
    # reference: each element on its own (one call each)
    separate = torch.cat([attn(x[b:b + 1], pos[b:b + 1], [RecordingCache(*past[b])]) for b in range(3)])
    calls = []
    sdpa = F.scaled_dot_product_attention

    def counting(*args, **kw):
        calls.append(args[1].shape)
        return sdpa(*args, **kw)

    monkeypatch.setattr(F, "scaled_dot_product_attention", counting)
    caches = [RecordingCache(*p) for p in past]
    out = attn(x, pos, caches)
    assert calls == [(3, 2, 11, 16)]  # the whole batch in one call
    assert torch.equal(out, separate)  # and the same numbers as separate runs
    calls.clear()
    ragged = [RecordingCache(*past[0]), RecordingCache(), RecordingCache(*past[2])]
    attn(x, pos, ragged)
    assert calls == [(3, 2, 11, 16)]  # unequal lengths: one padded, masked call
    assert [c.num_tokens for c in ragged] == [11, 5, 11]


def test_rope_tables_are_built_once_per_grid():
    from xstreamvggt.model.rope import GridPositions

    rope = RotaryPositionEmbedding2D(100.0)
    x = torch.randn(2, 2, 1 + 6, 8)
    grid = GridPositions(2, 3, 1)
    want = rope(x, patch_positions(2, 3, 1, 2))
    assert torch.equal(rope(x, grid), want)  # same numbers as from explicit positions
    assert torch.equal(rope(x * 2, grid), rope(x * 2, patch_positions(2, 3, 1, 2)))
    assert len(rope._tables) == 1  # one cached table for this grid, device and dtype
    rope(x.double(), grid)
    assert len(rope._tables) == 2  # float64 input rotates with float64 tables
