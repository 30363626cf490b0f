"""StreamingSession / step_sessions against the official outputs of the tiny reference model."""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from xstreamvggt.cache import FULL
from xstreamvggt.geometry import pose_encoding_to_camera
from xstreamvggt.session import FrameResult, StreamingSession, step_sessions
from xstreamvggt.weights import load_model

REL_TOL = 1e-5  # max|ours - ref| <= REL_TOL * max|ref| (official float32 vs float64: ~3e-6)


@pytest.fixture(scope="module")
def images(tiny_dir):
    return np.load(tiny_dir / "inputs.npz")["images"]


@pytest.fixture(scope="module")
def ref(tiny_dir):
    return dict(np.load(tiny_dir / "outputs_full.npz"))


def _arrays(r: FrameResult) -> dict[str, np.ndarray]:
    return {"depth": r.depth[..., None], "depth_conf": r.depth_conf, "world_points": r.world_points,
            "world_points_conf": r.world_points_conf, "pose_enc": r.pose_enc, "pose_enc_iters": r.pose_enc_iters,
            "agg_tokens": r.agg_tokens, "dino_patch_tokens": r.dino_patch_tokens}


def _rel_err(ours: np.ndarray, ref: np.ndarray) -> float:
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return float(np.abs(ours.astype(np.float64) - ref).max() / np.abs(ref).max())


@pytest.mark.slow
def test_session_reproduces_official_full_outputs_per_frame(model, images, ref):
    s = StreamingSession(model, FULL)
    worst: dict[str, float] = {}
    for i, frame in enumerate(images):
        r = s.step(frame, return_tokens=True)
        assert r.frame_index == i
        for key, ours in _arrays(r).items():
            err = _rel_err(ours, ref[key][i])
            worst[key] = max(worst.get(key, 0.0), err)
            assert err <= REL_TOL, f"{key} frame {i}: relative max error {err:.2e}"
        assert r.cache_len_global == ref["cache_len_global"][i].tolist()
        assert r.cache_len_camera == ref["cache_len_camera"][i].tolist()
        assert s.cache_lengths() == {"global": r.cache_len_global, "camera": r.cache_len_camera}
        assert r.cache_bytes == s.cache_bytes() > 0
    print("worst relative errors:", {k: f"{v:.2e}" for k, v in worst.items()})


def test_frame_result_camera_matches_geometry(model, images):
    s = StreamingSession(model)
    r = s.step(torch.from_numpy(images[0]))
    assert r.depth.shape == (70, 98) and r.world_points.shape == (70, 98, 3)
    assert r.extrinsic.shape == (3, 4) and r.intrinsic.shape == (3, 3)
    ext, intr = pose_encoding_to_camera(r.pose_enc.astype(np.float64), (70, 98))
    np.testing.assert_allclose(r.extrinsic, ext, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(r.intrinsic, intr, rtol=1e-6, atol=1e-6)
    for a in (r.depth, r.depth_conf, r.world_points, r.world_points_conf, r.pose_enc, r.extrinsic, r.intrinsic):
        assert a.dtype == np.float32
    assert r.agg_tokens is None and r.dino_patch_tokens is None


@pytest.mark.slow
def test_step_sessions_batch_equals_separate_runs(model, images):
    a, b = StreamingSession(model), StreamingSession(model)
    sep_a, sep_b = StreamingSession(model), StreamingSession(model)
    # b starts one frame later than a, so the batch mixes a frame-0 element with a later one
    sep_a.step(images[0])
    a.step(images[0])
    for i in range(1, 4):
        batched = step_sessions(model, [a, b], [images[i], images[5 - i]])
        alone = [sep_a.step(images[i]), sep_b.step(images[5 - i])]
        for got, want in zip(batched, alone):
            assert got.frame_index == want.frame_index
            assert got.cache_len_global == want.cache_len_global
            assert got.cache_len_camera == want.cache_len_camera
            for key in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
                g, w = getattr(got, key), getattr(want, key)
                assert np.abs(g - w).max() <= 1e-5 * np.abs(w).max(), key
    assert a.frames_seen == 4 and b.frames_seen == 3


@pytest.mark.slow
def test_reset_restarts_the_stream(model, images, ref):
    s = StreamingSession(model)
    s.step(images[3])
    s.step(images[4])
    s.reset()
    assert s.cache_lengths() == {"global": [0] * 4, "camera": [0] * 2} and s.cache_bytes() == 0
    r = s.step(images[0])
    assert r.frame_index == 0
    assert _rel_err(r.world_points, ref["world_points"][0]) <= REL_TOL


def test_close_frees_caches_and_blocks_step(model, images):
    s = StreamingSession(model)
    s.step(images[0])
    assert s.cache_bytes() > 0
    s.close()
    s.close()  # idempotent
    assert s.closed and s.cache_bytes() == 0
    with pytest.raises(RuntimeError, match="closed"):
        s.step(images[1])
    with pytest.raises(RuntimeError, match="closed"):
        s.cache_lengths()


def test_frame_size_rules(model, images):
    s = StreamingSession(model)
    s.step(images[0])
    with pytest.raises(ValueError, match="share one size"):
        s.step(np.zeros((3, 56, 98), np.float32))
    with pytest.raises(ValueError, match="multiple of 14"):
        StreamingSession(model).step(np.zeros((3, 50, 98), np.float32))
    with pytest.raises(ValueError, match=r"\[3, H, W\]"):
        s.step(np.zeros((70, 98, 3), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        s.step(np.full((3, 70, 98), np.nan, np.float32))
    assert s.frames_seen == 1  # rejected frames do not advance the stream
    with pytest.raises(ValueError, match="one size"):
        step_sessions(model, [StreamingSession(model), StreamingSession(model)],
                      [images[0], np.zeros((3, 56, 98), np.float32)])
    # in a batch, the message says which session's frame it is
    with pytest.raises(ValueError, match=r"^sessions\[1\]: frame 1 \(0-based\) is 56x98 but this session's frames "
                                         r"are 70x98"):
        step_sessions(model, [StreamingSession(model), s], [images[0], np.zeros((3, 56, 98), np.float32)])


def test_session_dtype_is_the_models_weight_dtype(model, tiny_dir):
    assert StreamingSession(model).dtype == torch.float32
    with pytest.raises(ValueError, match=r"dtype bfloat16 differs from the model's weights \(float32\).*load_model"):
        StreamingSession(model, dtype="bfloat16")
    with pytest.raises(ValueError, match="dtype"):
        StreamingSession(model, dtype="int8")
    half = load_model(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors",
                      dtype="bfloat16")
    assert StreamingSession(half).dtype == torch.bfloat16  # on CPU too
    assert StreamingSession(half, dtype="bf16").dtype == torch.bfloat16
    with pytest.raises(ValueError, match="differs"):
        StreamingSession(half, dtype="float32")


@pytest.mark.parametrize("dtype,tol", [("bfloat16", 0.1), ("float16", 0.01)])
def test_native_half_weights_give_the_autocast_numbers(model, images, ref, tiny_dir, dtype, tol):
    """Weights stored in the half dtype at load time == autocast over float32 weights, bit for bit
    (autocast rounds each weight the same way), and stay close to the float32 reference."""
    from xstreamvggt.cache import build_stream_cache

    half = load_model(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors", dtype=dtype)
    session = StreamingSession(half, FULL)
    cache = build_stream_cache(model.cfg, FULL, "cpu", session.dtype)
    for i in range(3):
        r = session.step(images[i])
        auto = model.step(torch.from_numpy(images[i:i + 1]), [cache], dtype=session.dtype)
        np.testing.assert_array_equal(r.depth, auto.depth[0, ..., 0].numpy())
        np.testing.assert_array_equal(r.world_points, auto.world_points[0].numpy())
        np.testing.assert_array_equal(r.pose_enc, auto.pose_enc[0].numpy())
        for key, ours in (("depth", r.depth[..., None]), ("world_points", r.world_points), ("pose_enc", r.pose_enc)):
            assert 0 < _rel_err(ours, ref[key][i]) < tol, key


@pytest.mark.slow
@pytest.mark.parametrize("dtype,tol", [(torch.bfloat16, 0.1), (torch.float16, 0.01)])
def test_half_autocast_path_keeps_heads_float32(model, images, ref, dtype, tol):
    """The CUDA precision path (aggregator under autocast, heads float32), exercised with CPU autocast."""
    from xstreamvggt.cache import build_stream_cache

    cache = build_stream_cache(model.cfg, FULL, "cpu", dtype)
    for i in range(3):
        out = model.step(torch.from_numpy(images[i:i + 1]), [cache], dtype=dtype)
        for key in ("depth", "world_points", "pose_enc"):
            got = getattr(out, key)
            assert got.dtype == torch.float32
            err = _rel_err(got[0].numpy(), ref[key][i])
            assert 0 < err < tol, (key, i, err)  # close to float32, yet really computed in half
    # the cache holds half-precision K/V: 2 bytes per value
    assert cache.global_layers[0].nbytes() == 3 * 40 * 2 * 64 * 2 * 2


@pytest.mark.parametrize("frame,message", [
    (np.full((3, 70, 98), 255.0, np.float32), r"lie in \[0, 1\].*255"),  # 8-bit values passed as float
    (np.full((3, 70, 98), -0.5, np.float32), r"lie in \[0, 1\]"),
    (np.zeros((3, 0, 98), np.float32), "empty frame"),
    (None, "float array or tensor"),
    ("frame.png", "float array or tensor"),
    (np.array([[["a"]]], dtype=object), "float array or tensor"),
    (np.ones((3, 70, 98), np.int64), "float in"),
])
def test_bad_frames_are_value_errors_naming_the_problem(model, images, frame, message):
    s = StreamingSession(model)
    s.step(images[0])
    with pytest.raises(ValueError, match=message):
        s.step(frame)
    assert s.frames_seen == 1


def test_session_device_and_cache_config_are_checked(model):
    from types import SimpleNamespace

    with pytest.raises(ValueError, match="bad session device 'gpu'"):
        StreamingSession(model, device="gpu")
    with pytest.raises(TypeError, match="CacheConfig"):
        StreamingSession(model, cache_config={"policy": "xstream"})
    # a model on the second GPU: a bare 'cuda' means its GPU, another index is refused (no CUDA
    # needed: caches allocate lazily, and the stand-in has what the session reads)
    on_gpu1 = SimpleNamespace(device=torch.device("cuda:1"), cfg=model.cfg, aggregator=model.aggregator,
                              camera_head=model.camera_head,
                              depth_head=model.depth_head, point_head=model.point_head)
    assert StreamingSession(on_gpu1, device="cuda").device == torch.device("cuda:1")
    assert StreamingSession(on_gpu1).device == torch.device("cuda:1")
    with pytest.raises(ValueError, match="differs from the model's device cuda:1"):
        StreamingSession(on_gpu1, device="cuda:0")


def test_a_failed_step_blocks_the_session_until_reset(model, images, ref):
    s = StreamingSession(model)
    s.step(images[0])
    layer = s.cache.global_layers[2]

    def oom(q):
        raise RuntimeError("CUDA out of memory")

    layer.after_attention = oom  # fails half-way through the forward: layers 0-1 already hold frame 1
    with pytest.raises(RuntimeError, match="out of memory"):
        s.step(images[1])
    del layer.after_attention
    with pytest.raises(RuntimeError, match=r"earlier step of this session failed \(RuntimeError: CUDA out of "
                                           r"memory\).*reset\(\)"):
        s.step(images[1])
    s.reset()
    r = s.step(images[0])  # a clean new stream: the official frame 0 again
    assert r.frame_index == 0 and _rel_err(r.depth[..., None], ref["depth"][0]) <= REL_TOL


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("kv_bits", [4, 16])
def test_steady_state_step_does_not_sync_with_the_host(kv_bits):
    """Once a bounded cache is full, a frame of B sessions runs without one host synchronisation."""
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.compile import steady_state_frames
    from xstreamvggt.weights import ModelSource

    model = ModelSource(random_preset="tiny").load("cuda", dtype="bfloat16")
    cache = CacheConfig(policy="xstream", max_tokens=64, kv_bits=kv_bits, group_size=16, pool_size=4)
    caches = [StreamingSession(model, cache).cache for _ in range(2)]
    images = torch.rand(2, 3, 28, 42, device="cuda")
    for _ in range(steady_state_frames(model.cfg, cache, 28, 42)):
        model.step(images, caches, dtype=torch.bfloat16)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = model.step(images, caches, dtype=torch.bfloat16)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert out.depth.shape == (2, 28, 42, 1) and bool(torch.isfinite(out.depth).all())


def test_compile_step_is_one_per_model_and_picks_the_device_mode(model):
    """Bookkeeping only (torch.compile is lazy: nothing compiles until a frame runs)."""
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.compile import compile_step, compiled_step_of, default_mode, steady_state_frames
    from xstreamvggt.config import ModelConfig
    from xstreamvggt.model.streamvggt import build_model

    assert default_mode(torch.device("cuda", 0)) == "reduce-overhead" and default_mode(torch.device("cpu")) == "default"
    fresh = build_model(ModelConfig.preset("tiny"))
    assert compiled_step_of(fresh) is None
    s = StreamingSession(fresh, compile=True)
    compiled = compiled_step_of(fresh)
    assert compiled is not None and compiled.mode == "default" and compile_step(fresh) is compiled
    assert "_xsv_compiled_step" not in dict(fresh.named_modules()) and s.dtype == torch.float32
    with pytest.raises(ValueError, match="already compiled with mode 'default'"):
        compile_step(fresh, mode="max-autotune")
    assert compiled_step_of(model) is None  # other models are not affected
    # frames until a bounded cache is full, plus two steady-state frames (tiny at 28x42: 11 tokens); the
    # camera trunk gains 4 tokens a frame and fills last
    assert steady_state_frames(fresh.cfg, CacheConfig(max_tokens=64), 28, 42, camera=False) == 6 + 2
    assert steady_state_frames(fresh.cfg, CacheConfig(max_tokens=64), 28, 42) == 16 + 2
    assert steady_state_frames(fresh.cfg, CacheConfig(max_tokens=16), 518, 518) == 4 + 2
    assert steady_state_frames(fresh.cfg, FULL, 28, 42) == 3


INDUCTOR = pytest.mark.skipif(not os.environ.get("XSV_TEST_INDUCTOR"),
                              reason="a CPU inductor compile takes minutes on 2 cores: XSV_TEST_INDUCTOR=1 runs it")


def _small_compile_model():
    from xstreamvggt.config import ModelConfig
    from xstreamvggt.model.streamvggt import build_model

    tiny = ModelConfig.preset("tiny")  # fewer DINO and camera-trunk blocks: fewer graphs to compile
    cfg = tiny.with_(dino=replace(tiny.dino, depth=1), camera_head=replace(tiny.camera_head, trunk_depth=1))
    torch.manual_seed(0)
    return build_model(cfg)


def _close(got, expected, where) -> None:
    for key in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
        a, b = np.asarray(getattr(got, key)), np.asarray(getattr(expected, key))
        assert np.abs(a - b).max() <= 1e-4 * max(1.0, float(np.abs(b).max())), (where, key)


@pytest.mark.slow
@pytest.mark.parametrize(("backend", "bits"), [
    ("aot_eager", 4),
    pytest.param("inductor", 16, marks=INDUCTOR),
])
def test_compiled_step_matches_eager_on_cpu(backend, bits):
    """torch.compile of the step of a bounded cache on CPU: one bucket (1 session, 28x42), frames until
    the cache is full and past it (global and camera-trunk prunes), outputs equal to eager within float
    tolerance over the whole stream. aot_eager checks the capture (dynamo + AOT autograd) on the INT4
    cache, bit for bit in effect; inductor adds the generated kernels, on the 16-bit cache (an INT4 cache
    turns their last-bit differences into different codes: see the per-step test below). Minutes on a
    small CPU."""
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.compile import compile_step, steady_state_frames

    model = _small_compile_model()
    cache = CacheConfig(policy="xstream", max_tokens=16, kv_bits=bits, group_size=16, pool_size=4)
    frames = steady_state_frames(model.cfg, cache, 28, 42)
    images = torch.rand(frames, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    eager = StreamingSession(model, cache)
    expected = [eager.step(f) for f in images]
    compile_step(model, backend=backend)
    compiled = StreamingSession(model, cache, compile=True)
    for i, frame in enumerate(images):
        got = compiled.step(frame)
        _close(got, expected[i], i)
        assert got.cache_len_global == expected[i].cache_len_global
    assert compile_step(model).buckets[(1, 28, 42)].frames == frames
    assert expected[-1].cache_len_global == expected[-2].cache_len_global  # the last frames: steady state


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=INDUCTOR)])
def test_compiled_int4_step_matches_eager_from_the_same_cache(backend):
    """The compiled step on the INT4 cache, one step at a time from the same cache state (a copy of the eager
    stream's caches before each frame): outputs within float tolerance of eager on every frame, prunes
    included. Over a whole stream the two drift apart by more than that (pose_enc ~1e-2 on this random
    model): inductor's kernels round the new values differently in the last bit, and where a value sits on
    a quantization boundary its code (or its group's float16 scale) comes out one step apart, which later
    frames read. The 16-bit cache, with no quantizer, matches over the whole stream (test above)."""
    import copy

    from torch._dynamo.utils import counters

    from xstreamvggt.cache import CacheConfig, build_stream_cache
    from xstreamvggt.compile import compile_step, steady_state_frames

    model = _small_compile_model()
    cache_cfg = CacheConfig(policy="xstream", max_tokens=16, kv_bits=4, group_size=16, pool_size=4)
    frames = steady_state_frames(model.cfg, cache_cfg, 28, 42)
    images = torch.rand(frames + 2, 1, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    torch._dynamo.reset()  # compile here: graphs of an earlier test of the same shapes would serve otherwise
    start = counters["stats"]["unique_graphs"]
    compiled = compile_step(model, backend=backend)
    caches = [build_stream_cache(model.cfg, cache_cfg)]
    graphs = []
    for i in range(frames + 2):
        twin = copy.deepcopy(caches)
        expected = model.step(images[i], caches)
        got = compiled(images[i], twin)
        _close(got, expected, i)
        assert [c.global_lengths() for c in twin] == [c.global_lengths() for c in caches]
        graphs.append(counters["stats"]["unique_graphs"])
    assert caches[0].camera_layers[0].prune_count >= 2 and caches[0].global_layers[0].prune_count >= 2
    # past the steady state the copies run through the graphs already compiled (no eager fallback)
    assert graphs[-1] == graphs[frames - 1] > start
