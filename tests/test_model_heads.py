"""Camera, DPT and track heads against the official reference (tiny weights, aggregator tokens
recorded from the official streaming loop) and the full-size state_dict manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from xstreamvggt.cache import FULL, build_stream_cache
from xstreamvggt.config import ModelConfig, TrackHeadConfig
from xstreamvggt.model.camera_head import CameraHead
from xstreamvggt.model.dpt_head import DPTHead, ResidualConvUnit, uv_position_embedding
from xstreamvggt.model.track_head import CorrelationPyramid, TrackHead

from conftest import REFERENCE

REL_TOL = 1e-5  # max|ours - ref| <= REL_TOL * max|ref| (official float32 vs float64 is ~3e-6)
PATCH_START = 5


def rel_err(ours: torch.Tensor, ref: np.ndarray) -> float:
    return float(np.abs(ours.detach().numpy() - ref).max() / np.abs(ref).max())


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    from safetensors.torch import load_file

    cfg = ModelConfig.from_json_file(tiny_dir / "config.json")
    weights = load_file(str(tiny_dir / "weights.safetensors"))
    ref = dict(np.load(tiny_dir / "outputs_full.npz"))
    images = np.load(tiny_dir / "inputs.npz")["images"]
    keys_in_order = json.loads((tiny_dir / "config.json").read_text())["model"]["state_dict_keys_in_order"]
    return cfg, weights, ref, tuple(images.shape[-2:]), keys_in_order


def load_head(head: torch.nn.Module, name: str, weights: dict, keys_in_order: list[str]) -> torch.nn.Module:
    ours = [f"{name}.{k}" for k in head.state_dict()]
    assert ours == [k for k in keys_in_order if k.startswith(name + ".")], "state_dict keys/order differ"
    head.load_state_dict({k[len(name) + 1:]: v for k, v in weights.items() if k.startswith(name + ".")}, strict=True)
    return head.eval()


def layer_tokens(agg: np.ndarray, frames: slice) -> list[torch.Tensor]:
    """agg_tokens `[S, L, P, 2C]` -> per layer `[B, P, 2C]` for the chosen frames."""
    t = torch.from_numpy(agg[frames])
    return [t[:, layer] for layer in range(t.shape[1])]


@pytest.mark.parametrize("name, key", [("depth_head", "depth"), ("point_head", "world_points")])
def test_dpt_head_matches_reference_per_frame(tiny, name, key):
    cfg, weights, ref, image_hw, order = tiny
    head = load_head(DPTHead(getattr(cfg, name)), name, weights, order)
    assert image_hw == (70, 98)
    with torch.no_grad():
        for s in range(ref["agg_tokens"].shape[0]):
            preds, conf = head(layer_tokens(ref["agg_tokens"], slice(s, s + 1)), image_hw, PATCH_START)
            assert preds.shape == (1, 70, 98, ref[key].shape[-1]) and conf.shape == (1, 70, 98)
            assert rel_err(preds[0], ref[key][s]) <= REL_TOL
            assert rel_err(conf[0], ref[key + "_conf"][s]) <= REL_TOL


@pytest.mark.slow
def test_dpt_head_batch_and_chunking_give_the_same_numbers(tiny):
    cfg, weights, ref, image_hw, order = tiny
    head = load_head(DPTHead(cfg.point_head), "point_head", weights, order)
    with torch.no_grad():
        whole, whole_conf = head(layer_tokens(ref["agg_tokens"], slice(None)), image_hw, PATCH_START)
        chunked, chunked_conf = head(layer_tokens(ref["agg_tokens"], slice(None)), image_hw, PATCH_START,
                                     frames_chunk_size=4)
    assert whole.shape == (6, 70, 98, 3)
    assert rel_err(whole, ref["world_points"]) <= REL_TOL
    assert rel_err(whole_conf, ref["world_points_conf"]) <= REL_TOL
    torch.testing.assert_close(chunked, whole, rtol=0, atol=0)
    torch.testing.assert_close(chunked_conf, whole_conf, rtol=0, atol=0)


def test_camera_head_streams_reference_with_its_cache(tiny):
    cfg, weights, ref, _, order = tiny
    head = load_head(CameraHead(cfg.camera_head), "camera_head", weights, order)
    cache = build_stream_cache(cfg, FULL)
    agg = torch.from_numpy(ref["agg_tokens"])
    with torch.no_grad():
        for s in range(agg.shape[0]):
            iters = head.forward_step(agg[s:s + 1, -1], [cache])
            cache.frames_seen += 1
            assert len(iters) == 4 and iters[-1].shape == (1, 9)
            assert rel_err(torch.stack(iters, dim=1)[0], ref["pose_enc_iters"][s]) <= REL_TOL
            assert rel_err(iters[-1][0], ref["pose_enc"][s]) <= REL_TOL
            assert cache.camera_lengths() == list(ref["cache_len_camera"][s])
    assert cache.camera_lengths() == [24, 24]


@pytest.mark.slow
def test_camera_head_keeps_batched_streams_apart(tiny):
    """Two streams in one batch: stream 0 runs the reference sequence, stream 1 starts two
    frames later on the same frames; each must match a stream run on its own."""
    cfg, weights, ref, _, order = tiny
    head = load_head(CameraHead(cfg.camera_head), "camera_head", weights, order)
    agg = torch.from_numpy(ref["agg_tokens"])
    solo = build_stream_cache(cfg, FULL)
    a, b = build_stream_cache(cfg, FULL), build_stream_cache(cfg, FULL)
    with torch.no_grad():
        solo_out = [head.forward_step(agg[s:s + 1, -1], [solo])[-1] for s in range(4)]
        for s in range(2):
            out = head.forward_step(agg[s:s + 1, -1], [a])[-1]
            assert rel_err(out[0], ref["pose_enc"][s]) <= REL_TOL
        for s in range(2, 6):
            out = head.forward_step(torch.cat([agg[s:s + 1, -1], agg[s - 2:s - 1, -1]]), [a, b])[-1]
            assert rel_err(out[0], ref["pose_enc"][s]) <= REL_TOL
            assert rel_err(out[1], solo_out[s - 2][0].numpy()) <= REL_TOL
    assert a.camera_lengths() == [24, 24] and b.camera_lengths() == [16, 16]


def test_camera_head_rejects_mismatched_caches(tiny):
    cfg, weights, ref, _, order = tiny
    head = CameraHead(cfg.camera_head)
    tokens = torch.from_numpy(ref["agg_tokens"][:2, -1])
    with pytest.raises(ValueError, match="stream caches"):
        head.forward_step(tokens, [build_stream_cache(cfg, FULL)])


def test_dpt_head_rejects_a_wrong_image_size(tiny):
    cfg, _, ref, _, _ = tiny
    head = DPTHead(cfg.depth_head)
    with pytest.raises(ValueError, match="patch tokens"):
        head(layer_tokens(ref["agg_tokens"], slice(0, 1)), (84, 98), PATCH_START)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        head(layer_tokens(ref["agg_tokens"], slice(0, 1)), (71, 98), PATCH_START)


def test_residual_unit_skip_carries_the_rectified_input():
    torch.manual_seed(0)
    unit = ResidualConvUnit(4)
    x = torch.randn(1, 4, 5, 6)
    branch = unit.conv2(torch.relu(unit.conv1(torch.relu(x))))
    torch.testing.assert_close(unit(x), branch + torch.relu(x))
    assert not torch.allclose(unit(x), branch + x)  # x has negatives: the quirk matters


def test_uv_embedding_layout():
    emb = uv_position_embedding(16, 5, 7, 98 / 70, torch.float32, torch.device("cpu"))
    assert emb.shape == (16, 5, 7) and emb.dtype == torch.float32
    # first half depends on the column only, second half on the row only
    assert torch.equal(emb[:8], emb[:8, :1].expand(-1, 5, -1))
    assert torch.equal(emb[8:], emb[8:, :, :1].expand(-1, -1, 7))
    # cosine channels of the lowest frequency at the centre (u = v = 0) are 0.1
    assert torch.allclose(emb[4, 2, 3], torch.tensor(0.1)) and torch.allclose(emb[12, 2, 3], torch.tensor(0.1))


@pytest.mark.parametrize("name", ["camera_head", "depth_head", "point_head", "track_head"])
def test_full_size_heads_match_the_manifest(name):
    manifest = json.loads((REFERENCE / "manifest_streamvggt.json").read_text())
    cfg = ModelConfig.preset("streamvggt-1b")
    build = {"camera_head": lambda: CameraHead(cfg.camera_head), "depth_head": lambda: DPTHead(cfg.depth_head),
             "point_head": lambda: DPTHead(cfg.point_head), "track_head": lambda: TrackHead(cfg.track_head)}[name]
    with torch.device("meta"):
        head = build()
    ours = [(f"{name}.{k}", list(v.shape)) for k, v in head.state_dict().items()]
    ref = [(e["key"], e["shape"]) for e in manifest["entries"] if e["key"].startswith(name + ".")]
    assert ours == ref
    assert sum(p.numel() for p in head.parameters()) == manifest["state_dict_elements_by_top_module"][name]


# ---------------------------------------------------------------- track head (no official outputs exist)

def small_track_head() -> TrackHead:
    torch.manual_seed(0)
    cfg = TrackHeadConfig(dim_in=64, features=16, hidden_size=32, corr_levels=3, corr_radius=2, iters=3)
    return TrackHead(cfg, out_channels=(8, 16, 32, 32), intermediate_layer_idx=(0, 1, 2, 3)).eval()


def track_inputs(dtype=torch.float32):
    g = torch.Generator().manual_seed(1)
    b, s, h, w = 2, 3, 56, 70
    p = PATCH_START + (h // 14) * (w // 14)
    tokens = [torch.randn(b, s, p, 64, generator=g, dtype=dtype) for _ in range(4)]
    queries = torch.rand(b, 7, 2, generator=g, dtype=dtype) * torch.tensor([w - 1, h - 1], dtype=dtype)
    return tokens, (h, w), queries


@pytest.mark.slow
def test_track_head_outputs_and_pinned_query_frame():
    head = small_track_head()
    tokens, hw, queries = track_inputs()
    with torch.no_grad():
        tracks, vis, conf = head(tokens, hw, PATCH_START, queries)
    assert len(tracks) == 3 and all(t.shape == (2, 3, 7, 2) for t in tracks)
    assert vis.shape == conf.shape == (2, 3, 7)
    assert ((vis > 0) & (vis < 1)).all() and ((conf > 0) & (conf < 1)).all()
    for t in tracks:  # frame 0 is the query itself, in input pixels
        torch.testing.assert_close(t[:, 0], queries)
    assert not torch.allclose(tracks[-1][:, 1:], queries[:, None].expand(-1, 2, -1, -1))


@pytest.mark.slow
def test_track_head_is_equivariant_to_query_order():
    head = small_track_head().double()
    tokens, hw, queries = track_inputs(torch.float64)
    perm = torch.tensor([3, 0, 6, 1, 5, 2, 4])
    with torch.no_grad():
        tracks, vis, _ = head(tokens, hw, PATCH_START, queries)
        tracks_p, vis_p, _ = head(tokens, hw, PATCH_START, queries[:, perm])
    torch.testing.assert_close(tracks_p[-1], tracks[-1][:, :, perm], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(vis_p, vis[:, :, perm], rtol=1e-9, atol=1e-9)


def test_correlation_window_order_and_scaling():
    g = torch.Generator().manual_seed(2)
    fmaps = torch.randn(1, 1, 4, 9, 11, generator=g)
    targets = torch.randn(1, 1, 1, 4, generator=g)
    pyramid = CorrelationPyramid(fmaps, levels=2, radius=1)
    x, y = 5.0, 4.0
    out = pyramid.sample(targets, torch.tensor([[[[x, y]]]]))
    assert out.shape == (1, 1, 1, 2 * 9)
    level0 = out[0, 0, 0, :9].reshape(3, 3)
    for i, dx in enumerate((-1, 0, 1)):      # x offset along the window's first axis
        for j, dy in enumerate((-1, 0, 1)):
            expected = (targets[0, 0, 0] @ fmaps[0, 0, :, int(y) + dy, int(x) + dx]) / 2.0
            torch.testing.assert_close(level0[i, j], expected)
