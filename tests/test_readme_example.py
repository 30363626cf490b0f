"""The README's Python example runs as written, on the tiny reference model in place of the hub checkpoint."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from xstreamvggt.precision import model_dtype, parse_dtype

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_block(text: str, needle: str) -> str:
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    found = [b for b in blocks if needle in b]
    assert len(found) == 1, f"expected one python block with {needle!r} in README.md, found {len(found)}"
    return found[0]


def test_the_readme_streaming_example_runs_with_the_arguments_it_shows(tiny_dir, monkeypatch):
    import xstreamvggt.weights as weights

    real_load = weights.load_model
    calls = []

    def load_tiny(checkpoint=None, device="cpu", dtype="float32", **kw):
        """The example's own device and dtype go through (the device to the CPU): only the weights differ."""
        calls.append({"checkpoint": checkpoint, "device": device, "dtype": dtype, **kw})
        return real_load(model_config=tiny_dir / "config.json", weights=tiny_dir / "weights.safetensors",
                         device="cpu", dtype=dtype).eval()

    monkeypatch.setattr(weights, "load_model", load_tiny)
    code = _python_block(README.read_text(), "StreamingSession")
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for _ in range(2)]
    scope: dict = {"images": images}
    exec(compile(code, "README.md", "exec"), scope)
    assert calls and calls[0]["checkpoint"] == "lch01/StreamVGGT"
    r = scope["r"]
    assert r.depth.shape[:2] == r.world_points.shape[:2] and np.isfinite(r.depth).all()
    assert scope["session"].dtype == model_dtype(scope["model"]) == parse_dtype(calls[0]["dtype"])


def test_the_readme_gpu_sizing_is_what_the_budget_command_computes(capsys):
    import json

    from xstreamvggt.cli import main

    assert main(["budget", "--preset", "streamvggt-1b", "--height", "392", "--width", "518", "--cache", "xstream",
                 "--cache-tokens", "2048", "--kv-bits", "4", "--capacity", "80GiB", "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    text = " ".join(README.read_text().split())
    sizing = text[text.index("**GPU sizing.**"):][:600]
    assert f"a cache budget of {b['session_bytes'] / 2**20:.2f} MiB" in sizing
    assert f"The weights ({b['weights_bytes'] / 2**30:.2f} GiB)" in sizing
    assert f"estimated: {b['batch_workspace_bytes'] / 2**30:.2f} GiB" in sizing
    assert f"holds {b['sessions_fit']} such sessions" in sizing
    assert f"{b['sessions_fit']} default 1B sessions fit" in text  # the admission paragraph says it too
