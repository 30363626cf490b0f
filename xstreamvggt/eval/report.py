"""Markdown tables of evaluation results, beside the paper's numbers."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from .paper_numbers import DEPTH_CLIP_FRAMES, paper_rows

# (key, header, format) per task, in the paper's column order.
COLUMNS = {
    "depth": [("abs_rel", "Abs Rel ↓", "{:.3f}"), ("delta_1_25", "δ<1.25 (%) ↑", "pct")],
    "pose": [("ate", "ATE ↓ (m)", "{:.3f}"), ("rpe_trans", "RPE trans ↓ (m)", "{:.3f}"),
             ("rpe_rot", "RPE rot ↓ (°)", "{:.3f}")],
    "recon": [("acc", "Acc mean ↓", "{:.3f}"), ("acc_med", "Acc med. ↓", "{:.3f}"),
              ("comp", "Comp mean ↓", "{:.3f}"), ("comp_med", "Comp med. ↓", "{:.3f}"),
              ("nc", "NC mean ↑", "{:.3f}"), ("nc_med", "NC med. ↑", "{:.3f}")],
}


def _fmt(value: float | None, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if fmt == "pct":
        return f"{100.0 * value:.1f}"
    return fmt.format(value)


def table(task: str, rows: Sequence[tuple[str, Mapping[str, float]]]) -> str:
    """A markdown table: one row per (label, metrics)."""
    cols = COLUMNS[task]
    lines = ["| method | " + " | ".join(h for _, h, _ in cols) + " |",
             "| --- | " + " | ".join("---:" for _ in cols) + " |"]
    for label, metrics in rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(metrics.get(k), f) for k, _, f in cols) + " |")
    return "\n".join(lines)


def results_markdown(task: str, dataset: str, label: str, mean: Mapping[str, float],
                     per_sequence: Mapping[str, Mapping[str, float]], settings: Mapping[str, object]) -> str:
    """The report of one run: mean beside the paper's rows, then per-sequence numbers, then settings."""
    rows: list[tuple[str, Mapping[str, float]]] = [(f"{m} (paper)", v) for m, v in paper_rows(task, dataset).items()]
    rows.append((f"**{label}** (this run)", mean))
    parts = [f"# {task} evaluation on {dataset}", "", table(task, rows), ""]
    if not paper_rows(task, dataset):
        parts.insert(4, "_The paper reports no numbers for this data set._\n")
    elif task == "depth" and dataset in DEPTH_CLIP_FRAMES:
        parts.insert(4, f"_The paper's rows use sequences clipped to {DEPTH_CLIP_FRAMES[dataset]} frames "
                        f"(`--max-frames {DEPTH_CLIP_FRAMES[dataset]}`)._\n")
    parts += ["## Per sequence", "", table(task, sorted(per_sequence.items())), "", "## Settings", ""]
    parts += [f"- {k}: `{v}`" for k, v in settings.items()]
    return "\n".join(parts) + "\n"
