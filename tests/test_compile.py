"""The compiled step stops compiling once every cache of a bucket is at its bound: after the
`steady_state_frames` warm-up, more frames run the graphs already built (0 recompiles, 0 graph
breaks), for INT4 and 16-bit bounded caches and for one and two sessions per batch. The backend is
`aot_eager` (dynamo + AOT autograd, no kernel generation), which guards and recompiles exactly as
inductor does, at a fraction of the compile time."""

from __future__ import annotations

import functools
from dataclasses import fields, replace

import pytest
import torch

from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.config import ModelConfig
from xstreamvggt.model.streamvggt import stream_step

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


@pytest.mark.slow  # about 5 graphs traced
@pytest.mark.parametrize("bits", [4, 16])
def test_a_batch_of_growing_caches_does_not_recompile_every_frame(bits):
    """While a bounded cache still fills (the camera trunk's, 4 tokens a frame, long after the global layers
    pruned: 514 frames at the 1B model's L_max 2048), its length changes every frame. Dynamo makes it a
    symbol after one recompile; grouping a batch's caches by a key that holds it must not hash it, which
    would specialize it again and recompile the step on every frame until the cache is full."""
    from torch._dynamo.utils import counters

    from xstreamvggt.compile import compile_step

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=40, kv_bits=bits, group_size=16, pool_size=4)
    caches = [build_stream_cache(model.cfg, cache) for _ in range(2)]
    g = torch.Generator().manual_seed(0)
    torch._dynamo.reset()
    counters.clear()
    step = compile_step(model, backend="aot_eager")
    try:
        graphs, camera = [], []
        for _ in range(10):
            step(torch.rand(2, 3, H, W, generator=g), caches)
            graphs.append(counters["stats"]["unique_graphs"])
            camera.append(caches[0].camera_lengths()[0])
        # frames 4-9: the global layers steady (pruned twice), the camera trunk growing 20 -> 40 tokens
        assert all(layer.prune_count >= 2 for layer in caches[0].global_layers)
        assert camera[4:] == [20, 24, 28, 32, 36, 40]
        assert graphs[9] == graphs[4], graphs
        assert sum(counters["graph_break"].values()) == 0, dict(counters["graph_break"])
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


@pytest.mark.slow  # a bucket's warm-up traces ~4 graphs
@pytest.mark.parametrize("bits,batch", [(4, 2), (16, 1), (4, 4)], ids=["int4-b2-vmapped", "16bit-b1", "int4-b4-vmapped"])
def test_steady_state_graph_is_fit_for_cuda_graphs(bits, batch):
    """What CUDA graphs (mode "reduce-overhead") need from the steady state, checked on the CPU in the graph
    dynamo hands its backend:

    - its int inputs keep their values from frame to frame: cudagraph trees record one graph per distinct
      tuple of int inputs, so a count that changes every frame (frames seen, prunes, tokens stored) among
      them would record a new CUDA graph every frame;
    - the step changes the caches in place: every tensor they hold is the same object at the same address
      afterwards (a tensor rebound to a graph output would be overwritten by the next replay);
    - the host counters it no longer touches still count, as in eager mode;
    - no node of its AOT forward graph is one inductor would refuse to capture (cudagraph-unsafe ops,
      data-dependent sizes).
    """
    from torch._functorch.aot_autograd import aot_module_simplified
    from torch._inductor.utils import get_first_incompatible_cudagraph_node

    from xstreamvggt.compile import cache_buffers, compile_step, steady_state_frames

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=bits, group_size=16, pool_size=4)
    warm = steady_state_frames(model.cfg, cache, H, W)
    compiled = [build_stream_cache(model.cfg, cache) for _ in range(batch)]
    eager = [build_stream_cache(model.cfg, cache) for _ in range(batch)]
    images = torch.rand(warm + STEADY, batch, 3, H, W, generator=torch.Generator().manual_seed(0))
    graphs: list = []
    calls: list[tuple[int, tuple[int, ...]]] = []  # (graph, its int inputs) per call

    unsafe: list = []  # per AOT forward graph: its first node CUDA graphs cannot capture, or None

    def fw_compiler(fx, inputs):
        unsafe.append(get_first_incompatible_cudagraph_node(fx))
        return fx

    def recording_backend(gm, example_inputs):
        graph = len(graphs)
        graphs.append(gm)
        compiled = aot_module_simplified(gm, example_inputs, fw_compiler=fw_compiler)

        def run(*args):
            calls.append((graph, tuple(a for a in args if isinstance(a, int))))
            return compiled(*args)
        return run

    def held(caches):
        return {id(t): t.data_ptr() for t in cache_buffers(caches)}

    torch._dynamo.reset()
    step = compile_step(model, backend=recording_backend)
    try:
        for i in range(warm):
            step(images[i], compiled)
            model.step(images[i], eager)
        before, steady = held(compiled), len(calls)
        for i in range(warm, warm + STEADY):
            step(images[i], compiled)
            model.step(images[i], eager)
            assert held(compiled) == before  # nothing rebound or reallocated
        frames = calls[steady:]
        assert len(frames) == STEADY and len({g for g, _ in frames}) == 1  # one graph, no break
        assert len({ints for _, ints in frames}) == 1, frames  # one int key: one CUDA graph recording
        assert frames[0][1], "the graph has int inputs (token counts): the check above checks something"
        assert len(unsafe) == len(graphs) and unsafe[-1] is None, unsafe
        for c, e in zip(compiled, eager, strict=True):
            assert c.frames_seen == e.frames_seen == warm + STEADY
            for lc, le in zip((*c.global_layers, *c.camera_layers), (*e.global_layers, *e.camera_layers),
                              strict=True):
                assert lc.prune_count == le.prune_count >= STEADY
                assert getattr(lc.storage, "tokens_stored", 0) == getattr(le.storage, "tokens_stored", 0)
        if bits == 4:
            assert compiled[0].global_layers[0].storage.tokens_stored == (warm + STEADY) * 11
    finally:
        torch._dynamo.reset()


def _steady_snapshot():
    """The test model, a snapshot of one INT4 session streamed to its steady state (8 frames), and the
    generator that made its frames (for the test's own)."""
    from xstreamvggt.session import StreamingSession
    from xstreamvggt.snapshot import snapshot

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    g = torch.Generator().manual_seed(0)
    seed = StreamingSession(model, cache)
    for _ in range(8):
        seed.step(torch.rand(3, H, W, generator=g))
    blob = snapshot(seed)
    seed.close()
    return model, blob, g


def _state(cache):
    """Every state tensor and count of a stream cache and its last prunes, for comparing two of them."""
    out = [cache.frames_seen]
    for layer in (*cache.global_layers, *cache.camera_layers):
        out += [layer.prune_count, getattr(layer.storage, "tokens_stored", None)]
        out += [None, None] if layer.last_prune is None else [layer.last_prune.total, layer.last_prune.kept]
        out += [getattr(layer.storage, name) for name in type(layer.storage).STATE]
    return out


def _call_counting_backend(calls: list[int]):
    """A torch.compile backend that runs each graph as traced and counts its runs: `calls[i]` for graph i."""
    def backend(gm, example_inputs):
        graph = len(calls)
        calls.append(0)

        def run(*args):
            calls[graph] += 1
            return gm.forward(*args)
        return run
    return backend


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y


@pytest.mark.slow  # two graphs traced (the slots' and the fill path's)
def test_graph_slots_replay_the_same_tensors_whichever_sessions_form_the_batch():
    """The CUDA-graph path (`graph_slots`, on by default in mode "reduce-overhead"; checked on the CPU with
    graph_slots=False): three steady INT4 sessions stream in batches of two that change every frame. Every
    batch runs the one graph on the same tensors (the bucket's 2 slots, whatever the pair), so a CUDA graph
    would replay without recording again; outputs, cache state and counts are exactly eager's. A batch with
    a session still filling takes the path without slots, also exactly eager."""
    from xstreamvggt.compile import compile_step, steady_state_frames

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    warm = steady_state_frames(model.cfg, cache, H, W)
    mine = [build_stream_cache(model.cfg, cache) for _ in range(4)]
    ref = [build_stream_cache(model.cfg, cache) for _ in range(4)]
    g = torch.Generator().manual_seed(0)
    for _ in range(warm):  # sessions 0-2 to the steady state (eagerly), session 3 stays new
        frames = torch.rand(3, 3, H, W, generator=g)
        model.step(frames, mine[:3])
        model.step(frames, ref[:3])
    assert all(c.steady for c in mine[:3]) and not mine[3].steady

    graphs: list = []
    calls: list[tuple[int, tuple[int, ...], tuple[int, ...]]] = []  # (graph, int inputs, tensor addresses)

    def recording_backend(gm, example_inputs):
        graph = len(graphs)
        graphs.append(gm)

        def run(*args):
            frame = [a for a in args if isinstance(a, torch.Tensor) and a.shape == (2, 3, H, W)]
            calls.append((graph, tuple(a for a in args if isinstance(a, int)),
                          tuple(a.data_ptr() for a in args if isinstance(a, torch.Tensor) and a is not frame[0])))
            return gm.forward(*args)
        return run

    torch._dynamo.reset()
    step = compile_step(model, backend=recording_backend, graph_slots=True)
    try:
        pairs = [(0, 1), (1, 2), (2, 0), (0, 1), (1, 2), (2, 0)]
        for pair in pairs:
            frames = torch.rand(2, 3, H, W, generator=g)
            got = step(frames, [mine[i] for i in pair])
            want = model.step(frames, [ref[i] for i in pair])
            for name in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
                assert torch.equal(getattr(got, name), getattr(want, name)), (pair, name)
        assert step.buckets[(2, H, W)].graph_frames == len(pairs)
        assert step.slots is not None and step.slots.created == 2  # one per batch row, not one per pair
        assert len({c[0] for c in calls}) == 1 and len(calls) == len(pairs)
        assert len({c[1] for c in calls}) == 1  # one int key
        assert len({c[2] for c in calls}) == 1  # the same tensors every time: the slots'
        for m, r in zip(mine[:3], ref[:3], strict=True):
            _assert_same(_state(m), _state(r))  # the state came back, counts included

        frames = torch.rand(2, 3, H, W, generator=g)  # a new session beside a steady one: no slots
        got = step(frames, [mine[0], mine[3]])
        want = model.step(frames, [ref[0], ref[3]])
        assert torch.equal(got.world_points, want.world_points) and torch.equal(got.pose_enc, want.pose_enc)
        assert step.buckets[(2, H, W)].graph_frames == len(pairs) and len(graphs) == 2
        for m, r in zip((mine[0], mine[3]), (ref[0], ref[3]), strict=True):
            _assert_same(_state(m), _state(r))
    finally:
        torch._dynamo.reset()


def test_graph_pool_bytes_sums_the_private_pools_of_its_device():
    """What the CUDA graphs' pools hold, read from the allocator's segments: the caching allocator's own
    pool (id 0, 0) and other devices' segments are not counted; `uncounted` is the part
    `torch.cuda.memory_allocated` leaves out. Nothing off CUDA."""
    from xstreamvggt.compile import GraphPoolBytes, graph_pool_bytes

    mib = 1 << 20
    segments = [
        {"device": 0, "segment_pool_id": (0, 0), "total_size": 20 * mib, "allocated_size": 20 * mib},
        {"device": 0, "segment_pool_id": (1, 3), "total_size": 4 * mib, "allocated_size": 1 * mib},
        {"device": 0, "segment_pool_id": [1, 5], "total_size": 2 * mib, "allocated_size": 0},  # as lists, too
        {"device": 1, "segment_pool_id": (1, 3), "total_size": 8 * mib, "allocated_size": 8 * mib},
    ]
    got = graph_pool_bytes(torch.device("cuda", 0), segments)
    assert got == GraphPoolBytes(held=6 * mib, allocated=1 * mib) and got.uncounted == 5 * mib
    assert graph_pool_bytes(torch.device("cuda", 1), segments) == GraphPoolBytes(8 * mib, 8 * mib)
    assert graph_pool_bytes(torch.device("cpu")) == GraphPoolBytes(0, 0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_graph_pool_bytes_sees_the_activations_a_captured_graph_keeps():
    """A captured graph's intermediates stay in its private pool for the replays, where
    `memory_allocated` no longer counts them (a replay allocates nothing): `graph_pool_bytes` does."""
    from xstreamvggt.compile import graph_pool_bytes

    device = torch.device("cuda", torch.cuda.current_device())
    x = torch.randn(1024, 1024, device=device)  # 4 MiB
    side = torch.cuda.Stream(device)
    side.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(side):  # the warm-up run CUDA graphs want before capture
        (x * 2).sin().sum()
    torch.cuda.current_stream(device).wait_stream(side)
    before = graph_pool_bytes(device)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = (x * 2).sin().sum()  # two 4 MiB intermediates, freed inside the capture
    after = graph_pool_bytes(device)
    allocated = torch.cuda.memory_allocated(device)
    graph.replay()
    torch.cuda.synchronize(device)
    assert torch.cuda.memory_allocated(device) == allocated and torch.isfinite(out)
    assert after.held - before.held >= 4 << 20 and after.uncounted - before.uncounted >= 4 << 20


def test_graph_slots_hold_at_most_max_bytes_and_leave_caches_as_eager_would():
    """`GraphSlots` without a compiler (its forward: the eager `forward_frame`): a steady batch is accepted
    while its slots fit `max_bytes` (here one cache), the state comes back exactly as `model.step` leaves
    it, and a batch that would need a second slot, or a cache not yet steady, is refused."""
    from xstreamvggt.graph_slots import GraphSlots

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    mine = [build_stream_cache(model.cfg, cache) for _ in range(2)]
    ref = [build_stream_cache(model.cfg, cache) for _ in range(2)]
    g = torch.Generator().manual_seed(0)
    assert not GraphSlots().accepts((H, W), mine[:1])  # new caches are not steady
    for _ in range(8):
        frames = torch.rand(2, 3, H, W, generator=g)
        model.step(frames, mine)
        model.step(frames, ref)
    slots = GraphSlots(max_bytes=mine[0].nbytes())
    assert slots.accepts((H, W), mine[:1]) and not slots.accepts((H, W), mine)
    for _ in range(3):
        frames = torch.rand(1, 3, H, W, generator=g)
        got = stream_step(functools.partial(slots.run, model.forward_frame), frames, mine[:1], False, torch.float32)
        want = model.step(frames, ref[:1])
        assert torch.equal(got.world_points, want.world_points) and torch.equal(got.pose_enc, want.pose_enc)
        _assert_same(_state(mine[0]), _state(ref[0]))
    assert slots.created == 1 and slots.nbytes == mine[0].nbytes()
    assert not slots.accepts((H, W), mine)  # a second row would pass max_bytes
    assert not slots.accepts((H + 14, W), mine[:1])  # another frame size: a slot of its own, no room


def _steady_caches(cache, n, frames=8):
    """The test model and `n` caches of `cache` streamed together for `frames` frames (steady at 8)."""
    model = _model()
    caches = [build_stream_cache(model.cfg, cache) for _ in range(n)]
    g = torch.Generator().manual_seed(0)
    for _ in range(frames):
        model.step(torch.rand(n, 3, H, W, generator=g), caches)
    return model, caches


@pytest.mark.parametrize("bits", [4, 16])
def test_slot_copies_go_one_dtype_per_call_as_cudas_fast_route_needs(bits, monkeypatch):
    """A slot step copies the batch's cache tensors in and out with one multi-tensor copy per dtype, each
    of pairs of one size and stride on one device: what CUDA's `_foreach_copy_` needs to copy any number
    of tensors in a few kernels (a list of mixed dtypes launches one copy kernel per tensor). Every state
    tensor is copied once each way."""
    from xstreamvggt.graph_slots import GraphSlots

    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=bits, group_size=16, pool_size=4)
    model, mine = _steady_caches(cache, 3)
    calls = []
    foreach_copy = torch._foreach_copy_

    def recording(dst, src, **kwargs):
        calls.append((list(dst), list(src)))
        return foreach_copy(dst, src, **kwargs)

    monkeypatch.setattr(torch, "_foreach_copy_", recording)
    slots = GraphSlots()
    assert slots.accepts((H, W), mine)
    frames = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(1))
    stream_step(functools.partial(slots.run, model.forward_frame), frames, mine, False, torch.float32)
    state = [t for c in mine for layer in c.layers for t in
             (getattr(layer.storage, n) for n in type(layer.storage).STATE) if isinstance(t, torch.Tensor)]
    dtypes = {t.dtype for t in state}
    assert len(calls) == 2 * len(dtypes)  # in, then out
    for dst, src in calls:
        assert len({t.dtype for t in dst}) == 1 and len({t.dtype for t in src}) == 1
        assert len({t.device for t in dst + src}) == 1
        assert all(a.shape == b.shape and a.stride() == b.stride() for a, b in zip(dst, src, strict=True))
    copied_in = [t for _, src in calls[:len(dtypes)] for t in src]
    copied_out = [t for dst, _ in calls[len(dtypes):] for t in dst]
    for copied in (copied_in, copied_out):
        assert sorted(map(id, copied)) == sorted(map(id, state))


@pytest.mark.parametrize("bits", [4, 16])
def test_storages_declare_every_state_tensor_and_counter_the_slots_copy(bits):
    """Slots copy a storage's state by its `TENSORS` (copied in place) and the rest of `STATE` (assigned),
    and hand over the `COUNTERS` of a layer and its storage: at a steady state every tensor of the state is
    declared a tensor, and every `FrameCounter` attribute is declared a counter."""
    from xstreamvggt.cache.base import FrameCounter

    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=bits, group_size=16, pool_size=4)
    _, (stream,) = _steady_caches(cache, 1)
    assert stream.steady
    for layer in stream.layers:
        storage = type(layer.storage)
        assert set(storage.TENSORS) <= set(storage.STATE)
        tensors = {n for n in storage.STATE if isinstance(getattr(layer.storage, n), torch.Tensor)}
        assert tensors and tensors <= set(storage.TENSORS)
        for obj in (layer, layer.storage):
            counters = {n for n, v in vars(obj).items() if isinstance(v, FrameCounter)}
            assert counters == set(type(obj).COUNTERS)


def test_a_step_that_rebinds_a_slot_tensor_fails_and_leaves_the_caches_untouched():
    """The graph must write the slots' tensors in place (their addresses are what it replays): a step
    that rebinds one raises `GraphReplayError` before anything is copied back, so the sessions' caches
    are as they were and the frame can run again without slots."""
    from xstreamvggt.graph_slots import GraphReplayError, GraphSlots

    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    model, mine = _steady_caches(cache, 2)
    before = [[x.clone() if isinstance(x, torch.Tensor) else x for x in _state(c)] for c in mine]

    def rebinding(images, caches, first_frame, **kwargs):
        out = model.forward_frame(images, caches, first_frame, **kwargs)
        storage = caches[1].global_layers[0].storage
        storage.kcodes = storage.kcodes.clone()
        return out

    slots = GraphSlots()
    assert slots.accepts((H, W), mine)
    frames = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(1))
    with pytest.raises(GraphReplayError, match="rebound a cache tensor"):
        slots.run(rebinding, frames, mine, (False, False))
    for c, want in zip(mine, before, strict=True):
        _assert_same(_state(c), want)


def test_out_of_memory_on_the_slots_is_raised_as_itself_and_leaves_the_caches_untouched():
    """A full device is not a broken slot path: the `OutOfMemoryError` reaches the caller as an eager step's
    would (not as `GraphReplayError`, after which the model would drop its CUDA graphs for good), the
    sessions' caches as they were, and the slots serve the next frame."""
    from xstreamvggt.graph_slots import GraphReplayError, GraphSlots

    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    model, mine = _steady_caches(cache, 2)
    before = [[x.clone() if isinstance(x, torch.Tensor) else x for x in _state(c)] for c in mine]
    _, ref = _steady_caches(cache, 2)

    def out_of_memory(images, caches, first_frame, **kwargs):
        model.forward_frame(images, caches, first_frame, **kwargs)  # the slots hold part of the frame
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    slots = GraphSlots()
    frames = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(1))
    with pytest.raises(torch.OutOfMemoryError) as raised:
        slots.run(out_of_memory, frames, mine, (False, False))
    assert not isinstance(raised.value, GraphReplayError)
    for c, want in zip(mine, before, strict=True):
        _assert_same(_state(c), want)
    # the next frame on the same slots equals an eager step of the same caches
    got = slots.run(model.forward_frame, frames, mine, (False, False))
    want = model.forward_frame(frames, ref, (False, False))
    assert torch.equal(got.world_points, want.world_points) and torch.equal(got.pose_enc, want.pose_enc)


@pytest.mark.slow  # one graph traced (the path without slots)
def test_a_failing_cuda_graph_step_falls_back_without_touching_the_sessions(caplog):
    """When the step on the slots fails (say a CUDA-graph capture error on some GPU), the frame runs again
    without slots, from the sessions' untouched caches, and the model serves on without CUDA graphs."""
    from xstreamvggt.compile import compile_step

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    mine = [build_stream_cache(model.cfg, cache) for _ in range(2)]
    ref = [build_stream_cache(model.cfg, cache) for _ in range(2)]
    g = torch.Generator().manual_seed(0)
    for _ in range(8):
        frames = torch.rand(2, 3, H, W, generator=g)
        model.step(frames, mine)
        model.step(frames, ref)
    torch._dynamo.reset()
    step = compile_step(model, backend="eager", graph_slots=True)
    try:
        def broken(*args, **kwargs):
            raise RuntimeError("capture failed")

        step._graphed = broken
        for _ in range(2):
            frames = torch.rand(2, 3, H, W, generator=g)
            got = step(frames, mine)
            want = model.step(frames, ref)
            assert torch.equal(got.world_points, want.world_points) and torch.equal(got.pose_enc, want.pose_enc)
            for m, r in zip(mine, ref, strict=True):
                _assert_same(_state(m), _state(r))
        assert step.slots is None and "capture failed" in (step.slots_error or "")
        assert step.buckets[(2, H, W)].graph_frames == 0
        assert "without CUDA graphs" in caplog.text
    finally:
        torch._dynamo.reset()


@pytest.mark.slow  # one graph traced
def test_a_bucket_compiles_its_slot_graph_once_from_restored_sessions():
    """Sessions restored from a snapshot (as a resumed stream, or bench/gpu's in-process rows) and the new
    slots they are copied into hold none of the cache's lazily made constants (index ranges). The step
    must not fill such a cache inside the graph: dynamo would guard on it, and the second frame would
    compile the whole step again (on the 1B model a minute or more). One graph serves every frame."""
    from xstreamvggt.compile import compile_step
    from xstreamvggt.session import step_sessions
    from xstreamvggt.snapshot import restore

    model, blob, g = _steady_snapshot()
    graphs: list = []

    def counting_backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    torch._dynamo.reset()
    step = compile_step(model, backend=counting_backend, graph_slots=True)
    sessions = [restore(model, blob) for _ in range(2)]
    try:
        for _ in range(4):
            step_sessions(model, sessions, list(torch.rand(2, 3, H, W, generator=g)))
        assert step.buckets[(2, H, W)].graph_frames == 4  # all on the slots
        assert len(graphs) == 1
    finally:
        for s in sessions:
            s.close()
        torch._dynamo.reset()


@pytest.mark.slow  # one bucket warmed up (about 5 graphs traced)
def test_a_sealed_step_compiles_nothing_more_and_runs_the_rest_eagerly():
    """After `seal` (the server's, after its warm-up), a batch size the warm-up did not compile and that no
    sum of warmed sizes makes (3 from 2s) runs eagerly, and so does a warmed bucket whose guards fail (a
    cache config it did not see); the warmed bucket with its own cache config still runs its graphs. Outputs
    equal eager's exactly (backend eager). Sizes that split into warmed ones:
    test_a_sealed_step_runs_a_new_session_beside_steady_ones_as_two_warmed_batches."""
    from xstreamvggt.compile import compile_step

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    other = replace(cache, max_tokens=32)
    calls: list[int] = []
    counting_backend = _call_counting_backend(calls)

    torch._dynamo.reset()
    step = compile_step(model, backend=counting_backend, graph_slots=True)
    try:
        step.warm_up(cache, [(2, H, W)])
        graphs = len(calls)
        step.seal()
        warmed = step.pass_counts()
        g = torch.Generator().manual_seed(0)
        for caches_of, batch in ((cache, 3), (other, 2), (cache, 2)):
            mine = [build_stream_cache(model.cfg, caches_of) for _ in range(batch)]
            ref = [build_stream_cache(model.cfg, caches_of) for _ in range(batch)]
            ran = sum(calls)
            for _ in range(3):
                frames = torch.rand(batch, 3, H, W, generator=g)
                got = step(frames, mine)
                want = model.step(frames, ref)
                assert torch.equal(got.world_points, want.world_points) and torch.equal(got.pose_enc, want.pose_enc)
            assert len(calls) == graphs  # nothing compiled
            if caches_of is cache and batch == 2:
                assert sum(calls) == ran + 3  # the warmed bucket ran its graphs
            else:
                assert sum(calls) == ran  # not warmed, or guards failed: eagerly
        assert step.buckets[(3, H, W)].eager_frames == 3 and not step.buckets[(3, H, W)].ran_compiled
        assert step.split_batches == 0
        # what the server exports: the failed guards' passes count as compiled, and so do the new caches' 3
        # filling frames through the warmed bucket (the slots replay steady caches only)
        counts = step.pass_counts()
        assert {k: counts[k] - warmed[k] for k in counts} == {"graph": 0, "compiled": 6, "eager": 3}
        assert warmed["graph"] > 0 and sum(warmed.values()) == sum(b.frames for b in step.buckets.values()) - 9
    finally:
        torch._dynamo.reset()


@pytest.mark.parametrize("policy,bounded", [("xstream", True), ("full", False)])
def test_a_stream_cache_is_bounded_when_every_layer_keeps_a_fixed_number_of_tokens(policy, bounded):
    """`StreamCache.bounded`, which the sealed step's split by cache phase asks first: a bounded cache
    reaches `steady` (its shapes until then follow its frame count), an unbounded one never does."""
    model = _model()
    cache = build_stream_cache(model.cfg, CacheConfig(policy=policy, max_tokens=16, kv_bits=4, group_size=16,
                                                      pool_size=4))
    assert cache.bounded is bounded
    assert len(cache.layers) == model.cfg.aggregator.depth + model.cfg.camera_head.trunk_depth
    frames = torch.rand(8, 1, 3, H, W, generator=torch.Generator().manual_seed(0))
    for x in frames:
        model.step(x, [cache])
    assert cache.steady is bounded


@pytest.mark.slow  # two buckets warmed up (about 10 graphs traced)
def test_a_sealed_step_runs_a_new_session_beside_steady_ones_as_two_warmed_batches(monkeypatch):
    """The warm-up streams each bucket's sessions in lockstep, so a graph serves sessions of one cache phase.
    A new stream beside a steady one (its camera-trunk caches fill for L_max / 4 frames, 514 at the 1B
    model's shapes) fails every graph's guards, and the sealed step ran the pair eagerly until the newcomer
    was steady. Now each phase's rows run as a batch of their own through their warmed bucket, the steady
    row on the graph slots: every frame compiled, nothing compiled anew, outputs (in the batch's row order)
    and caches exactly those of eager steps of the same parts (a batch of mixed window lengths attends with
    padding and a mask, so its float32 rounding differs from that of the parts). Filling rows that would make
    more than `MAX_FILLING_PARTS` parts run as one eager pass beside the steady rows' graphs; a split into more
    than `MAX_PARTS` parts runs the batch as before."""
    from xstreamvggt.compile import compile_step, steady_state_frames

    model = _model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    calls: list[int] = []
    counting_backend = _call_counting_backend(calls)

    def pair():
        return build_stream_cache(model.cfg, cache), build_stream_cache(model.cfg, cache)  # (mine, eager's)

    g = torch.Generator().manual_seed(0)
    steady = [pair() for _ in range(3)]
    for _ in range(steady_state_frames(model.cfg, cache, H, W)):
        frames = torch.rand(3, 3, H, W, generator=g)
        model.step(frames, [m for m, _ in steady])
        model.step(frames, [r for _, r in steady])
    assert all(m.steady for m, _ in steady)

    def run(batch, parts=None):
        """Step `batch` (pairs of caches) compiled, and eagerly in `parts` (lists of rows; default: the whole
        batch at once): the same outputs row for row, and the same caches; returns the graph calls made."""
        frames = torch.rand(len(batch), 3, H, W, generator=g)
        ran = sum(calls)
        got = step(frames, [m for m, _ in batch])
        rows = [r for part in parts or [list(range(len(batch)))] for r in part]
        eager = [model.step(frames[part], [batch[r][1] for r in part]) for part in parts or [rows]]
        for name in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc", "pose_enc_iters"):
            want = torch.cat([getattr(out, name) for out in eager])
            assert torch.equal(getattr(got, name)[rows], want), name
        for m, r in batch:
            _assert_same(_state(m), _state(r))
        return sum(calls) - ran

    torch._dynamo.reset()
    step = compile_step(model, backend=counting_backend, graph_slots=True)
    try:
        step.warm_up(cache, [(1, H, W), (2, H, W)])
        step.seal()
        graphs = len(calls)
        new = pair()
        on_slots = step.buckets[(1, H, W)].graph_frames
        mixed = 0
        for _ in range(steady_state_frames(model.cfg, cache, H, W)):  # the newcomer's fill, every frame split
            assert run([new, steady[0]], parts=[[0], [1]]) == 2  # the newcomer's bucket of 1, the steady row's
            mixed += 1
            if new[0].steady:
                break
        assert new[0].steady and mixed > 1
        assert step.buckets[(1, H, W)].graph_frames == on_slots + mixed  # the steady row replayed on the slots
        assert run([new, steady[0]]) == 1  # both steady: one batch of 2 again
        assert (2, H, W) in step.buckets and step.buckets[(2, H, W)].eager_frames == 0

        late, later = pair(), pair()
        assert run(steady, parts=[[0, 1], [2]]) == 2  # a size the warm-up skipped: warmed batches of 2 and 1
        # the 3 steady rows as warmed batches of 2 and 1, the newcomer as one of 1
        assert run([steady[0], steady[1], late, steady[2]], parts=[[0, 1], [3], [2]]) == 3
        assert run([later, steady[1], late], parts=[[0], [1], [2]]) == 3  # three phases, one part each
        splits = step.split_batches
        with monkeypatch.context() as m:
            m.setattr("xstreamvggt.compile.MAX_PARTS", 2)
            assert run([later, steady[1], late]) == 0  # more parts than MAX_PARTS: eagerly, as one batch
        assert step.split_batches == splits
        # three newcomers at three fill levels, more filling parts than MAX_FILLING_PARTS (2): they run as one
        # eager pass, and the steady rows still replay their graph
        a, b, c = pair(), pair(), pair()
        assert run([a]) == 1
        assert run([a, b], parts=[[0], [1]]) == 2  # two fill levels: a part each
        assert run([steady[0], a, b, steady[1], c], parts=[[0, 3], [1, 2, 4]]) == 1
        assert len(calls) == graphs  # nothing compiled after the seal
    finally:
        torch._dynamo.reset()


@pytest.mark.parametrize("n,sizes,want", [
    (5, (8, 1), (1, 1, 1, 1, 1)), (7, (8, 4, 2, 1), (4, 2, 1)), (6, (4, 3, 1), (3, 3)), (8, (8, 1), (8,)),
    (3, (4, 2), None), (0, (1,), ())])
def test_split_sizes_finds_the_fewest_warmed_batches(n, sizes, want):
    """How a sealed step splits a batch size the warm-up skipped: the fewest warmed sizes adding up to it
    (not greedily: 6 from (4, 3, 1) is 3 + 3), None where no sum of them does."""
    from xstreamvggt.compile import split_sizes

    assert split_sizes(n, sizes) == want


class _PhaseCache:
    """What `CompiledStep._parts` asks of a stream cache: its phase ("S": steady, else frames seen) and bound."""

    def __init__(self, phase, bounded=True):
        self.steady, self.frames_seen, self.bounded = phase == "S", 0 if phase == "S" else phase, bounded


def _planner(warmed):
    """A sealed `CompiledStep` whose buckets `warmed` (batch sizes at 1x1) ran compiled; no model."""
    from xstreamvggt.compile import Bucket, CompiledStep

    step = CompiledStep.__new__(CompiledStep)
    step.buckets = {(b, 1, 1): Bucket(b, 1, 1, frames=1) for b in warmed}
    step.sealed, step.split_batches = True, 0
    return step


@pytest.mark.parametrize("warmed,phases,want", [
    ((1, 2), "SS", None),                               # a warmed lockstep batch runs whole
    ((1, 2), "SSS", [[0, 1], [2]]),                     # a size in between: warmed batches of 2 and 1
    ((1, 2), ["S", 0, "S", 1], [[0, 2], [1], [3]]),     # steady rows together, a part per fill level
    ((1, 2), ["S", 0, 1, 2], [[0], [1, 2, 3]]),         # three fill levels: one eager pass beside the replay
    ((1, 2), [0, 1, 2], None),                          # nothing would replay: the batch runs whole
    ((2,), "SSS", None),                                # no sum of 2s makes 3
    ((2,), ["S", "S", 0, 0], [[0, 1], [2, 3]]),
    ((2,), ["S", "S", "S", 0, 0], [[3, 4], [0, 1, 2]]),  # the steady rows no warmed batch takes: eagerly
    ((1,), "S" * 9, None),                              # more than MAX_PARTS (8) parts
])
def test_a_sealed_step_plans_its_parts_from_the_warmed_sizes_and_the_cache_phases(warmed, phases, want):
    """How `CompiledStep._parts` cuts a batch: steady rows into the fewest warmed batches (on the CUDA-graph
    slots), each fill level likewise up to `MAX_FILLING_PARTS` (2) parts, and the rows no warmed batch
    takes as one last part, run eagerly; None where the batch runs whole."""
    step = _planner(warmed)
    assert step._parts([_PhaseCache(p) for p in phases], 1, 1) == want


def test_a_sealed_step_does_not_split_unbounded_caches():
    step = _planner((1,))
    assert step._parts([_PhaseCache("S"), _PhaseCache(3, bounded=False)], 1, 1) is None
    assert step._parts([_PhaseCache("S"), _PhaseCache(3)], 1, 1) == [[0], [1]]


def test_split_batches_copy_each_parts_outputs_before_the_next_part_runs():
    """cudagraph trees hand a graph's outputs back to the pool when the next call of the compiled step
    starts a new generation, so a split batch must copy each part's rows out before the next part runs:
    here every part's outputs live in one buffer that the next part overwrites, as a replay's would."""
    from xstreamvggt.compile import Bucket, CompiledStep
    from xstreamvggt.model.streamvggt import StepOutput

    class Cache:
        steady, bounded, frames_seen = True, True, 9

    class Recycling(CompiledStep):
        def __init__(self):  # no model: the parts' step below stands in for the graphs
            self.buckets = {(b, 1, 1): Bucket(b, 1, 1, frames=1) for b in (1, 2)}
            self.sealed, self.split_batches = True, 0
            self.pool = torch.empty(8)

        def __call__(self, images, caches, return_tokens=False, dtype=torch.float32):
            if len(caches) == 3:
                return super().__call__(images, caches, dtype=dtype)
            out = self.pool[:len(caches)]
            out.copy_(images.flatten())  # overwrites the previous part's outputs
            return StepOutput(**{f.name: None for f in fields(StepOutput)} | {"depth": out})

    step = Recycling()
    got = step(torch.tensor([10.0, 20.0, 30.0]).view(3, 1, 1, 1), [Cache()] * 3)
    assert step.split_batches == 1
    assert got.depth.tolist() == [10.0, 20.0, 30.0] and got.world_points is None


@pytest.mark.slow  # four graphs traced
def test_a_batch_runs_its_cache_code_once_in_the_graph(monkeypatch):
    """From 2 streams on the compiled step runs each layer's cache code as one vmapped pass
    (`batching.vmapped`), as eager does from 4, instead of once per stream: the graph of 2 steady sessions
    is smaller than the same graph with the streams one by one, and grows far less with the batch
    (bench/results/compile_time.md). On the CUDA-graph slots, outputs, cache state and counts equal eager's exactly, at 2 (where eager
    runs the streams one by one) and at 4 (where eager vmaps too): dynamo's graph run as it is; AOT
    autograd's decompositions move the heads' outputs by an ulp at any batch size, and the INT4-b4 case of
    the CUDA-graph check above runs it."""
    from xstreamvggt.cache import batching
    from xstreamvggt.compile import compile_step, compiled_step_of, uncompile
    from xstreamvggt.snapshot import restore

    model, blob, g = _steady_snapshot()
    nodes: list[int] = []

    def measuring_backend(gm, example_inputs):
        nodes.append(len(gm.graph.nodes))
        return gm.forward

    torch._dynamo.reset()
    step = compile_step(model, backend=measuring_backend, graph_slots=True)
    try:
        step(torch.rand(1, 3, H, W, generator=g), [restore(model, blob)._live_cache()])
        for b in (2, 4):
            mine = [restore(model, blob)._live_cache() for _ in range(b)]
            ref = [restore(model, blob)._live_cache() for _ in range(b)]
            for _ in range(3):
                frames = torch.rand(b, 3, H, W, generator=g)
                got = step(frames, mine)
                want = model.step(frames, ref)
                for name in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
                    assert torch.equal(getattr(got, name), getattr(want, name)), (b, name)
            assert step.buckets[(b, H, W)].graph_frames == 3  # on the slots
            for m, r in zip(mine, ref, strict=True):
                _assert_same(_state(m), _state(r))
        assert len(nodes) == 3, nodes  # one graph per bucket

        torch._dynamo.reset()
        uncompile(model)
        assert compiled_step_of(model) is None
        monkeypatch.setattr(batching, "vmapped", lambda streams: False)  # every stream's cache code on its own
        one_by_one = compile_step(model, backend=measuring_backend, graph_slots=True)
        assert one_by_one is not step
        one_by_one(torch.rand(2, 3, H, W, generator=g), [restore(model, blob)._live_cache() for _ in range(2)])
        assert len(nodes) == 4 and one_by_one.buckets[(2, H, W)].graph_frames == 1
        assert nodes[1] < nodes[3], nodes  # 2 sessions vmapped: a smaller graph than one by one
        assert nodes[2] < nodes[3], nodes  # and 4 vmapped still smaller than 2 one by one
    finally:
        torch._dynamo.reset()
