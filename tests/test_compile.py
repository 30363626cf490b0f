"""The compiled step stops compiling once every cache of a bucket is at its bound: after the
`steady_state_frames` warm-up, more frames run the graphs already built (0 recompiles, 0 graph
breaks), for INT4 and 16-bit bounded caches and for one and two sessions per batch. The backend is
`aot_eager` (dynamo + AOT autograd, no kernel generation), which guards and recompiles exactly as
inductor does, at a fraction of the compile time."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.config import ModelConfig

H, W = 28, 42     # 2 x 3 patches -> 11 tokens per frame
STEADY = 3        # frames checked after the warm-up


def _model():
    from xstreamvggt.model.streamvggt import build_model

    tiny = ModelConfig.preset("tiny")  # fewer DINO and camera-trunk blocks: faster compiles
    cfg = tiny.with_(dino=replace(tiny.dino, depth=1), camera_head=replace(tiny.camera_head, trunk_depth=1))
    torch.manual_seed(0)
    return build_model(cfg)


@pytest.mark.slow  # one compile is seconds; a bucket's warm-up compiles ~5 times
@pytest.mark.parametrize("bits,batch", [(4, 1), (16, 2)], ids=["int4-b1", "16bit-b2"])
def test_compiled_step_does_not_recompile_in_the_steady_state(bits, batch):
    from torch._dynamo.utils import counters

    from xstreamvggt.compile import compile_step, steady_state_frames

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=bits, group_size=16, pool_size=4)
    warm = steady_state_frames(model.cfg, cache, H, W)
    assert warm == 16 // 4 + 2  # the camera trunk (4 tokens a frame) fills last, not the global layers
    caches = [build_stream_cache(model.cfg, cache) for _ in range(batch)]
    images = torch.rand(warm + STEADY, batch, 3, H, W, generator=torch.Generator().manual_seed(0))
    torch._dynamo.reset()
    counters.clear()
    step = compile_step(model, backend="aot_eager")
    try:
        for i in range(warm):
            step(images[i], caches)
        warm_graphs = counters["stats"]["unique_graphs"]
        for i in range(warm, warm + STEADY):
            step(images[i], caches)
        assert counters["stats"]["unique_graphs"] == warm_graphs  # no recompile per frame
        assert sum(counters["graph_break"].values()) == 0, dict(counters["graph_break"])
        # the warm-up compiled at most one graph per frame (fill levels), nothing outside the step
        assert 1 <= warm_graphs <= warm
        # and the frames checked were the steady state: every layer of every cache at its bound,
        # max(L_max, 2 x tokens of one update): 22 for a global layer (11 a frame), 16 for the camera trunk
        for c in caches:
            assert c.global_lengths() == [22] * model.cfg.aggregator.depth
            assert [layer.num_tokens for layer in c.camera_layers] == [16]
            assert all(layer.prune_count >= 2 for layer in (*c.global_layers, *c.camera_layers))
        assert step.buckets[(batch, H, W)].frames == warm + STEADY
    finally:
        torch._dynamo.reset()


@pytest.mark.parametrize("bits", [4, 16])
def test_cache_buffers_are_marked_static_once(bits):
    """For CUDA graphs: every buffer of every layer (storage, workspace) gets a static address mark,
    once; buffers a later frame allocates (none for a bounded cache at its bound) would be marked then."""
    from xstreamvggt.compile import cache_buffers, mark_cache_buffers_static

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=bits, group_size=16, pool_size=4)
    caches = [build_stream_cache(model.cfg, cache) for _ in range(2)]
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        model.step(torch.rand(2, 3, H, W, generator=g), caches)
    found = cache_buffers(caches)
    layers = [layer for c in caches for layer in (*c.global_layers, *c.camera_layers)]
    arenas = [layer.storage.kcodes if bits < 16 else layer.storage.k for layer in caches[0].global_layers]
    assert all(any(t is a for t in found) for a in arenas)
    assert len(found) >= 2 * len(layers)  # at least K and V (or codes and scales) per layer
    assert mark_cache_buffers_static(caches) == len(found)
    assert all(getattr(t, "_dynamo_static_input_type", None) is not None for t in found)
    assert mark_cache_buffers_static(caches) == 0
