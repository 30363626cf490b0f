"""The closed-form budget: hand-checked numbers for the 1.2B model, real cache objects of the
1.2B model's shapes against it, and the `xstreamvggt budget` command."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from xstreamvggt.cache import CacheConfig, build_stream_cache, cache_budget
from xstreamvggt.cli import main
from xstreamvggt.config import ModelConfig

BIG = ModelConfig.preset("streamvggt-1b")
TPF = BIG.tokens_per_frame(392, 518)  # 1041


def test_tokens_per_frame_and_first_plus_current():
    assert TPF == 1041
    b = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=16), TPF)
    assert b.tokens == {"global": 2082, "camera": 2048}  # 2048 < 2 x 1041: frames 0 + current


def test_fp16_by_hand():
    b = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=16), TPF)
    glob = 24 * 2 * 16 * (2082 + 1041) * 64 * 2      # K+V, window = stored + current frame
    cam = 4 * 2 * 16 * (2048 + 1) * 128 * 2          # 1 token per refinement step
    assert b.parts == {"global.kv": glob, "camera.kv": cam}
    assert b.total_bytes == glob + cam


def test_int4_by_hand():
    b = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=4, group_size=64), TPF)
    S, H, D, L = 2082, 16, 64, 24
    groups = 2 * (S // 65) + 1
    assert b.parts["global.key_codes"] == L * H * S * D // 2
    assert b.parts["global.value_codes"] == L * H * S * D // 2
    assert b.parts["global.key_scales"] == L * 2 * H * groups * D * 2
    assert b.parts["global.value_scales"] == L * 2 * H * S * 1 * 2
    assert b.parts["global.key_residual"] == L * H * 63 * D * 2
    assert b.parts["global.value_residual"] == L * H * 63 * D * 2  # the residual tokens' values
    assert b.parts["workspace"] == 2 * H * (S + 1041) * D * 2
    assert sum(b.parts.values()) == b.total_bytes
    fp16 = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=16), TPF)
    glob16 = fp16.parts["global.kv"]
    glob4 = sum(v for k, v in b.parts.items() if k.startswith("global.")) + b.parts["workspace"]
    assert 3.5 < glob16 / glob4 < 4.5


def test_exact_special_tokens_by_hand():
    """5 special tokens (camera + 4 registers) per frame, one frame's worth per 1041 arena tokens:
    ceil(S / 1041) frames, K and V in fp16, plus a one-byte flag per arena slot."""
    on = CacheConfig("xstream", 2048, kv_bits=4, group_size=64, full_precision_special=True)
    b = cache_budget(BIG, on, TPF)
    S, H, D, L = 2082, 16, 64, 24
    assert BIG.num_special_tokens == 5
    assert b.parts["global.special_kv"] == L * 2 * H * (5 * 2) * D * 2
    assert b.parts["global.special_index"] == L * S
    off = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=4, group_size=64, full_precision_special=False), TPF)
    assert "global.special_kv" not in off.parts
    assert b.total_bytes - off.total_bytes == b.parts["global.special_kv"] + b.parts["global.special_index"]
    big = cache_budget(BIG, CacheConfig("xstream", 8192, kv_bits=4, full_precision_special=True), TPF)
    assert big.parts["global.special_kv"] == L * 2 * H * (5 * 8) * D * 2  # ceil(8192 / 1041) = 8 frames
    # the camera trunk has no special tokens, even quantized
    cam = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=4, quantize_camera=True,
                                        full_precision_special=True), TPF)
    assert "camera.special_kv" not in cam.parts and "camera.key_codes" in cam.parts


def test_full_needs_max_frames_and_grows_linearly():
    cfg = CacheConfig("full", kv_bits=16)
    with pytest.raises(ValueError, match="max_frames"):
        cache_budget(BIG, cfg, TPF)
    b1 = cache_budget(BIG, cfg, TPF, max_frames=1).total_bytes
    b10 = cache_budget(BIG, cfg, TPF, max_frames=10)
    # x1.5 geometric capacity: rows 1041, 2082, 3123, 4685, 7028, 10542 for the 10 x 1041 needed;
    # the camera trunk 1, 2, 3, 5, 8, 12, 18, 27, 41 for 40 steps
    assert b10.parts == {"global.kv": 24 * 2 * 16 * 10542 * 64 * 2, "camera.kv": 4 * 2 * 16 * 41 * 128 * 2}
    assert 10 * b1 <= b10.total_bytes <= 1.5 * 10 * b1  # linear within the growth factor
    assert 95e9 < cache_budget(BIG, cfg, TPF, max_frames=1000).total_bytes < 1.5 * 110e9  # ~100 MB a frame, x1.5


def test_bounded_budget_is_the_limit_of_the_per_frame_formula():
    for cfg in (CacheConfig("xstream", 4096, kv_bits=4), CacheConfig("sliding", 3000, kv_bits=2),
                CacheConfig("random", 2048, kv_bits=8, quantize_camera=True)):
        bound = cache_budget(BIG, cfg, TPF).total_bytes
        series = [cache_budget(BIG, cfg, TPF, max_frames=f).total_bytes for f in (1, 2, 5, 100, 2000)]
        assert series == sorted(series) and series[-1] == bound


@pytest.mark.slow
def test_real_caches_of_the_big_model_match_the_budget():
    cfg = CacheConfig("xstream", 2048, 16, kv_bits=4, group_size=64)
    sc = build_stream_cache(BIG, cfg, "cpu", torch.float16)
    g = torch.Generator().manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a shared 2-core box: one thread is faster
    for f in range(3):
        for layer in sc.global_layers:
            k = torch.randn(1, 16, TPF, 64, generator=g).half()
            layer.update(k, k)
            layer.after_attention(k)
        for layer in sc.camera_layers:
            for _ in range(4):
                k = torch.randn(1, 16, 1, 128, generator=g).half()
                layer.update(k, k)
                layer.after_attention(k)
        assert sc.nbytes() == cache_budget(BIG, cfg, TPF, 2, max_frames=f + 1).total_bytes
    torch.set_num_threads(threads)
    bound = cache_budget(BIG, cfg, TPF, 2)
    glob = sum(c.nbytes() for c in sc.global_layers) + sc.workspace.nbytes()
    assert glob == sum(v for k, v in bound.parts.items() if not k.startswith("camera"))  # globals full
    # static shapes: every buffer, the camera trunk's too, has its final size from the first frame
    assert sc.nbytes() == bound.total_bytes


def test_quantized_camera_workspace_is_the_budget_from_frame_one():
    """With `quantize_camera` the camera trunk's window (2049 rows x 128) is the largest workspace user:
    the shared workspace takes that size at the first frame, as the budget says."""
    cfg = CacheConfig("xstream", 2048, 16, kv_bits=4, group_size=64, quantize_camera=True)
    sc = build_stream_cache(BIG, cfg, "cpu", torch.float16)
    k = torch.zeros(1, 16, TPF, 64, dtype=torch.float16)
    for layer in sc.global_layers:
        layer.update(k, k)
        layer.after_attention(k)
    kc = torch.zeros(1, 16, 1, 128, dtype=torch.float16)
    for layer in sc.camera_layers:
        for _ in range(4):
            layer.update(kc, kc)
            layer.after_attention(kc)
    b = cache_budget(BIG, cfg, TPF, 2, max_frames=1)
    assert b.parts["workspace"] == 2 * 16 * 2049 * 128 * 2
    assert sc.nbytes() == b.total_bytes


def test_cli_text_and_json(capsys):
    args = ["budget", "--preset", "streamvggt-1b", "--height", "392", "--width", "518", "--cache", "xstream",
            "--cache-tokens", "2048", "--kv-bits", "4"]
    assert main(args) == 0
    text = capsys.readouterr().out
    want = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=4), TPF)
    assert str(want.total_bytes) in text and "only the first and the current frame" in text
    assert main(args + ["--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["total_bytes"] == want.total_bytes and obj["parts"] == want.parts
    assert obj["quantize_camera"] is False
    assert main(args + ["--quantize-camera"]) == 0
    assert "camera trunk quantized too" in capsys.readouterr().out
    assert main(args + ["--quantize-camera", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    want = cache_budget(BIG, CacheConfig("xstream", 2048, kv_bits=4, quantize_camera=True), TPF)
    assert obj["quantize_camera"] is True and obj["total_bytes"] == want.total_bytes


def test_cli_model_config_file(tiny_dir, capsys):
    assert main(["budget", "--model-config", str(tiny_dir / "config.json"), "--height", "70", "--width", "98",
                 "--cache", "xstream", "--cache-tokens", "100", "--kv-bits", "16", "--dtype-bytes", "4",
                 "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["tokens_per_frame"] == 40
    assert obj["parts"]["global.kv"] == 4 * 2 * 2 * (100 + 40) * 64 * 4


@pytest.mark.parametrize("extra,msg", [
    (["--cache", "full"], "max-frames"),
    (["--height", "391"], "multiple of the patch size"),
    (["--kv-bits", "3"], "kv_bits"),
    (["--model-config", "/nonexistent.json"], "not found"),
    (["--cache-tokens", "0"], "max_tokens"),
    (["--model-config", "/"], "cannot read model config"),  # a folder
    (["--height", "0"], "positive multiple of the patch size"),
    (["--group-size", "7"], "--group-size: group_size 7 does not fit the model's head_dim 64: it must divide it"),
])
def test_cli_errors_are_one_line(extra, msg, capsys):
    assert main(["budget", *extra]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_cli_error_exit_status_in_a_real_process():
    p = subprocess.run([sys.executable, "-m", "xstreamvggt", "budget", "--cache", "full"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--max-frames" in p.stderr


def test_budget_and_cache_refuse_settings_they_cannot_size():
    cfg = CacheConfig("xstream", 2048, kv_bits=4)
    for bad in (0, 1, 3, 8):
        with pytest.raises(ValueError, match="dtype_bytes must be 2"):
            cache_budget(BIG, cfg, TPF, dtype_bytes=bad)
    # the official simulation groups values by exactly G channels: G = 100 > head_dim 64 would
    # otherwise fail in the middle of the first frame's attention
    with pytest.raises(ValueError, match="fake_quant needs head_dim 64"):
        build_stream_cache(BIG, CacheConfig("xstream", 100, kv_bits=4, group_size=100, fake_quant=True))


def test_budget_and_its_command_load_no_torch():
    code = ("import sys\n"
            "import xstreamvggt.cache.budget\n"
            "from xstreamvggt.cli import main\n"
            "assert main(['budget', '--json']) == 0\n"
            "assert main(['budget', '--cache', 'full', '--max-frames', '3', '--kv-bits', '16']) == 0\n"
            "print('torch' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "False"


def test_one_registry_per_kind_covers_every_setting():
    from xstreamvggt.cache.config import POLICIES
    from xstreamvggt.cache.policy import POLICIES as POLICY_CLASSES
    from xstreamvggt.cache.specs import POLICY_SPECS, STORAGE_SPECS, storage_kind
    from xstreamvggt.cache.storage import STORAGES

    assert set(POLICY_CLASSES) == set(POLICY_SPECS) == set(POLICIES)
    assert all(cls.name == name for name, cls in POLICY_CLASSES.items())
    assert set(STORAGES) == set(STORAGE_SPECS)
    kinds = {storage_kind(CacheConfig(kv_bits=b, fake_quant=f), q) for b in (4, 16) for f in (False, True)
             for q in (False, True) if not (f and b == 16)}
    assert kinds == set(STORAGES)
    # the factory builds the kind the budget sizes
    sc = build_stream_cache(BIG, CacheConfig("xstream", 2048, kv_bits=4))
    assert type(sc.global_layers[0].storage) is STORAGES["packed"]
    assert type(sc.camera_layers[0].storage) is STORAGES["dense"]
