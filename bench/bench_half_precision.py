"""bfloat16/float16 weights vs float32: output deviation on the reference fixture and weight memory.

Streams the six reference frames (`shared/reference/tiny`, official tiny weights) through a session of
the model loaded with `--dtype`-equivalent `load_model(..., dtype=...)`, full cache, and compares every
output with the official float32 outputs (`outputs_full.npz`): relative L2 (||ours - ref|| / ||ref||
over all frames) and max |ours - ref|. Weight memory is the parameters' bytes (from the tensors) of the
tiny model and of the full-size `streamvggt-1b` (built on the meta device, as served: no track head).
Writes bench/results/half_precision.md.

    .venv/bin/python bench/bench_half_precision.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402
from _report import mib, table, write  # noqa: E402

from xstreamvggt.cache import FULL  # noqa: E402
from xstreamvggt.config import ModelConfig  # noqa: E402
from xstreamvggt.model.streamvggt import build_model  # noqa: E402
from xstreamvggt.precision import cast_model, weight_bytes  # noqa: E402
from xstreamvggt.session import StreamingSession  # noqa: E402
from xstreamvggt.weights import load_model  # noqa: E402

TINY = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "tiny"
DTYPES = ("float32", "bfloat16", "float16")
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def stream(dtype: str, images: np.ndarray) -> dict[str, np.ndarray]:
    model = load_model(model_config=TINY / "config.json", weights=TINY / "weights.safetensors", dtype=dtype)
    session = StreamingSession(model, FULL)
    results = [session.step(frame) for frame in images]
    return {
        "depth": np.stack([r.depth[..., None] for r in results]),
        "depth_conf": np.stack([r.depth_conf for r in results]),
        "world_points": np.stack([r.world_points for r in results]),
        "world_points_conf": np.stack([r.world_points_conf for r in results]),
        "pose_enc": np.stack([r.pose_enc for r in results]),
    }


def deviation(ours: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    diff = ours.astype(np.float64) - ref.astype(np.float64)
    return float(np.linalg.norm(diff) / np.linalg.norm(ref)), float(np.abs(diff).max())


def memory_rows(name: str, model: torch.nn.Module) -> list[list]:
    rows = []
    fp32_total = None
    for dtype in DTYPES:
        per = weight_bytes(cast_model(model, dtype))
        total = sum(per.values())
        fp32_total = fp32_total or total
        half = sum(v for k, v in per.items() if k != torch.float32)
        rows.append([name, dtype, mib(total), mib(per.get(torch.float32, 0)), mib(half),
                     f"{total / fp32_total:.3f}"])
    cast_model(model, "float32")
    return rows


def main() -> None:
    torch.set_num_threads(1)
    images = np.load(TINY / "inputs.npz")["images"]
    ref = dict(np.load(TINY / "outputs_full.npz"))
    rows = []
    for dtype in DTYPES:
        out = stream(dtype, images)
        cells = [dtype]
        for key in OUTPUTS:
            rel, mx = deviation(out[key], ref[key])
            cells.append(f"{rel:.2e} / {mx:.2e}")
        rows.append(cells)
    dev = table(["dtype", *[f"{k}: rel-L2 / max-abs" for k in OUTPUTS]], rows)

    tiny = load_model(model_config=TINY / "config.json", weights=TINY / "weights.safetensors")
    big = build_model(ModelConfig.preset("streamvggt-1b").with_(track_head=None), meta=True)
    mem = table(["model", "dtype", "weights MiB", "float32 part MiB", "half part MiB", "vs float32"],
                memory_rows("tiny (reference)", tiny) + memory_rows("streamvggt-1b (served, no track head)", big))

    write("half_precision", f"""# Half-precision weights vs float32

Machine: {machine()}; torch {torch.__version__}, 1 thread. `bench/bench_half_precision.py`.

Deviation from the official float32 outputs of the reference fixture (`shared/reference/tiny`: official
tiny weights, six 70x98 frames, full cache), over all frames. The float32 row is this implementation in
float32 (the tests hold it to 1e-5 of the reference's max). Half precision here runs on the CPU, where
autocast computes the q/k LayerNorms on their half input in half; on CUDA they run in float32, so GPU
deviations should be at most these.

{dev}

Weight memory (bytes of the parameters as stored; half precision keeps the norms, LayerScales, learned
tokens, positional table and all heads in float32, see docs/model.md "Precision and devices"):

{mem}
""")


if __name__ == "__main__":
    main()
