"""Alignments that evaluation applies before measuring errors.

Depth (1-D): a scale, or a scale and shift, fitted per sequence over all valid pixels.
Points and trajectories (3-D): Umeyama's closed-form similarity (Sim(3)) or rigid (SE(3)) fit on
known correspondences, and point-to-point ICP when correspondences are unknown.

All functions are numpy, float64 inside, and never modify their inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ---------------------------------------------------------------------------------------------
# 1-D fits for depth
# ---------------------------------------------------------------------------------------------


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The value m minimising sum_i w_i |values_i - m| (lower weighted median; w_i >= 0)."""
    values = np.asarray(values, dtype=np.float64).ravel()
    weights = np.asarray(weights, dtype=np.float64).ravel()
    if values.size == 0:
        raise ValueError("weighted_median of an empty array")
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    k = int(np.searchsorted(cum, 0.5 * cum[-1]))
    return float(values[order][min(k, values.size - 1)])


def fit_scale_median(pred: np.ndarray, gt: np.ndarray) -> float:
    """s = median(gt) / median(pred): the classic monocular-depth median scaling."""
    return float(np.median(gt) / np.median(pred))


def fit_scale_l1(pred: np.ndarray, gt: np.ndarray) -> float:
    """The scale s minimising sum_i |s * pred_i - gt_i| (exact; pred_i > 0).

    sum_i |s p_i - g_i| = sum_i p_i |s - g_i / p_i|, so the optimum is the median of the
    ratios g_i / p_i weighted by p_i. This is the objective the CUT3R / StreamVGGT `scale`
    video-depth alignment approximates with 10 reweighted least-squares (Weiszfeld) steps.
    """
    pred = np.asarray(pred, dtype=np.float64).ravel()
    gt = np.asarray(gt, dtype=np.float64).ravel()
    keep = pred > 0
    if not keep.any():
        raise ValueError("scale fit needs at least one positive prediction")
    return weighted_median(gt[keep] / pred[keep], pred[keep])


def fit_scale_shift_lstsq(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(s, t) minimising sum_i (s * pred_i + t - gt_i)^2."""
    pred = np.asarray(pred, dtype=np.float64).ravel()
    gt = np.asarray(gt, dtype=np.float64).ravel()
    a = np.stack([pred, np.ones_like(pred)], axis=1)
    (s, t), *_ = np.linalg.lstsq(a, gt, rcond=None)
    return float(s), float(t)


def fit_scale_shift_l1(pred: np.ndarray, gt: np.ndarray, iters: int = 100, tol: float = 1e-10) -> tuple[float, float]:
    """(s, t) minimising sum_i |s * pred_i + t - gt_i| (least absolute deviations).

    Iteratively reweighted least squares from the L2 solution; each step solves a weighted 2x2
    normal system with weights 1 / max(|r_i|, eps). Converges to the L1 optimum for the
    well-posed case (not all pred_i equal).
    """
    pred = np.asarray(pred, dtype=np.float64).ravel()
    gt = np.asarray(gt, dtype=np.float64).ravel()
    s, t = fit_scale_shift_lstsq(pred, gt)
    eps = 1e-9 * max(1.0, float(np.abs(gt).mean()))
    prev = np.inf
    for _ in range(iters):
        r = s * pred + t - gt
        cost = float(np.abs(r).sum())
        if prev - cost <= tol * max(cost, 1.0):
            break
        prev = cost
        w = 1.0 / np.maximum(np.abs(r), eps)
        sw, swp, swpp = w.sum(), (w * pred).sum(), (w * pred * pred).sum()
        swg, swpg = (w * gt).sum(), (w * pred * gt).sum()
        det = swpp * sw - swp * swp
        if det <= 0:
            break
        s = (swpg * sw - swp * swg) / det
        t = (swpp * swg - swp * swpg) / det
    return float(s), float(t)


# ---------------------------------------------------------------------------------------------
# 3-D similarity / rigid fits
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sim3:
    """x -> scale * R @ x + t. `R` [3, 3] rotation, `t` [3], `scale` > 0."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points `[..., 3]`."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.R.T + self.t

    def apply_pose(self, c2w: np.ndarray) -> np.ndarray:
        """Transform camera-to-world poses `[..., 4, 4]`: rotation R @ R_c, centre apply(c)."""
        c2w = np.asarray(c2w, dtype=np.float64)
        out = c2w.copy()
        out[..., :3, :3] = self.R @ c2w[..., :3, :3]
        out[..., :3, 3] = self.apply(c2w[..., :3, 3])
        return out

    @staticmethod
    def identity() -> Sim3:
        return Sim3(1.0, np.eye(3), np.zeros(3))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity (or rigid) transform mapping `src` onto `dst`.

    Minimises sum_i || dst_i - (s R src_i + t) ||^2 over rotations R, translations t and (when
    `with_scale`) scales s > 0 (Umeyama 1991, closed form via SVD, reflection-safe).
    src, dst: `[N, 3]` corresponding points, N >= 3 for a unique rotation.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"umeyama needs matching point sets, got {src.shape} and {dst.shape}")
    if len(src) < 1:
        raise ValueError("umeyama needs at least one correspondence")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum() / len(src))
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1] = -1.0
    R = u @ np.diag(sign) @ vt
    if with_scale:
        scale = float((d * sign).sum() / var_s) if var_s > 0 else 1.0
    else:
        scale = 1.0
    t = mu_d - scale * R @ mu_s
    return Sim3(scale, R, t)


def icp_point_to_point(src: np.ndarray, dst: np.ndarray, max_distance: float, init: Sim3 | None = None,
                       max_iterations: int = 30, tol: float = 1e-6) -> Sim3:
    """Rigid point-to-point ICP refining `init` so that `src` lies on `dst`.

    Each iteration pairs every transformed source point with its nearest destination point,
    keeps pairs closer than `max_distance` (same units as the points) and solves the rigid fit
    (Kabsch). Stops when the inlier RMSE and inlier fraction change by less than `tol`
    (relative), like Open3D's `registration_icp` defaults (30 iterations, 1e-6). The scale of
    `init` is kept fixed. Returns the composed transform (src -> dst).
    """
    from scipy.spatial import cKDTree

    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    current = init or Sim3.identity()
    if len(src) == 0 or len(dst) == 0:
        return current
    tree = cKDTree(dst)
    prev_fit, prev_rmse = 0.0, np.inf
    for _ in range(max_iterations):
        moved = current.apply(src)
        dist, idx = tree.query(moved, k=1, distance_upper_bound=max_distance)
        inl = np.isfinite(dist)
        if inl.sum() < 3:
            break
        fit = float(inl.mean())
        rmse = float(np.sqrt(np.mean(dist[inl] ** 2)))
        if abs(fit - prev_fit) < tol and abs(rmse - prev_rmse) < tol * max(rmse, 1e-12):
            break
        prev_fit, prev_rmse = fit, rmse
        step = umeyama(moved[inl], dst[idx[inl]], with_scale=False)
        current = Sim3(current.scale, step.R @ current.R, step.R @ current.t + step.t)
    return current
