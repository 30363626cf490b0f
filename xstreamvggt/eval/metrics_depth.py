"""Video depth metrics: Abs Rel and delta < 1.25 with per-sequence alignment.

Protocol (CUT3R / Point3R / StreamVGGT `eval/video_depth`): the predicted depth maps of a whole
sequence, resampled to the ground-truth resolution, are stacked; pixels with
0 < gt < max_depth are valid; ONE alignment (scale, or scale and shift) is fitted over all valid
pixels of all frames; predictions may then be clipped to `post_clip_max`; the metrics are taken
over the valid pixels; a data set's number is the mean over sequences weighted by each
sequence's valid-pixel count.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from . import align as _align

ALIGNMENTS = ("scale", "median", "scale&shift", "lstsq", "metric")
"""`scale`: L1-optimal scale (the StreamVGGT/CUT3R default, `--align scale`); `median`: median
ratio; `scale&shift`: L1-optimal scale and shift (Point3R's `--align scale&shift`); `lstsq`:
least-squares scale and shift; `metric`: none (metric depth)."""


@dataclass(frozen=True)
class DepthMetrics:
    """One sequence's numbers. abs_rel: mean |d - d*| / d* (unitless); delta_1_25: fraction of
    valid pixels with max(d/d*, d*/d) < 1.25 (0..1; the paper prints it in %); valid_pixels: count;
    scale, shift: the fitted alignment d = scale * pred + shift (pred in the model's units)."""

    abs_rel: float
    delta_1_25: float
    sq_rel: float
    rmse: float
    log_rmse: float
    valid_pixels: int
    scale: float
    shift: float

    def to_dict(self) -> dict:
        return asdict(self)


def fit_alignment(pred: np.ndarray, gt: np.ndarray, align: str) -> tuple[float, float]:
    """(scale, shift) for `align` (one of `ALIGNMENTS`) from valid 1-D pixels."""
    if align == "metric":
        return 1.0, 0.0
    if align == "scale":
        return _align.fit_scale_l1(pred, gt), 0.0
    if align == "median":
        return _align.fit_scale_median(pred, gt), 0.0
    if align == "scale&shift":
        return _align.fit_scale_shift_l1(pred, gt)
    if align == "lstsq":
        return _align.fit_scale_shift_lstsq(pred, gt)
    raise ValueError(f"unknown depth alignment {align!r}; choose one of {', '.join(ALIGNMENTS)}")


def depth_metrics(pred: np.ndarray, gt: np.ndarray, align: str = "scale", max_depth: float | None = None,
                  mask: np.ndarray | None = None, post_clip_max: float | None = None,
                  min_pred: float = 1e-5) -> DepthMetrics:
    """Metrics of one sequence.

    pred: `[S, H, W]` (or `[H, W]`) predicted depth resampled to the GT grid, any scale.
    gt: same shape, metres; values <= 0 or non-finite are invalid.
    max_depth: GT values >= this are invalid (metres), None for no cap.
    mask: optional extra validity mask (same shape), e.g. pixels outside the model's view.
    post_clip_max: clip the aligned prediction to at most this (metres), None for no clip.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    if max_depth is not None:
        valid &= gt < max_depth
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    n = int(valid.sum())
    if n == 0:
        return DepthMetrics(float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), 0, 1.0, 0.0)
    p, g = pred[valid], gt[valid]
    scale, shift = fit_alignment(p, g, align)
    p = scale * p + shift
    if post_clip_max is not None:
        p = np.minimum(p, post_clip_max)
    p = np.maximum(p, min_pred)  # a depth must stay positive for the ratio and the log
    err = p - g
    ratio = np.maximum(p / g, g / p)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(err) / g)),
        delta_1_25=float(np.mean(ratio < 1.25)),
        sq_rel=float(np.mean(err ** 2 / g)),
        rmse=float(np.sqrt(np.mean(err ** 2))),
        log_rmse=float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        valid_pixels=n,
        scale=float(scale),
        shift=float(shift),
    )


def aggregate_depth(per_sequence: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Data-set numbers: each metric's mean over sequences weighted by `valid_pixels`."""
    rows = [r for r in per_sequence if r.get("valid_pixels", 0) > 0]
    if not rows:
        return {}
    w = np.array([r["valid_pixels"] for r in rows], dtype=np.float64)
    out = {}
    for key in ("abs_rel", "delta_1_25", "sq_rel", "rmse", "log_rmse"):
        out[key] = float(np.average([r[key] for r in rows], weights=w))
    out["valid_pixels"] = int(w.sum())
    out["sequences"] = len(rows)
    return out
