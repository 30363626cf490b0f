"""Real INT4 (packed) vs the official fake-INT4 simulation: deviation of every output.

For each group size G (16, 32, 64) streams the frames through the `xstream` policy three ways and
compares each output with the unquantized (16-bit storage) pruned run of the same frames: the relative
L2 ||x - x_prune|| / ||x_prune|| over all frames, for

- `packed, before`: `PackedStorage` before this change (`value_residual=False`);
- `packed, + value residual (default)`: the values of the key residual's tokens (the newest < G)
  kept exact too, as KIVI does;
- `packed, + exact specials`: each frame's camera + register tokens kept bit-exact in the model dtype
  and left out of their key group's min/max (`full_precision_special=True`), without the value
  residual; `packed, + both`: both;
- `official sim.`: `SimulatedQuantStorage` (the official code's fake quantization, re-applied to the
  whole cache every frame).

Fixtures: the reference fixture (`shared/reference/tiny`: its 6 frames of 70x98, official tiny weights,
L_max 100, as `outputs_prune*.npz`) and the nine `example_building` photos (`preprocess_image`, 518x392,
the same tiny weights, L_max 2048 = the default: only frame 0 and the current frame stay). float32, CPU.
The ratio column is ours / official at G = 64 (target <= 0.8). Writes bench/results/int4_deviation.md.

    .venv/bin/python bench/bench_int4_deviation.py [--quick]   # --quick: the reference fixture only
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xstreamvggt.cache import CacheConfig, cache_budget
from xstreamvggt.config import ModelConfig
from xstreamvggt.preprocess import preprocess_image
from xstreamvggt.session import StreamingSession
from xstreamvggt.weights import load_model

from _machine import machine
from _report import table, write

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
TINY = SHARED / "reference" / "tiny"
PHOTOS = SHARED / "data" / "example_building"
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
GROUPS = (16, 32, 64)
VARIANTS = {  # label -> CacheConfig overrides
    "packed, before": {"full_precision_special": False, "value_residual": False},
    "packed, + value residual (default)": {"full_precision_special": False, "value_residual": True},
    "packed, + exact specials": {"full_precision_special": True, "value_residual": False},
    "packed, + both": {"full_precision_special": True, "value_residual": True},
    "official sim.": {"fake_quant": True},
}
OURS = [v for v in VARIANTS if v != "official sim."]


def stream(model, frames: list[torch.Tensor], cfg: CacheConfig) -> dict[str, np.ndarray]:
    session = StreamingSession(model, cfg)
    results = []
    with torch.no_grad():
        for f in frames:
            results.append(session.step(f))
    return {k: np.stack([np.asarray(getattr(r, k)) for r in results]) for k in OUTPUTS}


def rel_l2(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm((x - ref).ravel()) / np.linalg.norm(ref.ravel()))


def fixture_rows(name: str, model, frames: list[torch.Tensor], max_tokens: int) -> tuple[list[list], dict]:
    base = stream(model, frames, CacheConfig("xstream", max_tokens, 16, kv_bits=16))
    dev: dict[tuple[int, str], dict[str, float]] = {}
    for g in GROUPS:
        for label, over in VARIANTS.items():
            t0 = time.perf_counter()
            out = stream(model, frames, CacheConfig("xstream", max_tokens, 16, kv_bits=4, group_size=g, **over))
            dev[(g, label)] = {k: rel_l2(out[k], base[k]) for k in OUTPUTS}
            print(f"{name} G={g} {label}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    rows = []
    for g in GROUPS:
        for label in VARIANTS:
            d = dev[(g, label)]
            ratio = ""
            if label != "official sim.":
                off = dev[(g, "official sim.")]
                ratio = " / ".join(f"{d[k] / off[k]:.2f}" for k in OUTPUTS)
            rows.append([name, g, label] + [f"{d[k]:.2e}" for k in OUTPUTS] + [ratio])
    return rows, dev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the reference fixture only")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_model(model_config=TINY / "config.json", weights=TINY / "weights.safetensors").eval()

    ref_frames = [torch.from_numpy(x) for x in np.load(TINY / "inputs.npz")["images"]]
    rows, devs = fixture_rows("reference (6 x 70x98, L_max 100)", model, ref_frames, 100)
    fixtures = {"reference": devs}
    if not args.quick:
        paths = sorted(PHOTOS.glob("*.jpg"), key=lambda p: int(p.stem))
        photos = [preprocess_image(Image.open(p))[0] for p in paths]
        h, w = photos[0].shape[1:]
        more, devs = fixture_rows(f"photos (9 x {h}x{w}, L_max 2048)", model, photos, 2048)
        rows += more
        fixtures["photos"] = devs

    header = ["fixture", "G", "storage"] + list(OUTPUTS) + ["ours / official (same order)"]
    worst = []
    for name, devs in fixtures.items():
        for label in OURS:
            r = {k: devs[(64, label)][k] / devs[(64, "official sim.")][k] for k in OUTPUTS}
            k = max(r, key=r.get)
            worst.append(f"- {name}, {label}, G = 64: worst output {k}, {r[k]:.2f}x the official simulation")

    cfg = model.cfg
    m1b = ModelConfig.preset("streamvggt-1b")
    tpf = m1b.tokens_per_frame(392, 518)
    parts = cache_budget(m1b, CacheConfig(full_precision_special=True), tpf).parts
    cost = ("\nByte cost per session for streamvggt-1b at 518x392, L_max 2048, INT4 G = 64, fp16 "
            "(`xstreamvggt budget`): "
            f"value residual `global.value_residual` {parts['global.value_residual']:,} B; exact specials "
            f"`global.special_kv` {parts['global.special_kv']:,} B + `global.special_index` "
            f"{parts['global.special_index']:,} B.\n")
    text = "\n".join([
        "# Real INT4 vs the official simulation: deviation of every output",
        "",
        "Relative L2 (||x - x_16bit|| / ||x_16bit|| over all frames) of each output vs the unquantized",
        "(16-bit storage) `xstream` run of the same frames; float32, CPU, tiny reference weights",
        f"({cfg.aggregator.depth} global layers). Storages:",
        "",
        "- `packed, before`: the packed INT4 storage before this change (values quantized as soon as stored);",
        "- `packed, + value residual (default)`: the values of the newest (< G) tokens, whose keys wait in the",
        "  full-precision key residual, stay exact too (KIVI's residual);",
        "- `packed, + exact specials`: each frame's camera + register tokens kept bit-exact and left out of",
        "  their key group's min/max (`full_precision_special=True`), no value residual; `+ both`: both;",
        "- `official sim.`: the official fake quantization (`fake_quant=True`), re-applied every frame.",
        "",
        "Last column: ours / official per output, in the column order.",
        "",
        table(header, rows),
        "",
        "At G = 64 (the paper's setting; target <= 0.8x on every output):",
        "",
        *worst,
        cost,
        f"Machine: {machine()}. `.venv/bin/python bench/bench_int4_deviation.py`",
        "",
    ])
    write("int4_deviation" if not args.quick else Path("/tmp/int4_deviation_quick.md"), text)


if __name__ == "__main__":
    main()
