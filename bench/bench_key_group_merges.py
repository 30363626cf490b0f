"""Key-group merges, this tree vs an earlier one: re-quantized tokens and the INT4 outputs' deviation.

    python bench/bench_key_group_merges.py [--before GIT_REV]

The worst case for merges: the tiny random model at 28x42 (11 tokens per frame, smaller than a key
group), G = 16. Per tree (its own `xstreamvggt`, exported with `git archive`; default before = the
round before the one-pass merges): (1) 210 frames per policy, re-quantized tokens / tokens stored and
the largest generation per global layer; (2) 4 streams of 40 frames, `xstream` L_max 64, relative L2
of world_points and pose_enc of the INT4 run vs the 16-bit run of the same frames.
Writes bench/results/key_group_merges.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _trees import REPO, export, run_in_tree

from _machine import machine
from _report import table, write

PROBE = r"""
import json, numpy as np, torch
from xstreamvggt.cache import CacheConfig, build_stream_cache
from xstreamvggt.config import ModelConfig
from xstreamvggt.model.streamvggt import build_model
from xstreamvggt.session import StreamingSession
torch.set_num_threads(1)
torch.manual_seed(0)
cfg = ModelConfig.preset("tiny")
model = build_model(cfg)
requant = {}
for pol, L in [("xstream", 64), ("random", 80), ("xstream", 200)]:
    cache = build_stream_cache(cfg, CacheConfig(pol, L, 16, kv_bits=4, group_size=16))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for _ in range(210):
            model.step(torch.rand(1, 3, 28, 42, generator=g), [cache])
    requant[f"{pol} L_max {L}"] = [(l.storage.requant_events, l.storage.tokens_stored, l.storage.max_generation)
                                   for l in cache.global_layers]
deviation = []
for seed in (4, 5, 6, 7):
    imgs = torch.rand(40, 3, 28, 42, generator=torch.Generator().manual_seed(seed))
    res = {}
    for bits in (4, 16):
        s = StreamingSession(model, CacheConfig(policy="xstream", max_tokens=64, kv_bits=bits, group_size=16))
        res[bits] = [s.step(f) for f in imgs]
    row = []
    for key in ("world_points", "pose_enc"):
        a = np.stack([getattr(r, key) for r in res[4]])
        b = np.stack([getattr(r, key) for r in res[16]])
        row.append(float(np.linalg.norm(a - b) / np.linalg.norm(b)))
    deviation.append(row)
print(json.dumps({"requant": requant, "deviation": deviation}))
"""


def probe(tree: Path) -> dict:
    return run_in_tree(tree, PROBE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="575ab98", help="git revision of the 'before' tree")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = {"before": probe(export(args.before, tmp)), "after": probe(REPO)}
    rows = []
    for case in runs["after"]["requant"]:
        cells = [case]
        for name in ("before", "after"):
            layers = runs[name]["requant"][case]
            share = [r / s for r, s, _ in layers]
            cells.append(f"{min(r for r, _, _ in layers)}-{max(r for r, _, _ in layers)} of {layers[0][1]} "
                         f"({min(share):.0%}-{max(share):.0%}), max generation {max(g for _, _, g in layers)}")
        rows.append(cells)
    dev_rows = []
    for i, seed in enumerate((4, 5, 6, 7)):
        b, a = runs["before"]["deviation"][i], runs["after"]["deviation"][i]
        dev_rows.append([str(seed), f"{b[0]:.2e}", f"{a[0]:.2e}", f"{b[1]:.3f}", f"{a[1]:.3f}"])
    text = "\n".join([
        "# Key-group merges: re-quantization and INT4 deviation, before vs after",
        "",
        f"Machine: {machine()}; one thread; `python bench/bench_key_group_merges.py` (before = `{args.before}`: "
        "one merge of the best pair per pass, one pass per possible merge; after = this tree: all merges of an "
        "update in one pass, next-fit runs, cheapest first). Tiny random model, 28x42 (11 tokens per frame), "
        "INT4, G = 16: the worst case for merges.",
        "",
        "Re-quantized tokens over 210 frames, range over the 4 global layers:",
        "",
        table(["policy", "before", "after"], rows),
        "",
        "Relative L2 of the INT4 run vs the 16-bit run (`xstream` L_max 64, 40 frames per stream):",
        "",
        table(["image seed", "world_points before", "after", "pose_enc before", "after"], dev_rows),
        "",
    ])
    write("key_group_merges", text)


if __name__ == "__main__":
    main()
