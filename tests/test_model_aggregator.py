"""The aggregator reproduces the official StreamVGGT aggregator on the tiny reference model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from xstreamvggt.cache import FULL, build_stream_cache
from xstreamvggt.config import ModelConfig
from xstreamvggt.model.aggregator import Aggregator

from conftest import REFERENCE

PREFIX = "aggregator."
REL_TOL = 1e-5  # README: a correct float32 reimplementation lands within a few 1e-6 of the max


def _rel_err(ours: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(ours - ref).max() / np.abs(ref).max())


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    cfg = ModelConfig.from_json_file(tiny_dir / "config.json")
    weights = load_file(str(tiny_dir / "weights.safetensors"))
    agg = Aggregator(cfg).eval()
    agg.load_state_dict({k[len(PREFIX):]: v for k, v in weights.items() if k.startswith(PREFIX)}, strict=True)
    images = torch.from_numpy(np.load(tiny_dir / "inputs.npz")["images"])
    ref = dict(np.load(tiny_dir / "outputs_full.npz"))
    return cfg, agg, images, ref


def _stream(cfg, agg, frames):
    """Run frames [S, 3, H, W] through one stream; returns per-frame (tokens [L,P,2C], dino, lengths)."""
    cache = build_stream_cache(cfg, FULL)
    out = []
    with torch.no_grad():
        for frame in frames:
            tokens, start, dino = agg.forward_step(frame[None], [cache], return_patch_tokens=True)
            cache.frames_seen += 1
            out.append((torch.stack(tokens, 1)[0].numpy(), dino[0].numpy(), cache.global_lengths(), start))
    return out


def test_tiny_state_dict_matches_reference_order_and_shapes(tiny, tiny_dir):
    cfg, agg, _, _ = tiny
    order = json.loads((tiny_dir / "config.json").read_text())["model"]["state_dict_keys_in_order"]
    weights = load_file(str(tiny_dir / "weights.safetensors"))
    expected = [k[len(PREFIX):] for k in order if k.startswith(PREFIX)]
    sd = agg.state_dict()
    assert list(sd) == expected
    for k, v in sd.items():
        assert tuple(v.shape) == tuple(weights[PREFIX + k].shape), k
    assert "_resnet_mean" not in sd and "_resnet_std" not in sd  # non-persistent, as upstream


def test_full_size_on_meta_matches_manifest():
    manifest = json.loads((REFERENCE / "manifest_streamvggt.json").read_text())
    expected = [(e["key"][len(PREFIX):], tuple(e["shape"])) for e in manifest["entries"] if e["key"].startswith(PREFIX)]
    with torch.device("meta"):
        agg = Aggregator(ModelConfig.preset("streamvggt-1b"))
    sd = agg.state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == expected
    assert all(v.is_meta for v in sd.values())
    n_params = sum(p.numel() for p in agg.parameters())
    assert n_params == manifest["state_dict_elements_by_top_module"]["aggregator"] == 909_112_320


def test_streaming_matches_official_full_mode(tiny):
    cfg, agg, images, ref = tiny
    results = _stream(cfg, agg, images)
    errs_tok, errs_dino = [], []
    for s, (tokens, dino, lengths, start) in enumerate(results):
        assert start == 5
        assert tokens.shape == ref["agg_tokens"][s].shape
        errs_tok.append(_rel_err(tokens, ref["agg_tokens"][s]))
        errs_dino.append(_rel_err(dino, ref["dino_patch_tokens"][s]))
        assert lengths == ref["cache_len_global"][s].tolist()
    print(f"max rel err agg_tokens {max(errs_tok):.2e}, dino_patch_tokens {max(errs_dino):.2e}")
    assert max(errs_tok) <= REL_TOL, errs_tok
    assert max(errs_dino) <= REL_TOL, errs_dino


def test_frame_zero_and_later_token_variants_are_used(tiny):
    """Frame 0 uses variant 0 of the camera/register tokens, later frames variant 1."""
    cfg, agg, images, ref = tiny
    cache = build_stream_cache(cfg, FULL)
    cache.frames_seen = 1  # pretend an earlier frame: frame 0 now gets the wrong variant
    with torch.no_grad():
        tokens, _ = agg.forward_step(images[:1], [cache])
    assert _rel_err(torch.stack(tokens, 1)[0].numpy(), ref["agg_tokens"][0]) > 1e-2


@pytest.mark.slow
def test_batch_of_streams_equals_separate_runs(tiny):
    """Two streams at different positions (frame 0 vs frame 3) in one batched call."""
    cfg, agg, images, _ = tiny
    sep_a = _stream(cfg, agg, images[:1])  # stream A: its first frame
    sep_b = _stream(cfg, agg, images.flip(0)[:4])  # stream B: 3 earlier frames then one more

    cache_a = build_stream_cache(cfg, FULL)
    cache_b = build_stream_cache(cfg, FULL)
    with torch.no_grad():
        for frame in images.flip(0)[:3]:
            agg.forward_step(frame[None], [cache_b])
            cache_b.frames_seen += 1
        batch = torch.stack([images[0], images.flip(0)[3]])
        tokens, _, dino = agg.forward_step(batch, [cache_a, cache_b], return_patch_tokens=True)
    tokens = torch.stack(tokens, 1).numpy()
    for b, sep in enumerate((sep_a[-1], sep_b[-1])):
        assert _rel_err(tokens[b], sep[0]) < 1e-6
        assert _rel_err(dino[b].numpy(), sep[1]) < 1e-6
    assert cache_a.global_lengths() == [40] * 4 and cache_b.global_lengths() == [160] * 4


@pytest.mark.parametrize("shape", [(1, 3, 70, 97), (1, 3, 69, 98), (1, 4, 70, 98), (3, 70, 98)])
def test_bad_image_shapes_raise_value_error(tiny, shape):
    cfg, agg, _, _ = tiny
    with pytest.raises(ValueError, match="patch size|\\[B, 3, H, W\\]"):
        agg.forward_step(torch.rand(shape), [build_stream_cache(cfg, FULL)])


def test_cache_count_must_match_batch(tiny):
    cfg, agg, images, _ = tiny
    with pytest.raises(ValueError, match="caches"):
        agg.forward_step(images[:2], [build_stream_cache(cfg, FULL)])


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_cpu_autocast_stays_close(tiny, dtype):
    """Reduced precision runs (CPU autocast here; CUDA uses the same code path)."""
    cfg, agg, images, ref = tiny
    cache = build_stream_cache(cfg, FULL)
    with torch.no_grad(), torch.autocast("cpu", dtype=dtype):
        for s in range(2):
            tokens, _ = agg.forward_step(images[s:s + 1], [cache])
            cache.frames_seen += 1
            err = _rel_err(torch.stack(tokens, 1)[0].float().numpy(), ref["agg_tokens"][s])
            assert tokens[0].dtype == torch.float32  # residual stream stays float32, as upstream
            assert err < 3e-2, err
    assert cache.global_lengths() == [80] * 4


def test_positional_table_kept_for_native_grid(tiny):
    _, agg, _, _ = tiny
    dino = agg.patch_embed
    assert torch.equal(dino.interpolate_pos_encoding(37, 37), dino.pos_embed.float())
    resized = dino.interpolate_pos_encoding(5, 7)
    assert resized.shape == (1, 36, dino.pos_embed.shape[-1])
    assert torch.equal(resized[:, 0], dino.pos_embed[:, 0])  # cls keeps entry 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_cuda_autocast_stays_close(tiny, dtype):
    cfg, agg, images, ref = tiny
    agg_gpu = Aggregator(cfg).cuda().eval()
    agg_gpu.load_state_dict(agg.state_dict())
    cache = build_stream_cache(cfg, FULL, device="cuda")
    with torch.no_grad(), torch.autocast("cuda", dtype=dtype):
        for s in range(3):
            tokens, _ = agg_gpu.forward_step(images[s:s + 1].cuda(), [cache])
            cache.frames_seen += 1
            err = _rel_err(torch.stack(tokens, 1)[0].float().cpu().numpy(), ref["agg_tokens"][s])
            assert err < 3e-2, err
