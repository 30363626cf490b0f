"""Memory and speed versus sequence length for several cache configurations (paper Figs. 1 and 5).

One session per configuration streams synthetic frames up to the longest requested length; at
each requested length we record the average FPS so far (frames / seconds of `step`), the FPS of
the last window, the cache bytes the session holds (measured), the budget
(`cache.budget.cache_budget`, where available) and the peak memory: on CUDA
`torch.cuda.max_memory_allocated` (model + caches + activations), on CPU the process RSS
(after returning freed heap to the OS between configurations). A configuration stops at the
first out-of-memory error; on CPU `memory_limit_bytes` emulates a smaller device by treating a
peak above the limit as out of memory.
"""

from __future__ import annotations

import gc
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..cache import CacheConfig


@dataclass
class Point:
    frames: int
    fps: float  # average over frames 1..frames
    fps_window: float  # over the frames since the previous point
    cache_bytes: int  # measured: bytes of the session's cache tensors
    budget_bytes: int | None  # cache_budget(...) at this length, None if unavailable
    peak_mem_bytes: int  # CUDA: max allocated; CPU: process RSS
    fps_cpu: float | None = None  # CPU only: frames per second of process CPU time (robust on a shared machine)


@dataclass
class ConfigRun:
    label: str
    cache: dict
    points: list[Point] = field(default_factory=list)
    oom_at: int | None = None  # first length that did not fit
    error: str | None = None  # configuration not runnable (e.g. policy not available)


def parse_configs(spec: str) -> list[CacheConfig]:
    """'full,xstream:2048:4' -> CacheConfigs. Entry: POLICY[:TOKENS[:BITS]]; full defaults to 16 bits,
    bounded policies to 2048 tokens and 4 bits."""
    out = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        parts = item.split(":")
        try:
            if len(parts) > 3:
                raise ValueError("expected POLICY[:TOKENS[:BITS]]")
            policy = parts[0]
            tokens = int(parts[1]) if len(parts) > 1 and parts[1] else 2048
            bits = int(parts[2]) if len(parts) > 2 and parts[2] else (16 if policy == "full" else 4)
            out.append(CacheConfig(policy=policy, max_tokens=tokens, kv_bits=bits))
        except ValueError as e:  # int() and CacheConfig's own checks: name the entry
            raise ValueError(f"cache configuration {item!r}: {e}") from None
    if not out:
        raise ValueError("no cache configurations given")
    return out


def config_label(cc: CacheConfig) -> str:
    if cc.policy == "full":
        return "StreamVGGT (full cache)" if cc.kv_bits == 16 else f"full cache, int{cc.kv_bits}"
    bits = "fp" if cc.kv_bits == 16 else f"int{cc.kv_bits}"
    return f"{cc.policy} {cc.max_tokens} tok, {bits}"


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: peak RSS of the process (monotonic)
        import resource

        r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(r if sys.platform == "darwin" else r * 1024)


def _release_memory(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    else:
        try:  # give freed heap back so the next configuration's RSS starts clean
            import ctypes

            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except OSError:
            pass


def _budget(model_cfg, cc: CacheConfig, tokens_per_frame: int, dtype_bytes: int, frames: int) -> int | None:
    try:
        from ..cache.budget import cache_budget
    except ImportError:
        return None
    try:
        budget = cache_budget(model_cfg, cc, tokens_per_frame, dtype_bytes=dtype_bytes, max_frames=frames)
        return int(budget.total_bytes)
    except (ValueError, NotImplementedError):
        return None


def _is_oom(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or (isinstance(e, RuntimeError) and "out of memory" in str(e).lower())


def measure_config(model: Any, cc: CacheConfig, lengths: Sequence[int], size: tuple[int, int], device: torch.device,
                   dtype: str = "float32", memory_limit_bytes: int | None = None, progress: bool = True) -> ConfigRun:
    """Stream up to max(lengths) synthetic frames `[3, H, W]` through one session with `cc`."""
    from ..session import StreamingSession

    run = ConfigRun(config_label(cc), asdict(cc))
    _release_memory(device)
    try:
        session = StreamingSession(model, cc, device=device, dtype=dtype)
    except (ValueError, NotImplementedError) as e:
        run.error = str(e)
        return run
    h, w = size
    tpf = model.cfg.tokens_per_frame(h, w)
    dtype_bytes = 4 if dtype == "float32" else 2
    gen = torch.Generator().manual_seed(0)
    base = torch.rand(3, h, w, generator=gen)
    targets = sorted(set(lengths))
    seconds, cpu_seconds, last_t, last_n = 0.0, 0.0, 0.0, 0
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=targets[-1], desc=run.label, unit="frame", leave=False)
    try:
        for n in range(1, targets[-1] + 1):
            # a slowly drifting synthetic frame: cheap, and never identical to the previous one
            frame = torch.roll(base, shifts=n, dims=2).to(device)
            t0, c0 = time.perf_counter(), time.process_time()
            result = session.step(frame)  # returns numpy: the device work is finished
            seconds += time.perf_counter() - t0
            cpu_seconds += time.process_time() - c0
            if bar is not None:
                bar.update(1)
            peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else _rss_bytes()
            if memory_limit_bytes is not None and peak > memory_limit_bytes:
                run.oom_at = n
                break
            if n in targets:
                run.points.append(Point(n, n / seconds, (n - last_n) / max(seconds - last_t, 1e-12),
                                        int(result.cache_bytes), _budget(model.cfg, cc, tpf, dtype_bytes, n), int(peak),
                                        None if device.type == "cuda" else n / max(cpu_seconds, 1e-12)))
                last_t, last_n = seconds, n
    except BaseException as e:  # only out-of-memory is expected; others re-raise
        if not _is_oom(e):
            raise
        run.oom_at = n
    finally:
        if bar is not None:
            bar.close()
        session.close()
        del session
        _release_memory(device)
    return run


def machine_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA), torch {torch.__version__}"
    return f"{platform.processor() or platform.machine()} CPU, {os.cpu_count()} cores, torch {torch.__version__}"


def run_efficiency(model: Any, configs: Sequence[CacheConfig], lengths: Sequence[int], size: tuple[int, int],
                   device: str | torch.device = "cpu", dtype: str = "float32", memory_limit_bytes: int | None = None,
                   progress: bool = True, model_name: str = "", command: str = "") -> dict:
    """Measure every configuration; returns a JSON-able report."""
    device = torch.device(device)
    runs = [measure_config(model, cc, lengths, size, device, dtype, memory_limit_bytes, progress) for cc in configs]
    return {
        "machine": machine_description(device),
        "device": str(device),
        "model": model_name,
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "frame_size": list(size),
        "tokens_per_frame": int(model.cfg.tokens_per_frame(*size)),
        "dtype": dtype,
        "memory_limit_bytes": memory_limit_bytes,
        "lengths": sorted(set(lengths)),
        "runs": [asdict(r) for r in runs],
        "command": command,
    }


def _mib(x: int | None) -> str:
    return "–" if x is None else f"{x / 2**20:.1f}"


def summary_ratios(report: dict) -> list[str]:
    """Memory reduction and speed-up of each configuration over the first, at the longest length
    both reached."""
    runs = [r for r in report["runs"] if r["points"]]
    if len(runs) < 2:
        return []
    ref = runs[0]
    lines = []
    for r in runs[1:]:
        common = sorted({p["frames"] for p in ref["points"]} & {p["frames"] for p in r["points"]})
        if not common:
            continue
        n = common[-1]
        a = next(p for p in ref["points"] if p["frames"] == n)
        b = next(p for p in r["points"] if p["frames"] == n)
        key = "fps_cpu" if a.get("fps_cpu") and b.get("fps_cpu") else "fps"
        lines.append(f"- at {n} frames, **{r['label']}** vs {ref['label']}: peak memory "
                     f"{_compare(a['peak_mem_bytes'], b['peak_mem_bytes'], 'lower', 'higher')}, cache "
                     f"{_compare(a['cache_bytes'], b['cache_bytes'], 'smaller', 'larger')}, "
                     f"{b[key] / max(a[key], 1e-12):.2f}x the {'FPS per CPU-second' if key == 'fps_cpu' else 'FPS'}")
    return lines


def _compare(ref: int, other: int, less: str, more: str) -> str:
    """How `other` compares with `ref` bytes: 'N.NNx lower' or 'N.NNx higher' (always a ratio >= 1)."""
    ref, other = max(ref, 1), max(other, 1)
    if f"{ref / other:.2f}" == "1.00" or f"{other / ref:.2f}" == "1.00":
        return "about the same"
    return f"{ref / other:.2f}x {less}" if ref > other else f"{other / ref:.2f}x {more}"


def markdown(report: dict) -> str:
    lim = report["memory_limit_bytes"]
    h, w = report["frame_size"]
    lines = [
        "# Efficiency: FPS and memory vs sequence length", "",
        f"- machine: {report['machine']}",
        f"- model: {report['model']} ({report['parameters']:,} parameters), {report['dtype']}",
        f"- frames: synthetic {h}x{w} ({report['tokens_per_frame']} tokens per frame)",
        f"- peak memory: {'CUDA max allocated' if report['device'].startswith('cuda') else 'process RSS'}"
        + (f"; emulated device limit {lim / 2**30:.2f} GiB (OOM when exceeded)" if lim else ""),
    ]
    if report.get("command"):
        lines.append(f"- command: `{report['command']}`")
    lines += [
        "", "| configuration | frames | FPS (avg) | FPS (window) | FPS per CPU-s | cache MiB | budget MiB | peak MiB |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in report["runs"]:
        if r["error"]:
            lines.append(f"| {r['label']} | – | not run: {r['error']} | | | | | |")
            continue
        for p in r["points"]:
            cpu = "–" if p.get("fps_cpu") is None else f"{p['fps_cpu']:.2f}"
            lines.append(f"| {r['label']} | {p['frames']} | {p['fps']:.2f} | {p['fps_window']:.2f} | {cpu} | "
                         f"{_mib(p['cache_bytes'])} | {_mib(p['budget_bytes'])} | {_mib(p['peak_mem_bytes'])} |")
        if r["oom_at"] is not None:
            lines.append(f"| {r['label']} | {r['oom_at']} | **OOM** | | | | | |")
    ratios = summary_ratios(report)
    if ratios:
        lines += ["", *ratios]
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path, title: str | None = None) -> None:
    """Three panels: average FPS, peak memory (GiB) and KV-cache bytes (MiB; dashed: budget)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_fps, ax_mem, ax_kv) = plt.subplots(1, 3, figsize=(15, 4.2))
    cpu_time = False
    unmeasured = []  # runs that stopped before their first length: nothing to draw but the reason
    for r in report["runs"]:
        if not r["points"]:
            if r["oom_at"] is not None:
                unmeasured.append(f"{r['label']}: OOM at frame {r['oom_at']}, nothing measured")
            continue
        n = [p["frames"] for p in r["points"]]
        fps_key = "fps_cpu" if all(p.get("fps_cpu") for p in r["points"]) else "fps"
        cpu_time = cpu_time or fps_key == "fps_cpu"
        line, = ax_fps.plot(n, [p[fps_key] for p in r["points"]], marker="o", ms=3, label=r["label"])
        c = line.get_color()
        ax_mem.plot(n, [p["peak_mem_bytes"] / 2**30 for p in r["points"]], marker="o", ms=3, color=c, label=r["label"])
        ax_kv.plot(n, [p["cache_bytes"] / 2**20 for p in r["points"]], marker="o", ms=3, color=c,
                   label=f"{r['label']} (measured)")
        budget = [(m, p["budget_bytes"] / 2**20)
                  for m, p in zip(n, r["points"], strict=True) if p["budget_bytes"] is not None]
        if budget:
            ax_kv.plot(*zip(*budget, strict=True), ls="--", color=c, alpha=0.7, label=f"{r['label']} (budget)")
        if r["oom_at"] is not None:
            last = r["points"][-1]
            for ax, y in ((ax_fps, last[fps_key]), (ax_mem, last["peak_mem_bytes"] / 2**30),
                          (ax_kv, last["cache_bytes"] / 2**20)):
                ax.plot([n[-1]], [y], marker="X", ms=11, color="red")
                ax.annotate(f"OOM at {r['oom_at']}", (n[-1], y), textcoords="offset points", xytext=(-40, 8),
                            color="red", fontsize=9)
    if report["memory_limit_bytes"]:
        ax_mem.axhline(report["memory_limit_bytes"] / 2**30, color="red", lw=0.8, ls=":", label="memory limit")
    peak_name = "CUDA max allocated" if report["device"].startswith("cuda") else "process RSS"
    ax_fps.set(xlabel="input frames", title="speed",
               ylabel="frames per CPU-second (average)" if cpu_time else "FPS (average over the sequence)")
    ax_mem.set(xlabel="input frames", ylabel="GiB", title=f"peak memory ({peak_name})")
    ax_kv.set(xlabel="input frames", ylabel="MiB", title="KV cache of the session")
    for ax in (ax_fps, ax_mem, ax_kv):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # an axis with no run drawn gets no (empty) legend
            ax.legend(fontsize=7)
    if unmeasured:
        ax_fps.text(0.5, 0.5, "\n".join(unmeasured), transform=ax_fps.transAxes, ha="center", va="center",
                    color="red", fontsize=9)
    h, w = report["frame_size"]
    fig.suptitle(title or f"{report['model']} on {report['machine']}, {h}x{w} frames", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(report: dict, out_dir: Path, title: str | None = None, stem: str = "efficiency") -> dict:
    """Write `<stem>.json`, `<stem>.md` and `<stem>.png` into `out_dir`; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {k: out_dir / f"{stem}.{k}" for k in ("json", "md", "png")}
    paths["json"].write_text(json.dumps(report, indent=2) + "\n")
    paths["md"].write_text(markdown(report))
    plot(report, paths["png"], title)
    return {k: str(v) for k, v in paths.items()}

