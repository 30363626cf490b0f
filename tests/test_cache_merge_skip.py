"""The packed storage skips its key-group merge pass when the previous update's group count, copied to the
host without a sync (`cache.lagged.LaggedCopy`), shows that no merge can be needed. Skipping must change
nothing: outputs and every cache tensor stay bit-identical to running the pass on every update."""

from __future__ import annotations

import pytest
import torch

from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.cache.batching import VMAP_MIN_BATCH
from xstreamvggt.cache.lagged import LaggedCopy
from xstreamvggt.cache.storage import PackedStorage

H, W = 28, 42  # 11 tokens per frame on the tiny model
FRAMES = 12

CONFIGS = {
    # G = 8 and L_max 30: the table runs nearly full, so some updates merge and some cannot need to
    "int4-merging": CacheConfig("xstream", 30, 16, kv_bits=4, group_size=8),
    # G = 16 and L_max 64: a few groups in a table of 9, never close to full
    "int4-roomy": CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16),
    "int2-exact-specials": CacheConfig("xstream", 24, 16, kv_bits=2, group_size=8, full_precision_special=True),
}


def test_lagged_copy_reads_only_the_tensor_it_published():
    lag = LaggedCopy()
    ctr = torch.tensor([5, 3, 0, 0])
    assert lag.read(ctr) is None  # nothing published yet
    lag.publish(ctr)
    seen = lag.read(ctr)
    assert seen is not None and seen.tolist() == [5, 3, 0, 0]
    assert lag.read(ctr.clone()) is None  # another tensor (a rebound attribute): no value
    lag.forget()
    assert lag.read(ctr) is None
    lag.publish(torch.zeros(2, device="meta"))  # no asynchronous copy on that device: never a value
    assert lag.read(ctr) is None


def _states(caches) -> list[dict]:
    return [c.storage.state_dict() for cache in caches for c in [*cache.global_layers, *cache.camera_layers]]


def _stream(model, cfg, streams, monkeypatch, always_merge):
    """Stream FRAMES frames through `streams` caches in one batch; returns the outputs, every cache's
    state after every frame and (merge passes run, packed updates)."""
    calls = {"merge": 0, "update": 0}
    run_merge, store = PackedStorage._merge_to_fit, PackedStorage._store

    def counting_merge(self, f):
        calls["merge"] += 1
        return run_merge(self, f)

    def counting_store(self, *args):
        calls["update"] += 1
        return store(self, *args)

    outs, states = [], []
    with monkeypatch.context() as m:
        m.setattr(PackedStorage, "_merge_to_fit", counting_merge)
        m.setattr(PackedStorage, "_store", counting_store)
        if always_merge:
            m.setattr(PackedStorage, "_may_need_merge", lambda self: True)
        g = torch.Generator().manual_seed(1)
        caches = [build_stream_cache(model.cfg, cfg) for _ in range(streams)]
        with torch.no_grad():
            for _ in range(FRAMES):
                outs.append(model.step(torch.rand(streams, 3, H, W, generator=g), caches))
                states.append(_states(caches))
    return outs, states, caches, calls


@pytest.mark.parametrize("streams", [1, VMAP_MIN_BATCH])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_skipping_the_merge_pass_changes_nothing(model, monkeypatch, name, streams):
    want, want_states, _, every = _stream(model, CONFIGS[name], streams, monkeypatch, always_merge=True)
    got, got_states, got_caches, calls = _stream(model, CONFIGS[name], streams, monkeypatch, always_merge=False)
    for t in range(FRAMES):
        for key, value in vars(got[t]).items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, getattr(want[t], key)), (t, key)
        # every tensor of every cache after every frame (unused table entries included)
        for sa, sb in zip(got_states[t], want_states[t], strict=True):
            for key in sa:
                same = torch.equal(sa[key], sb[key]) if isinstance(sa[key], torch.Tensor) else sa[key] == sb[key]
                assert same, (t, key)
    # the first update of a layer has no copy yet, so the pass runs there; later ones skip where they can
    assert every["merge"] > 0 and calls["merge"] < every["merge"]
    if name == "int4-merging":
        assert calls["merge"] > every["merge"] // 4  # a nearly full table still runs the pass where it may merge
        assert max(c.storage.requant_events for c in got_caches[0].global_layers) > 0
    if name == "int4-roomy" and streams == 1:
        packed_layers = calls["update"] // FRAMES
        assert calls["merge"] <= 2 * packed_layers  # a layer's first updates only (before it has groups)


def test_restored_or_untracked_counters_run_the_pass(model):
    cfg = CONFIGS["int4-roomy"]
    caches = build_stream_cache(model.cfg, cfg)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for _ in range(3):
            model.step(torch.rand(1, 3, H, W, generator=g), [caches])
    st = caches.global_layers[0].storage
    assert isinstance(st, PackedStorage)
    st._n = 11
    assert not st._may_need_merge()  # the copy of the last update's counters says the table has room
    st.load_state_dict(st.state_dict())  # a restored snapshot: its counters were never copied here
    assert st._may_need_merge()
    st._publish_counters()
    assert not st._may_need_merge()
    st.ctr = st.ctr.clone()  # any rebinding of the counters (a compiled step) invalidates the copy
    assert st._may_need_merge()
