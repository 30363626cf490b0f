"""Storages on their own: what attention reads, what is stored, re-quantization, memory."""

from __future__ import annotations

import pytest
import torch

from xstreamvggt.cache import CacheConfig, build_stream_cache, quant
from xstreamvggt.cache.layer import PolicyCache
from xstreamvggt.cache.policy import FullPolicy, RandomPolicy, XStreamPolicy
from xstreamvggt.cache.sizing import max_key_groups, packed_parts
from xstreamvggt.cache.storage import DenseStorage, PackedStorage, Workspace
from xstreamvggt.config import ModelConfig

H, D = 2, 64


def kv(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, H, n, D, generator=g), torch.randn(1, H, n, D, generator=g)


def packed(bits=4, group=16, policy=None, **kw):
    ws = Workspace("cpu", torch.float32)
    return PolicyCache(policy or FullPolicy(), PackedStorage("cpu", torch.float32, bits, group, ws, **kw)), ws


def test_dense_window_and_prune():
    c = PolicyCache(XStreamPolicy(8, pool_size=2), DenseStorage("cpu", torch.float32))
    k0, v0 = kv(4, 0)
    K, V = c.update(k0, v0)
    assert torch.equal(K, k0) and torch.equal(V, v0)
    c.after_attention(k0)
    k1, v1 = kv(4, 1)
    K, _ = c.update(k1, v1)
    assert torch.equal(K, torch.cat([k0, k1], 2))
    c.after_attention(k1)
    k2, v2 = kv(4, 2)
    K, V = c.update(k2, v2)
    assert K.shape[2] == 12
    c.after_attention(k2)
    assert c.num_tokens == 8 and c.last_prune.total == 12
    K, V = c.update(*kv(4, 3))
    assert torch.equal(K[:, :, :4], k0) and torch.equal(K[:, :, 4:8], k2)


@pytest.mark.parametrize("value_residual", [False, True])
def test_packed_window_matches_independent_quantization(value_residual):
    c, _ = packed(bits=4, group=16, value_residual=value_residual)
    k0, v0 = kv(40, 0)  # 2 full key groups + 8 residual tokens
    K, V = c.update(k0, v0)
    assert torch.equal(K, k0) and torch.equal(V, v0)  # the current frame at full precision
    c.after_attention(k0)
    k1, v1 = kv(40, 1)
    K, V = c.update(k1, v1)
    for g in range(2):
        blk = k0[0, :, 16 * g:16 * g + 16]
        codes, s, z = quant.quantize(blk, 4, dim=1)
        assert torch.equal(K[0, :, 16 * g:16 * g + 16], quant.dequantize(codes, s, z, torch.float32))
    assert torch.equal(K[0, :, 32:40], k0[0, :, 32:40])  # residual: full precision
    codes, s, z = quant.quantize(v0[0].reshape(H, 40, 4, 16), 4, dim=-1)
    deq = quant.dequantize(codes, s, z, torch.float32).reshape(H, 40, D)
    if value_residual:  # the residual tokens' values stay exact too (KIVI); the others are quantized
        assert torch.equal(V[0, :, :32], deq[:, :32]) and torch.equal(V[0, :, 32:40], v0[0, :, 32:40])
    else:
        assert torch.equal(V[0, :, :40], deq)
    assert torch.equal(K[:, :, 40:], k1) and torch.equal(V[:, :, 40:], v1)
    c.after_attention(k1)
    st = c.storage
    assert st.groups == [16] * 5 and st.nres == 0 and st.requant_events == 0


@pytest.mark.parametrize("bits,tol", [(2, 0.9), (4, 0.2), (8, 0.012)])
def test_packed_error_shrinks_with_bits(bits, tol):
    c, _ = packed(bits=bits, group=16)
    k0, v0 = kv(64, 0)
    c.update(k0, v0)
    c.after_attention(k0)
    K, V = c.update(*kv(1, 1))
    rel = (K[:, :, :64] - k0).abs().max() / k0.abs().max()
    relv = (V[:, :, :64] - v0).abs().max() / v0.abs().max()
    assert rel < tol and relv < tol


def test_eviction_does_not_requantize():
    """A stored token reads back bit-identical frame after frame while it is not merged."""
    c, _ = packed(bits=4, group=16, policy=RandomPolicy(60, seed=0))
    ids: list[int] = []
    readback: dict[int, torch.Tensor] = {}
    checked = 0
    for f in range(30):
        k, v = kv(20, f)
        events = c.storage.requant_events
        nq = c.storage.num_quantized  # the rest is the full-precision residual, quantized later
        K, _ = c.update(k, v)
        for i, tok in enumerate(ids[:nq]):
            if tok in readback and events == c.storage.requant_events:
                assert torch.equal(K[0, :, i], readback[tok]), f"token {tok} changed at frame {f}"
                checked += 1
            readback[tok] = K[0, :, i].clone()
        window = ids + list(range(20 * f, 20 * f + 20))
        before = c.prune_count
        c.after_attention(k)
        ids = [window[i] for i in c.last_prune.kept.tolist()] if c.prune_count > before else window
        if c.storage.requant_events != events:
            readback.clear()  # a merge re-quantized some tokens: start over
    assert checked > 500


def test_clamped_zero_saturates_one_signed_groups():
    x = torch.tensor([[2.0], [2.5], [3.0]])
    c, s, z = quant.quantize(x, 4, dim=0, clamp_zero=True)
    assert torch.allclose(quant.dequantize(c, s, z, torch.float32), torch.ones_like(x), atol=1e-3)
    c, s, z = quant.quantize(x, 4, dim=0)  # the storage's float16 zero point
    assert torch.allclose(quant.dequantize(c, s, z, torch.float32), x, atol=float(s))


def run_pattern(c, frames, n, seed=0):
    """Stream `frames` updates of n tokens; returns (window keys, original keys) per token id."""
    originals = {}
    ids: list[int] = []
    nxt = 0
    for f in range(frames):
        k, v = kv(n, seed + f)
        K, _ = c.update(k, v)
        for j, tok in enumerate(ids):
            assert K.shape[2] == len(ids) + n
        new_ids = list(range(nxt, nxt + n))
        for j, tok in enumerate(new_ids):
            originals[tok] = k[0, :, j].clone()
        nxt += n
        window_ids = ids + new_ids
        last = c.prune_count
        c.after_attention(k)
        if c.prune_count > last:
            ids = [window_ids[i] for i in c.last_prune.kept.tolist()]
        else:
            ids = window_ids
    return ids, originals


def test_survivors_unchanged_by_eviction_and_bounded_merges():
    torch.manual_seed(0)
    c, _ = packed(bits=4, group=16, policy=RandomPolicy(100, seed=0))
    ids, originals = run_pattern(c, 40, 20)
    st = c.storage
    # read back each survivor and compare with its original within the quantization error
    K, _ = c.update(*kv(20, 999))
    err = max(float((K[0, :, i] - originals[t]).abs().max()) for i, t in enumerate(ids))
    assert err < 0.5  # 4-bit steps of 16 Gaussian samples are ~0.25
    assert len(st.groups) <= max_key_groups(st.cap, 16)
    assert st.requant_events <= st.tokens_stored  # amortised bound
    assert all(s <= 16 for s in st.groups) and sum(st.groups) == st.num_quantized
    c.after_attention(K[:, :, -20:])


def test_nbytes_is_the_tensors_and_matches_sizing():
    c, ws = packed(bits=4, group=16)
    for f in range(3):
        k, v = kv(40, f)
        c.update(k, v)
        c.after_attention(k)
    st = c.storage
    parts = packed_parts(H, D, st.cap, 4, 16, 4, value_residual=True)
    assert c.nbytes() == sum(parts.values())
    assert parts["value_residual"] == parts["key_residual"] == H * 15 * D * 4
    assert parts["key_codes"] == H * 120 * D // 2
    assert ws.nbytes() == 2 * H * 120 * D * 4  # last window: 80 stored + 40 new


def test_workspace_is_reused_not_reallocated():
    cfg = CacheConfig("xstream", 100, 16, kv_bits=4, group_size=16)
    sc = build_stream_cache(ModelConfig.preset("tiny"), cfg)
    ptrs = set()
    for f in range(8):
        for layer in sc.global_layers:
            k, v = kv(40, f)
            K, V = layer.update(k, v)
            if f >= 3:  # windows of 40, 80, 120, then 140 rows for good
                ptrs.add(K.data_ptr())
            layer.after_attention(k)
    assert sc.workspace.nbytes() == 2 * H * 140 * D * 4
    assert len(ptrs) == 1  # one buffer, shared by every layer, reused every frame


def test_workspace_lease_catches_interleaving():
    cfg = CacheConfig("xstream", 100, 16, kv_bits=4, group_size=16)
    sc = build_stream_cache(ModelConfig.preset("tiny"), cfg)
    k, v = kv(40, 0)
    sc.global_layers[0].update(k, v)
    with pytest.raises(RuntimeError, match="workspace"):
        sc.global_layers[1].update(k, v)


def test_protocol_errors():
    c = PolicyCache(FullPolicy(), DenseStorage("cpu", torch.float32))
    with pytest.raises(RuntimeError):
        c.after_attention(torch.zeros(1, H, 1, D))
    k, v = kv(3, 0)
    c.update(k, v)
    with pytest.raises(RuntimeError):
        c.update(k, v)
    with pytest.raises(ValueError):
        PolicyCache(FullPolicy(), DenseStorage("cpu", torch.float32)).update(k[0], v[0])


def test_reset_frees_everything():
    cfg = CacheConfig("xstream", 100, 16, kv_bits=4, group_size=16)
    sc = build_stream_cache(ModelConfig.preset("tiny"), cfg)
    for layer in sc.global_layers:
        k, v = kv(40, 0)
        layer.update(k, v)
        layer.after_attention(k)
    assert sc.nbytes() > 0
    sc.reset()
    assert sc.nbytes() == 0 and sc.global_lengths() == [0] * 4


def test_config_validation():
    with pytest.raises(ValueError):
        CacheConfig(kv_bits=3)
    with pytest.raises(ValueError):
        CacheConfig(kv_bits=16, fake_quant=True)
    with pytest.raises(ValueError):
        build_stream_cache(ModelConfig.preset("tiny"), CacheConfig(kv_bits=4, group_size=48))


def test_special_tokens_are_stored_exactly_and_counted():
    """The first `num_special` tokens of each update (a frame's camera + registers) read back
    bit-identical to the unquantized K/V frame after frame, through pruning and key-group merges;
    frame 0's and the newest frame's always have a slot; the bytes are the sizing formula's."""
    n, ns, G = 11, 5, 8  # frames smaller than two groups: merges happen
    c, ws = packed(bits=4, group=G, policy=RandomPolicy(40, seed=1), num_special=ns)
    st = c.storage
    orig: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    ids: list[int] = []
    checked, overflowed = 0, False
    for f in range(40):
        k, v = kv(n, 100 + f)
        K, V = c.update(k, v)
        if ids:
            flags = st.spflag[:len(ids)].tolist()
            specials = [i for i, tok in enumerate(ids) if tok % n < ns]
            assert all(ids[i] % n < ns for i, fl in enumerate(flags) if fl), "a flagged slot is not a special"
            overflowed |= len(specials) > st.spcap
            assert all(flags[i] for i in specials[:ns]) and all(flags[i] for i in specials[-ns:])
            if not overflowed:
                assert all(flags[i] for i in specials)
            for i, fl in enumerate(flags):
                if fl:
                    ko, vo = orig[ids[i]]
                    assert torch.equal(K[0, :, i], ko) and torch.equal(V[0, :, i], vo), f"token {ids[i]} frame {f}"
                    checked += 1
        for j in range(n):
            orig[f * n + j] = (k[0, :, j].clone(), v[0, :, j].clone())
        window = ids + list(range(f * n, f * n + n))
        before = c.prune_count
        c.after_attention(k)
        ids = [window[i] for i in c.last_prune.kept.tolist()] if c.prune_count > before else window
    assert checked > 400 and st.requant_events > 0  # merges happened beside the exact specials
    assert st.spcap == ns * 4  # ceil(40 / 11) frames' worth
    parts = packed_parts(H, D, st.cap, 4, G, 4, tokens_per_update=n, num_special=ns, value_residual=True)
    assert parts["special_kv"] == 2 * H * st.spcap * D * 4 and parts["special_index"] == st.cap
    assert c.nbytes() == sum(parts.values())


def test_special_tokens_stay_out_of_their_key_group_range():
    """An outlier special token does not widen the quantization range of the patch keys beside it."""
    n, ns = 16, 5
    k, v = kv(n, 7)
    k[0, :, :ns] = 1000.0  # outlier camera/register keys
    errs = {}
    for exact in (0, ns):
        c, _ = packed(bits=4, group=16, num_special=exact)
        c.update(k, v)
        c.after_attention(k)  # one full key group of 16: quantized now
        K, V = c.update(*kv(n, 8))
        errs[exact] = float((K[0, :, ns:n] - k[0, :, ns:n]).abs().max())
        if exact:
            assert torch.equal(K[0, :, :ns], k[0, :, :ns]) and torch.equal(V[0, :, :ns], v[0, :, :ns])
        c.after_attention(K[:, :, -n:])
    assert errs[ns] < 0.5 and errs[0] > 2  # without: a step of ~67, the patch keys all decode to ~0
