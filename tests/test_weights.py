"""Checkpoint loading: manifest of the full-size model, strict checks, safe unpickling, hub ids."""

from __future__ import annotations

import json
import logging
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from xstreamvggt.config import ModelConfig
from xstreamvggt.model.streamvggt import build_model
from xstreamvggt.weights import WeightsError, is_hub_id, load_model, load_state_dict

from conftest import REFERENCE


@pytest.fixture(scope="module")
def tiny_sd(tiny_dir):
    return load_file(str(tiny_dir / "weights.safetensors"))


@pytest.fixture(scope="module")
def tiny_cfg(tiny_dir):
    return ModelConfig.from_json_file(tiny_dir / "config.json")


def test_full_model_on_meta_matches_official_manifest():
    manifest = json.loads((REFERENCE / "manifest_streamvggt.json").read_text())
    model = build_model(ModelConfig.preset("streamvggt-1b"), meta=True)
    sd = model.state_dict()
    assert all(t.device.type == "meta" for t in sd.values())
    ours = [(k, list(t.shape), str(t.dtype).removeprefix("torch.")) for k, t in sd.items()]
    theirs = [(e["key"], e["shape"], e["dtype"]) for e in manifest["entries"]]
    for i, (a, b) in enumerate(zip(ours, theirs)):
        assert a == b, f"entry {i}: ours {a} vs official {b}"
    assert len(ours) == len(theirs) == manifest["num_state_dict_entries"]
    assert sum(t.numel() for t in sd.values()) == manifest["total_parameters"]
    non_persistent = {f"aggregator.{n}" for n, _ in model.aggregator.named_buffers() if n.startswith("_resnet")}
    assert non_persistent == set(manifest["non_persistent_buffers_not_in_state_dict"])


def test_tiny_model_loads_strictly_in_official_key_order(tiny_dir, tiny_sd, tiny_cfg):
    model = load_model(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors")
    sd = model.state_dict()
    order = json.loads((tiny_dir / "config.json").read_text())["model"]["state_dict_keys_in_order"]
    assert list(sd) == order
    for k, t in tiny_sd.items():
        assert torch.equal(sd[k], t), k
    assert all(t.device.type == "cpu" for t in sd.values()) and not model.training
    assert model.unused_checkpoint_keys == []


@pytest.mark.parametrize("wrap", ["plain", "model", "state_dict", "module_prefix"])
def test_pth_checkpoints_and_their_wrappers(tmp_path, tiny_sd, tiny_cfg, wrap):
    sd = dict(tiny_sd)
    obj = {"plain": sd, "model": {"model": sd, "epoch": 3}, "state_dict": {"state_dict": sd},
           "module_prefix": {f"module.{k}": v for k, v in sd.items()}}[wrap]
    path = tmp_path / "ckpt.pth"
    torch.save(obj, path)
    model = load_model(checkpoint=path, model_config=tiny_cfg)
    key = "aggregator.camera_token"
    assert torch.equal(model.state_dict()[key], sd[key])


def _write_variant(tmp_path: Path, sd: dict, name: str) -> Path:
    path = tmp_path / f"{name}.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    return path


def test_mismatch_names_first_missing_unexpected_and_misshaped(tmp_path, tiny_sd, tiny_cfg):
    sd = dict(tiny_sd)
    sd.pop("camera_head.trunk.0.attn.qkv.weight")
    sd["aggregator.some_new_thing"] = torch.zeros(3)
    sd["depth_head.norm.weight"] = torch.zeros(7)
    path = _write_variant(tmp_path, sd, "bad")
    with pytest.raises(WeightsError) as e:
        load_model(model_config=tiny_cfg, weights=path)
    msg = str(e.value)
    assert "1 missing (first: camera_head.trunk.0.attn.qkv.weight)" in msg
    assert "1 unexpected (first: aggregator.some_new_thing)" in msg
    assert "depth_head.norm.weight: checkpoint [7], model [256]" in msg


def test_only_shape_mismatch(tmp_path, tiny_sd, tiny_cfg):
    sd = dict(tiny_sd)
    sd["aggregator.camera_token"] = torch.zeros(1, 2, 1, 64)
    with pytest.raises(WeightsError, match=r"wrong shape .*aggregator.camera_token: checkpoint \[1, 2, 1, 64\]"):
        load_model(model_config=tiny_cfg, weights=_write_variant(tmp_path, sd, "shape"))


def test_track_head_weights_are_reported_unused_not_dropped(tmp_path, tiny_sd, tiny_cfg, caplog):
    sd = dict(tiny_sd)
    sd["track_head.feature_extractor.norm.weight"] = torch.ones(256)
    sd["track_head.tracker.proj.weight"] = torch.ones(10, 10)
    with caplog.at_level(logging.INFO, logger="xstreamvggt.weights"):
        model = load_model(model_config=tiny_cfg, weights=_write_variant(tmp_path, sd, "track"))
    assert sorted(model.unused_checkpoint_keys) == ["track_head.feature_extractor.norm.weight",
                                                    "track_head.tracker.proj.weight"]
    assert any("2 tensors (356 parameters)" in r.getMessage() and "track_head" in r.getMessage()
               for r in caplog.records)
    # any other stray key is still an error
    sd["point_head.extra"] = torch.ones(1)
    with pytest.raises(WeightsError, match="unexpected .first: point_head.extra"):
        load_model(model_config=tiny_cfg, weights=_write_variant(tmp_path, sd, "track2"))


class _Payload:
    """Unpickling this object opens (creates) a file: a stand-in for arbitrary code."""

    def __init__(self, target: str) -> None:
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_pickle_with_code_payload_is_refused_without_running(tmp_path):
    target = tmp_path / "created_by_payload"
    path = tmp_path / "evil.pth"
    torch.save({"weight": torch.zeros(2), "payload": _Payload(str(target))}, path)
    with pytest.raises(WeightsError, match="refusing to load"):
        load_state_dict(path)
    assert not target.exists()
    # the payload is real: an unrestricted unpickler would have created the file
    torch.load(path, weights_only=False)
    assert target.exists()


def test_raw_pickle_payload_is_refused(tmp_path):
    target = tmp_path / "created"
    path = tmp_path / "evil.pt"
    path.write_bytes(pickle.dumps(_Payload(str(target)), protocol=2))
    with pytest.raises(WeightsError, match="refusing to load"):
        load_state_dict(path)
    assert not target.exists()


def test_unreadable_and_non_state_dict_files(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        load_state_dict(tmp_path / "nope.pth")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(WeightsError, match="cannot read safetensors"):
        load_state_dict(junk)
    lst = tmp_path / "list.pth"
    torch.save([1, 2, 3], lst)
    with pytest.raises(WeightsError, match="no state_dict"):
        load_state_dict(lst)
    with pytest.raises(WeightsError, match="model_config"):
        load_model(weights=lst)


def test_hub_id_detection(tmp_path):
    assert is_hub_id("lch01/StreamVGGT") and is_hub_id("facebook/VGGT-1B:model.pt")
    assert not is_hub_id("weights/model.pth") and not is_hub_id("model.safetensors")
    existing = tmp_path / "a"
    existing.mkdir()
    assert not is_hub_id(str(existing))


@pytest.mark.slow
def test_offline_hub_download_gives_one_clear_message(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    code = ("from xstreamvggt.weights import resolve_checkpoint, WeightsError\n"
            "try:\n    resolve_checkpoint('lch01/StreamVGGT')\n"
            "except WeightsError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    msg = out.stdout
    assert msg.startswith("ERR ") and msg.count("\n") == 1, msg
    assert "checkpoints.pth" in msg and "lch01/StreamVGGT" in msg
    assert "https://huggingface.co/lch01/StreamVGGT/resolve/main/checkpoints.pth" in msg
    assert "--checkpoint" in msg and str(tmp_path / "hf") in msg


_NO_DNS = ("import socket\n"
           "def _no_dns(*a, **k):\n    raise socket.gaierror(-2, 'Name or service not known')\n"
           "socket.getaddrinfo = _no_dns\n")


@pytest.mark.slow
def test_unresolvable_hub_uses_the_cache_without_retries(tmp_path):
    """Offline (the hub's host name does not resolve), a cached checkpoint loads and a missing one fails
    with our message, both at once: none of huggingface_hub's ~25 s of retries first."""
    snapshot = tmp_path / "hf" / "hub" / "models--lch01--StreamVGGT" / "snapshots" / "0123abc"
    snapshot.mkdir(parents=True)
    (snapshot / "checkpoints.pth").write_bytes(b"cached")
    (tmp_path / "hf" / "hub" / "models--lch01--StreamVGGT" / "refs").mkdir()
    (tmp_path / "hf" / "hub" / "models--lch01--StreamVGGT" / "refs" / "main").write_text("0123abc")
    env = {k: v for k, v in os.environ.items() if k.lower() not in ("https_proxy", "http_proxy", "all_proxy")}
    env.update(HF_HOME=str(tmp_path / "hf"))
    env.pop("HF_HUB_OFFLINE", None)
    code = _NO_DNS + ("from xstreamvggt.weights import resolve_checkpoint\n"
                      "print(resolve_checkpoint('lch01/StreamVGGT'))\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(snapshot / "checkpoints.pth")
    assert "Retrying" not in out.stderr and "thrown while requesting" not in out.stderr, out.stderr

    env.update(HF_HOME=str(tmp_path / "empty"))  # not cached: our one message, at once
    code = _NO_DNS + ("from xstreamvggt.weights import resolve_checkpoint, WeightsError\n"
                      "try:\n    resolve_checkpoint('lch01/StreamVGGT')\n"
                      "except WeightsError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ERR cannot download checkpoints.pth") and out.stdout.count("\n") == 1, out.stdout
    assert "Retrying" not in out.stderr and "thrown while requesting" not in out.stderr, out.stderr


def test_hub_resolves_is_false_only_without_a_name_and_without_a_proxy(monkeypatch):
    import socket

    from xstreamvggt.weights import hub_resolves

    for v in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(v, raising=False)
    asked = []

    def no_dns(host, *args, **kwargs):
        asked.append(host)
        raise socket.gaierror(-2, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", no_dns)
    assert not hub_resolves("https://huggingface.co") and asked == ["huggingface.co"]
    monkeypatch.setenv("HTTPS_PROXY", "http://proxy.internal:3128")  # the proxy resolves it, not this host
    assert hub_resolves("https://huggingface.co") and asked == ["huggingface.co"]
    monkeypatch.delenv("HTTPS_PROXY")
    monkeypatch.setattr(socket, "getaddrinfo", lambda *a, **k: [(socket.AF_INET, socket.SOCK_STREAM, 6, "", ("10.0.0.1", 443))])
    assert hub_resolves("https://hf-mirror.internal")


def test_params_on_meta_keeps_buffers_real_for_assign_loading():
    """How load_model avoids a second 5 GB copy: parameters on meta, buffers (ImageNet mean/std) real."""
    model = build_model(ModelConfig.preset("streamvggt-1b"), meta="params")
    assert all(p.device.type == "meta" for p in model.parameters())
    buffers = dict(model.named_buffers())
    assert buffers and all(b.device.type == "cpu" for b in buffers.values())
    torch.testing.assert_close(buffers["aggregator._resnet_mean"].flatten(), torch.tensor([0.485, 0.456, 0.406]))


def test_serving_loads_leave_the_track_head_out_and_report_its_weights(tmp_path, tiny_cfg):
    """A checkpoint with a track head loads fully into the library model, and without the track
    head (its weights reported unused, none dropped silently) through `ModelSource`."""
    from safetensors.torch import save_file

    from xstreamvggt.config import TrackHeadConfig
    from xstreamvggt.model.streamvggt import build_model
    from xstreamvggt.weights import ModelSource

    cfg = tiny_cfg.with_(track_head=TrackHeadConfig(dim_in=256, features=16, hidden_size=64))
    full = build_model(cfg)
    sd = {k: v.contiguous() for k, v in full.state_dict().items()}
    weights = tmp_path / "with_track.safetensors"
    save_file(sd, str(weights))
    config = tmp_path / "with_track.json"
    config.write_text(json.dumps(cfg.to_dict()))

    with_track = load_model(model_config=config, weights=weights, track_head=True)
    assert with_track.track_head is not None and with_track.unused_checkpoint_keys == []
    served = ModelSource(model_config=config, weights=weights).load("cpu")
    assert served.track_head is None
    track_keys = sorted(k for k in sd if k.startswith("track_head."))
    assert track_keys and sorted(served.unused_checkpoint_keys) == track_keys
    for k, v in served.state_dict().items():
        assert torch.equal(v, sd[k]), k


def test_load_model_leaves_the_track_head_out_by_default(tmp_path, tiny_cfg):
    """Opt-in track head: the official key names load with it, and are skipped (listed) without it."""
    from safetensors.torch import save_file

    from xstreamvggt.config import TrackHeadConfig
    from xstreamvggt.model.streamvggt import build_model

    cfg = tiny_cfg.with_(track_head=TrackHeadConfig(dim_in=256, features=16, hidden_size=64))
    sd = {k: v.contiguous() for k, v in build_model(cfg).state_dict().items()}
    weights = tmp_path / "with_track.safetensors"
    save_file(sd, str(weights))
    default = load_model(model_config=cfg, weights=weights)
    assert default.track_head is None
    assert not any(k.startswith("track_head.") for k in default.state_dict())
    assert sorted(default.unused_checkpoint_keys) == sorted(k for k in sd if k.startswith("track_head."))
    opted = load_model(model_config=cfg, weights=weights, track_head=True)
    assert opted.track_head is not None and opted.unused_checkpoint_keys == []
    assert torch.equal(opted.state_dict()["track_head.feature_extractor.norm.weight"],
                       sd["track_head.feature_extractor.norm.weight"])


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_load_stores_aggregator_matmul_weights_in_half(tiny_dir, dtype):
    from torch import nn

    from xstreamvggt.precision import model_dtype, weight_bytes

    cfg, path = tiny_dir / "config.json", tiny_dir / "weights.safetensors"
    fp32 = load_model(model_config=cfg, weights=path)
    half = load_model(model_config=cfg, weights=path, dtype=str(dtype).removeprefix("torch."))
    assert model_dtype(fp32) == torch.float32 and model_dtype(half) == dtype
    matmul = {f"aggregator.{m}.{p}" for m, mod in half.aggregator.named_modules()
              if isinstance(mod, (nn.Linear, nn.Conv2d)) for p, _ in mod.named_parameters(recurse=False)}
    assert "aggregator.global_blocks.0.attn.qkv.weight" in matmul
    assert "aggregator.patch_embed.patch_embed.proj.weight" in matmul
    ref = fp32.state_dict()
    for name, p in half.named_parameters():
        if name in matmul:
            assert p.dtype == dtype, name
            assert torch.equal(p, ref[name].to(dtype)), name  # rounded once, at load
        else:  # norms, LayerScales, learned tokens, positional table, all heads
            assert p.dtype == torch.float32, name
            assert torch.equal(p, ref[name]), name
    for name in ("aggregator.global_blocks.0.norm1.weight", "aggregator.frame_blocks.0.ls1.gamma",
                 "aggregator.camera_token", "aggregator.patch_embed.pos_embed", "camera_head.trunk.0.attn.qkv.weight",
                 "depth_head.projects.0.weight"):
        assert dict(half.named_parameters())[name].dtype == torch.float32, name
    n_half = sum(ref[k].numel() for k in matmul)
    assert weight_bytes(half) == {torch.float32: sum(p.numel() for p in fp32.parameters()) * 4 - n_half * 4,
                                  dtype: n_half * 2}


def test_model_source_loads_in_the_requested_dtype_without_track_head(tiny_dir):
    from xstreamvggt.precision import model_dtype
    from xstreamvggt.weights import ModelSource

    assert ModelSource(random_preset="tiny").load("cpu", dtype="bfloat16").aggregator.frame_blocks[0].attn.qkv \
        .weight.dtype == torch.bfloat16
    served = ModelSource(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors")
    assert model_dtype(served.load("cpu", dtype="float16")) == torch.float16
    assert model_dtype(served.load("cpu")) == torch.float32
    with pytest.raises(ValueError, match="unsupported dtype"):
        served.load("cpu", dtype="int8")


@pytest.mark.parametrize("content,kind", [
    (b"junk\n", "KeyError"),  # `echo junk > junk.pth`: torch's legacy reader raises KeyError: 174812789
    (b"\x80\x02.", "IndexError"),
    (b"\x80\x02\x86", "IndexError"),
    (b"", "empty"),
    (b"PK\x03\x04" + bytes(64), "zip"),
])
def test_corrupt_pth_is_one_weights_error(tmp_path, content, kind):
    path = tmp_path / "junk.pth"
    path.write_bytes(content)
    with pytest.raises(WeightsError, match=r"^cannot read checkpoint .*junk\.pth: ") as e:
        load_state_dict(path)
    assert "\n" not in str(e.value)
    if kind in ("KeyError", "IndexError"):
        assert "not a PyTorch checkpoint" in str(e.value) and kind in str(e.value)
    if kind == "empty":
        assert "empty or truncated" in str(e.value)


def test_corrupt_checkpoint_on_the_command_line_is_one_line(tmp_path, tiny_dir, capsys):
    from xstreamvggt.cli import main

    junk = tmp_path / "junk.pth"
    junk.write_text("junk\n")
    rc = main(["reconstruct", str(tiny_dir / "inputs.npz"), "--checkpoint", str(junk),
               "--model-config", str(tiny_dir / "config.json"), "--out", str(tmp_path / "o.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot read checkpoint" in err and "Traceback" not in err, err
    assert err.count("\n") == 1, err


def test_refusing_a_protocol_4_pickle_prints_no_torch_warning(tmp_path):
    import warnings

    target = tmp_path / "created"
    path = tmp_path / "evil.pth"
    path.write_bytes(pickle.dumps({"w": _Payload(str(target))}, protocol=4))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(WeightsError, match="refusing to load"):
            load_state_dict(path)
    assert not target.exists()
    assert [str(w.message) for w in caught] == []


def test_model_docs_state_the_track_head_default_of_load_model():
    import inspect

    assert inspect.signature(load_model).parameters["track_head"].default is False
    text = " ".join((Path(__file__).parents[1] / "docs" / "model.md").read_text().split())
    assert "from Python builds it by default" not in text
    assert "`load_model(...)` from Python (`track_head=False`)" in text
    assert "`load_model(..., track_head=True)`" in text
