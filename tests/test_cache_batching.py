"""Running one layer's caches of several streams as one batched pass (`cache.batching`: windows, policy
selection, commits) gives exactly what running them one by one gives: outputs and every cache tensor, bit
for bit, through prunes, key-group merges and full-precision special tokens."""

from __future__ import annotations

import contextlib

import pytest
import torch

from xstreamvggt.cache import CacheConfig, LayerCache, PolicyCache, build_stream_cache, storage as storage_module
from xstreamvggt.cache.batching import VMAP_MIN_BATCH, batched_update

H, W = 28, 42  # 2 x 3 patches -> 11 tokens per frame: L_max 24 or 30 prunes from frame 2 on
FRAMES = 9
B = VMAP_MIN_BATCH  # streams per batch in the batched tests: the fewest that take the vmapped pass

CONFIGS = {
    # G = 8 with 11 tokens a frame: key groups shrink under pruning and merge (first at frame 7)
    "int4-merging": CacheConfig("xstream", 30, 16, kv_bits=4, group_size=8),
    "int4-exact-specials": CacheConfig("xstream", 24, 16, kv_bits=4, group_size=16, full_precision_special=True),
    "int2-no-value-residual": CacheConfig("xstream", 24, 16, kv_bits=2, group_size=8, value_residual=False),
    "int8-sliding-camera": CacheConfig("sliding", 30, 16, kv_bits=8, group_size=16, quantize_camera=True),
}


@contextlib.contextmanager
def _no_vmap_fallback():
    """vmap's per-sample fallback (an op with no batching rule) would loop over the streams: make it an
    error, so the batched pass provably dispatches each op once."""
    torch._C._functorch._set_vmap_fallback_enabled(False)
    try:
        yield
    finally:
        torch._C._functorch._set_vmap_fallback_enabled(True)


def _spy(monkeypatch, name: str) -> list[int]:
    """Record the batch size of every call of `storage.<name>` (batched_update or batched_read)."""
    sizes: list[int] = []
    real = getattr(storage_module, name)

    def spy(objs, *args):
        sizes.append(len(objs))
        return real(objs, *args)

    monkeypatch.setattr(storage_module, name, spy)
    return sizes


def _frames(streams: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(streams, 3, H, W, generator=g) for _ in range(FRAMES)]


def _assert_same_caches(a, b) -> None:
    for la, lb in zip([*a.global_layers, *a.camera_layers], [*b.global_layers, *b.camera_layers], strict=True):
        sa, sb = la.storage.state_dict(), lb.storage.state_dict()
        assert sa.keys() == sb.keys()
        for key in sa:
            if isinstance(sa[key], torch.Tensor):
                assert torch.equal(sa[key], sb[key]), key
            else:
                assert sa[key] == sb[key], key
        assert la.prune_count == lb.prune_count
        assert (la.last_prune is None) == (lb.last_prune is None)
        if la.last_prune is not None:  # the policies chose the same rows
            assert la.last_prune.total == lb.last_prune.total and torch.equal(la.last_prune.kept, lb.last_prune.kept)


def _one_by_one(monkeypatch) -> None:
    """Make every layer cache of a batch update, select and commit one stream at a time (the interface's
    default loops: what the model did before caches were batched)."""
    for name in ("update_batch", "after_attention_batch"):
        monkeypatch.setattr(PolicyCache, name, classmethod(getattr(LayerCache, name).__func__))


def _run(model, cfg, frames, streams: int, batched: bool, monkeypatch, start: int = 0):
    """Stream `frames` through `streams` caches in one batch; stream `streams - 1` starts `start` frames
    ahead (alone). Returns the caches, the outputs, the sizes of the commits (1: a stream on its own) and
    of the batched window reads."""
    caches = [build_stream_cache(model.cfg, cfg) for _ in range(streams)]
    with torch.no_grad():
        for x in frames[:start]:
            model.step(x[-1:], caches[-1:])
    with monkeypatch.context() as m:
        if not batched:
            _one_by_one(m)
        sizes, reads = _spy(m, "batched_update"), _spy(m, "batched_read")
        commit = storage_module.PackedStorage.commit
        m.setattr(storage_module.PackedStorage, "commit", lambda self, keep: (sizes.append(1), commit(self, keep)))
        with torch.no_grad(), _no_vmap_fallback():
            outs = [model.step(x, caches) for x in frames[start:]]
    return caches, outs, sizes, reads


@pytest.mark.parametrize("name", list(CONFIGS))
def test_batched_commits_equal_one_stream_at_a_time(model, monkeypatch, name):
    cfg, frames = CONFIGS[name], _frames(B)
    want_caches, want, none, no_reads = _run(model, cfg, frames, B, False, monkeypatch)
    got_caches, got, sizes, reads = _run(model, cfg, frames, B, True, monkeypatch)
    # every packed layer update of every frame (the first included) committed the B streams in one pass
    assert set(none) == {1} and set(sizes) == {B} and B * len(sizes) == len(none)
    # and read their windows in one pass, but for each layer's first update (it allocates the arenas)
    packed = sum(isinstance(c.storage, storage_module.PackedStorage)
                 for c in [*got_caches[0].global_layers, *got_caches[0].camera_layers])
    assert no_reads == [] and set(reads) == {B} and len(reads) == len(sizes) - packed
    for t in range(FRAMES):
        for key, value in vars(got[t]).items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, getattr(want[t], key)), (t, key)
    for a, b in zip(got_caches, want_caches, strict=True):
        _assert_same_caches(a, b)
    if name == "int4-merging":
        assert max(c.storage.requant_events for c in got_caches[0].global_layers) > 0  # merges did run


def test_streams_at_different_frames_commit_in_matching_groups(model, monkeypatch):
    """B streams in step and one a frame ahead: while its cache is longer, the B commit together and the
    last alone; once all are pruned to L_max (same shapes), all B + 1 commit together."""
    cfg, frames = CONFIGS["int4-merging"], _frames(B + 1, seed=1)[:5]
    want_caches, want, _, _ = _run(model, cfg, frames, B + 1, False, monkeypatch, start=1)
    got_caches, got, sizes, reads = _run(model, cfg, frames, B + 1, True, monkeypatch, start=1)
    assert sizes[:2] == [B, 1] and sizes[-1] == B + 1
    assert reads[-1] == B + 1  # windows are read together only when the whole batch matches
    for t in range(len(got)):
        assert torch.equal(got[t].world_points, want[t].world_points)
    for a, b in zip(got_caches, want_caches, strict=True):
        _assert_same_caches(a, b)


def test_fewer_streams_than_the_vmap_threshold_run_one_by_one(model, monkeypatch):
    """Below `VMAP_MIN_BATCH` streams the plain per-stream passes are cheaper: no vmapped pass runs (the
    policies still select as one batch), and the result is the same."""
    cfg, frames = CONFIGS["int4-merging"], _frames(B - 1, seed=3)[:5]
    want_caches, want, _, _ = _run(model, cfg, frames, B - 1, False, monkeypatch)
    got_caches, got, sizes, reads = _run(model, cfg, frames, B - 1, True, monkeypatch)
    assert set(sizes) == {1} and reads == []
    for a, b in zip(got_caches, want_caches, strict=True):
        _assert_same_caches(a, b)


def test_batched_update_keeps_each_objects_own_tensors():
    class Box:
        def __init__(self, x):
            self.x = x

    boxes = [Box(torch.tensor([1.0, 2.0])), Box(torch.tensor([3.0, 4.0]))]
    before = [b.x.data_ptr() for b in boxes]

    def add(box, y):
        box.x = box.x + y  # rebinds: the result is copied back into the object's own tensor

    batched_update(boxes, ["x"], add, [torch.tensor([[10.0, 10.0], [20.0, 20.0]])])
    assert [b.x.tolist() for b in boxes] == [[11.0, 12.0], [23.0, 24.0]]
    assert [b.x.data_ptr() for b in boxes] == before

    def grow(box):
        box.x = torch.cat([box.x, box.x])

    with pytest.raises(RuntimeError, match="changed x from"):
        batched_update(boxes, ["x"], grow, [])


def test_batched_update_copies_back_one_dtype_per_call(monkeypatch):
    """The copies back into each object's own tensors go one multi-tensor copy per dtype (CUDA's takes its
    fast route, a few kernels for the whole list, only for lists of one dtype), and every tensor is
    written."""
    class Box:
        def __init__(self, i):
            self.codes = torch.full((3,), i, dtype=torch.uint8)
            self.scale = torch.full((2,), float(i), dtype=torch.float16)
            self.count = torch.tensor([i])

    def bump(box):
        box.codes, box.scale, box.count = box.codes + 1, box.scale * 2, box.count + 10

    boxes = [Box(i) for i in range(4)]
    own = [(b.codes, b.scale, b.count) for b in boxes]
    calls = []
    real = torch._foreach_copy_
    monkeypatch.setattr(torch, "_foreach_copy_", lambda dst, src: (calls.append((dst, src)), real(dst, src)))
    batched_update(boxes, ["codes", "scale", "count"], bump, [])
    assert sorted(str(dst[0].dtype) for dst, _ in calls) == ["torch.float16", "torch.int64", "torch.uint8"]
    for dst, src in calls:
        assert len(dst) == 4 and {t.dtype for t in dst} == {t.dtype for t in src} == {dst[0].dtype}
    for i, (b, mine) in enumerate(zip(boxes, own, strict=True)):
        assert all(a is c for a, c in zip((b.codes, b.scale, b.count), mine, strict=True))
        assert b.codes.tolist() == [i + 1] * 3 and b.scale.tolist() == [2.0 * i] * 2 and b.count.item() == i + 10


def test_batched_cache_steps_under_bfloat16_autocast_equal_one_by_one(monkeypatch):
    """A bfloat16 model runs its aggregator under autocast: the batched pass (which stacks float16 scales,
    refused under autocast) turns autocast off for the cache code and gives the same bits."""
    from xstreamvggt.session import StreamingSession, step_sessions
    from xstreamvggt.weights import ModelSource

    model = ModelSource(random_preset="tiny").load("cpu", dtype="bfloat16")
    cfg, frames = CONFIGS["int4-merging"], _frames(B, seed=2)[:5]
    runs = []
    for batched in (False, True):
        with monkeypatch.context() as m:
            if not batched:
                _one_by_one(m)
            reads = _spy(m, "batched_read")
            sessions = [StreamingSession(model, cfg) for _ in range(B)]
            results = [step_sessions(model, sessions, list(x))
                       for x in frames]
            runs.append((sessions, results, reads))
    (want_s, want, none), (got_s, got, reads) = runs
    assert none == [] and reads and set(reads) == {B}
    for a, b in zip(got, want, strict=True):
        for ra, rb in zip(a, b, strict=True):
            for key in ("depth", "world_points", "pose_enc"):
                assert (getattr(ra, key) == getattr(rb, key)).all(), key
    for a, b in zip(got_s, want_s, strict=True):
        _assert_same_caches(a.cache, b.cache)
