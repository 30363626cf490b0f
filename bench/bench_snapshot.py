"""Time to snapshot and to restore one session (`StreamingSession.snapshot` / `.restore`).

Tiny reference model: whole sessions, snapshot and restore timed end to end (median of
`--reps`), snapshot bytes beside the session's cache bytes. StreamVGGT-1B at 518x392 (no weights
needed): real cache objects of the 1B model's shapes are filled with random K/V until the bounded
cache is full, then the cache state is saved and loaded the way a snapshot does it (`torch.save`
of the state dicts + sha256; `torch.load` + `load_state_dict`); the bytes are set beside the
closed-form `cache_budget`.

    .venv/bin/python bench/bench_snapshot.py [--reps 5] [--frames-1b 4]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig, build_stream_cache, cache_budget
from xstreamvggt.config import ModelConfig
from xstreamvggt.session import StreamingSession

from _machine import machine
from _report import mib, table, write

TINY = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "tiny"
TINY_CONFIGS = {
    "full (kv 16)": CacheConfig("full", kv_bits=16),
    "xstream int4 (L_max 64, G 16)": CacheConfig("xstream", 64, 16, kv_bits=4, group_size=16),
}
BIG = ModelConfig.preset("streamvggt-1b")
H, W = 392, 518
BIG_CONFIGS = {
    "xstream int4 (L_max 2048, G 64)": CacheConfig("xstream", 2048, 16, kv_bits=4, group_size=64),
    "xstream fp16 (L_max 2048)": CacheConfig("xstream", 2048, 16, kv_bits=16),
}


def median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def tiny_rows(reps: int) -> list[list]:
    from xstreamvggt.weights import load_model

    model = load_model(model_config=TINY / "config.json", weights=TINY / "weights.safetensors").eval()
    images = torch.from_numpy(np.load(TINY / "inputs.npz")["images"])
    rows = []
    for name, cfg in TINY_CONFIGS.items():
        s = StreamingSession(model, cache_config=cfg)
        with torch.inference_mode():
            for img in images:
                s.step(img)
        data = s.snapshot()
        snap = median_ms(s.snapshot, reps)
        rest = median_ms(lambda: StreamingSession.restore(model, data).close(), reps)  # noqa: B023
        rows.append([name, len(images), mib(s.cache_bytes()), f"{len(data):,}", f"{snap:.1f}", f"{rest:.1f}"])
    return rows


def fill_big(cfg: CacheConfig, frames: int, tpf: int):
    """A 1B-shaped stream cache after `frames` frames of random K/V (float16)."""
    sc = build_stream_cache(BIG, cfg, "cpu", torch.float16)
    g = torch.Generator().manual_seed(0)
    agg, cam = BIG.aggregator, BIG.camera_head
    for _ in range(frames):
        k = torch.randn(1, agg.num_heads, tpf, agg.head_dim, generator=g).half()
        for layer in sc.global_layers:
            layer.update(k, k)
            layer.after_attention(k)
        kc = torch.randn(1, cam.num_heads, 1, cam.head_dim, generator=g).half()
        for layer in sc.camera_layers:
            for _ in range(cam.num_iterations):
                layer.update(kc, kc)
                layer.after_attention(kc)
        sc.frames_seen += 1
    return sc


def big_rows(frames: int, reps: int) -> list[list]:
    tpf = BIG.tokens_per_frame(H, W)
    rows = []
    for name, cfg in BIG_CONFIGS.items():
        sc = fill_big(cfg, frames, tpf)
        budget = cache_budget(BIG, cfg, tpf, 2).total_bytes

        def save(sc=sc) -> bytes:
            buf = io.BytesIO()
            torch.save({"cache": sc.state_dict()}, buf)
            data = buf.getvalue()
            hashlib.sha256(data).digest()
            return data

        data = save()
        fresh = build_stream_cache(BIG, cfg, "cpu", torch.float16)

        def load(data=data, fresh=fresh) -> None:
            hashlib.sha256(data).digest()
            fresh.load_state_dict(torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)["cache"])

        snap, rest = median_ms(save, reps), median_ms(load, reps)
        assert fresh.nbytes() == sc.nbytes()
        rows.append([name, frames, mib(budget), mib(sc.nbytes()), mib(len(data)), f"{snap:.0f}", f"{rest:.0f}"])
        print(f"{name}: {len(data):,} bytes, snapshot {snap:.0f} ms, restore {rest:.0f} ms", file=sys.stderr)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--frames-1b", type=int, default=4,
                    help="frames fed to the 1B-shaped caches (>= 2 fills L_max 2048)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    tiny = tiny_rows(args.reps)
    big = big_rows(args.frames_1b, max(1, args.reps // 2))
    text = "\n\n".join([
        "# Session snapshots: time to snapshot and restore one session",
        f"Machine: {machine()}; one torch thread; median of {args.reps} runs (1B: {max(1, args.reps // 2)}). "
        "Generated by `bench/bench_snapshot.py`.",
        "## Tiny reference model (70x98, 6 frames), whole sessions",
        "`snapshot()` = model identity + cache state + `torch.save` + sha256; `restore()` = checks + a new "
        "session + `torch.load` + `load_state_dict`.",
        table(["cache", "frames", "cache MiB", "snapshot bytes", "snapshot ms", "restore ms"], tiny),
        f"## StreamVGGT-1B at {W}x{H} (float16 caches, random K/V through real cache objects)",
        "The budget column is the closed-form `cache_budget` (what admission reserves); the measured column "
        "is `StreamCache.nbytes()` after the frames; the snapshot holds the cache tensors at their allocated "
        "size plus a few kB of counters and pickling, but not the shared dequantization workspace of the packed "
        "layers (scratch, rebuilt on restore: that is why an int4 snapshot is smaller than the cache). "
        "Session-level work (model identity: names and shapes "
        "of the weights, 4x1024 values) is excluded here: no 1B weights are loaded.",
        table(["cache", "frames", "budget MiB", "measured MiB", "snapshot MiB", "snapshot ms", "restore ms"],
              big),
    ]) + "\n"
    write("snapshot", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
