"""200+ frames through a small random-weight model: at every frame the measured cache bytes
equal the closed-form budget after that many frames and never exceed the session bound."""

from __future__ import annotations

import pytest
import torch

from xstreamvggt.cache import CacheConfig, cache_budget
from xstreamvggt.config import ModelConfig

FRAMES = 210
H, W = 28, 42  # 2 x 3 patches -> 11 tokens per frame


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # two threads on a shared 2-core box are many times slower than one
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def model():
    from xstreamvggt.model.streamvggt import build_model

    torch.manual_seed(0)
    return build_model(ModelConfig.preset("tiny"))


CONFIGS = [
    CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16),
    pytest.param(CacheConfig("xstream", 12, 16, kv_bits=4, group_size=16, quantize_camera=True),  # L_max < 2N
                 marks=pytest.mark.slow),
    pytest.param(CacheConfig("sliding", 50, kv_bits=2, group_size=32), marks=pytest.mark.slow),
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=16), marks=pytest.mark.slow),
    pytest.param(CacheConfig("random", 80, kv_bits=8, group_size=16, seed=3), marks=pytest.mark.slow),
    # exact special tokens (5 per 11-token frame) in the budget, bounded and growing; no value residual
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16, full_precision_special=True),
                 marks=pytest.mark.slow),
    pytest.param(CacheConfig("full", kv_bits=4, group_size=16, full_precision_special=True, quantize_camera=True),
                 marks=pytest.mark.slow),
    pytest.param(CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16, value_residual=False),
                 marks=pytest.mark.slow),
]


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.policy}-L{c.max_tokens}-b{c.kv_bits}"
                         + ("-cam" if c.quantize_camera else "") + ("-sp" if c.full_precision_special else "")
                         + ("" if c.value_residual else "-novr"))
def test_bytes_follow_budget_every_frame(model, cfg):
    from xstreamvggt.session import StreamingSession

    tpf = model.cfg.tokens_per_frame(H, W)
    bound = cache_budget(model.cfg, cfg, tpf, dtype_bytes=4).total_bytes if cfg.bounded else None
    s = StreamingSession(model, cfg)
    g = torch.Generator().manual_seed(1)
    frames = torch.rand(FRAMES, 3, H, W, generator=g)
    with torch.no_grad():
        for f in range(FRAMES):
            r = s.step(frames[f])
            exact = cache_budget(model.cfg, cfg, tpf, dtype_bytes=4, max_frames=f + 1).total_bytes
            assert r.cache_bytes == s.cache.nbytes()
            assert r.cache_bytes == exact, f"frame {f}: measured {r.cache_bytes} != formula {exact}"
            assert bound is None or r.cache_bytes <= bound
    if not cfg.bounded:
        return  # `full` grows: no bound to reach
    # once full, the session holds exactly what the server reserves
    assert r.cache_bytes == bound
    assert max(r.cache_len_global) <= max(cfg.max_tokens, 2 * tpf)
    for layer in s.cache.global_layers:
        st = layer.storage
        if hasattr(st, "requant_events"):
            assert st.requant_events <= st.tokens_stored  # the amortised re-quantization bound


def test_full_policy_grows_linearly(model):
    from xstreamvggt.session import StreamingSession

    cfg = CacheConfig("full", kv_bits=4, group_size=16)
    tpf = model.cfg.tokens_per_frame(H, W)
    with pytest.raises(ValueError, match="max_frames"):
        cache_budget(model.cfg, cfg, tpf)
    s = StreamingSession(model, cfg)
    with torch.no_grad():
        for f in range(40):
            r = s.step(torch.rand(3, H, W))
            assert r.cache_bytes == cache_budget(model.cfg, cfg, tpf, 4, max_frames=f + 1).total_bytes
    assert r.cache_len_global == [40 * tpf] * 4
    assert r.cache_len_camera == [160, 160]
