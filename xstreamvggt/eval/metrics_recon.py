"""3D reconstruction metrics: Accuracy, Completion and Normal Consistency (mean and median).

Protocol (Spann3R / CUT3R / StreamVGGT `eval/mv_recon`): predicted points (the point head's
world points, first camera's frame) and GT points (GT depth unprojected, expressed in the first
camera's frame) of the valid pixels of all frames form two clouds; the prediction is aligned
(StreamVGGT: median shift of z and median-norm scale to the GT, then rigid point-to-point ICP
with a 0.1 m correspondence threshold); normals are estimated on both clouds (PCA over the 30
nearest neighbours, Open3D's default); then

- Accuracy: distance from each predicted point to its nearest GT point (mean, median; metres);
- Completion: distance from each GT point to its nearest predicted point (mean, median; metres);
- Normal Consistency: |n_pred . n_gt| for the nearest-neighbour pairs of the accuracy direction
  (nc1) and of the completion direction (nc2); NC = (nc1 + nc2) / 2, likewise for the medians.

A data set's number is the plain mean over scenes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from .align import Sim3, icp_point_to_point, umeyama

RECON_ALIGNMENTS = ("median", "umeyama", "none")
"""`median`: StreamVGGT's shift/scale normalisation (no rotation; needs both clouds in the first
camera's frame); `umeyama`: Sim(3) fit on the pixel correspondences; `none`: metric, as predicted."""


@dataclass(frozen=True)
class ReconMetrics:
    """Distances in GT units (metres); NC unitless in [0, 1]."""

    acc: float
    acc_med: float
    comp: float
    comp_med: float
    nc: float
    nc_med: float
    nc1: float
    nc1_med: float
    nc2: float
    nc2_med: float
    points_pred: int
    points_gt: int

    def to_dict(self) -> dict:
        return asdict(self)


def nearest(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point of `src` `[N, 3]` its nearest point in `dst` `[M, 3]`: (distances, indices)."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(np.asarray(dst, dtype=np.float64)).query(np.asarray(src, dtype=np.float64), k=1)
    return dist, idx


def estimate_normals(points: np.ndarray, k: int = 30, chunk: int = 200_000) -> np.ndarray:
    """Unit normals `[N, 3]` by PCA: the smallest-eigenvalue eigenvector of each point's k-nearest-
    neighbour covariance (orientation arbitrary; NC uses |dot|)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if n < 3:
        return np.tile([0.0, 0.0, 1.0], (n, 1))
    k = min(k, n)
    tree = cKDTree(pts)
    normals = np.empty((n, 3))
    for start in range(0, n, chunk):
        q = pts[start:start + chunk]
        _, idx = tree.query(q, k=k)
        nb = pts[idx]  # [c, k, 3]
        nb = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("cki,ckj->cij", nb, nb)
        _, vecs = np.linalg.eigh(cov)
        normals[start:start + chunk] = vecs[:, :, 0]
    return normals


def align_median(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, float]:
    """StreamVGGT/CUT3R normalisation: shift each cloud's z by its median z, scale the prediction by
    median|gt - median(gt)| / median|pred - median(pred)| (after the shift), then put the GT's
    median z back so the prediction lands in the GT frame. Returns (aligned pred, scale)."""
    pred = np.asarray(pred, dtype=np.float64).copy()
    gt = np.asarray(gt, dtype=np.float64)
    gz, pz = np.median(gt[:, 2]), np.median(pred[:, 2])
    g = gt.copy()
    g[:, 2] -= gz
    pred[:, 2] -= pz
    g_scale = np.median(np.linalg.norm(g - np.median(g, axis=0), axis=1))
    p_scale = np.median(np.linalg.norm(pred - np.median(pred, axis=0), axis=1))
    p_scale = float(np.clip(p_scale, 1e-3, 1e3))
    s = float(g_scale / p_scale)
    pred *= s
    pred[:, 2] += gz
    return pred, s


def align_prediction(pred: np.ndarray, gt: np.ndarray, align: str = "median",
                     icp_threshold: float | None = 0.1) -> np.ndarray:
    """Align the predicted cloud `[N, 3]` to the GT cloud `[N, 3]` (row i of both = the same pixel).

    align: one of `RECON_ALIGNMENTS`; icp_threshold: max correspondence distance of the rigid ICP
    refinement in GT units, None to skip ICP.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if align == "median":
        pred, _ = align_median(pred, gt)
    elif align == "umeyama":
        pred = umeyama(pred, gt, with_scale=True).apply(pred)
    elif align != "none":
        raise ValueError(f"unknown reconstruction alignment {align!r}; choose one of {', '.join(RECON_ALIGNMENTS)}")
    if icp_threshold is not None and icp_threshold > 0:
        pred = icp_point_to_point(pred, gt, icp_threshold, Sim3.identity()).apply(pred)
    return pred


def recon_metrics(pred: np.ndarray, gt: np.ndarray, normals_k: int = 30,
                  pred_normals: np.ndarray | None = None, gt_normals: np.ndarray | None = None) -> ReconMetrics:
    """Acc / Comp / NC between an (already aligned) predicted cloud `[N, 3]` and a GT cloud `[M, 3]`."""
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError("reconstruction metrics need non-empty point clouds")
    pn = estimate_normals(pred, normals_k) if pred_normals is None else np.asarray(pred_normals, dtype=np.float64)
    gn = estimate_normals(gt, normals_k) if gt_normals is None else np.asarray(gt_normals, dtype=np.float64)
    d_acc, i_acc = nearest(pred, gt)
    d_comp, i_comp = nearest(gt, pred)
    nc1 = np.abs(np.sum(gn[i_acc] * pn, axis=1))
    nc2 = np.abs(np.sum(pn[i_comp] * gn, axis=1))
    return ReconMetrics(
        acc=float(d_acc.mean()), acc_med=float(np.median(d_acc)),
        comp=float(d_comp.mean()), comp_med=float(np.median(d_comp)),
        nc=float((nc1.mean() + nc2.mean()) / 2), nc_med=float((np.median(nc1) + np.median(nc2)) / 2),
        nc1=float(nc1.mean()), nc1_med=float(np.median(nc1)),
        nc2=float(nc2.mean()), nc2_med=float(np.median(nc2)),
        points_pred=int(len(pred)), points_gt=int(len(gt)),
    )


def aggregate_recon(per_scene: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Data-set numbers: plain mean over scenes."""
    rows = list(per_scene)
    if not rows:
        return {}
    keys = ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med")
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["sequences"] = len(rows)
    return out
