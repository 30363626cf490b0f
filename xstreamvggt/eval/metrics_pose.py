"""Camera pose metrics: ATE, RPE translation and RPE rotation.

Protocol (MonST3R / CUT3R / Point3R `eval/relpose`, computed there with the `evo` package as
`ape(..., translation_part, align=True, correct_scale=True)` and
`rpe(..., delta=1 frame, all_pairs=True, align=True, correct_scale=True)`, each the RMSE):

- the predicted trajectory is aligned to the ground truth by the Umeyama Sim(3) fit of the
  camera centres (rotation, translation and scale: monocular predictions have no metric scale);
- ATE: RMSE of the aligned camera-centre errors (GT units, metres);
- RPE: for consecutive frames i, i+1 the relative motions M = inv(P_i) P_{i+1} are compared,
  E = inv(M_gt) M_pred; RPE trans is the RMSE of |translation(E)| (metres), RPE rot the RMSE of
  the rotation angle of E (degrees).

Poses are camera-to-world `[N, 4, 4]` (the camera centre is the last column).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from .align import Sim3, umeyama


@dataclass(frozen=True)
class PoseMetrics:
    """ate, rpe_trans: metres (GT units); rpe_rot: degrees; frames: poses compared;
    scale: the Sim(3) scale applied to the prediction."""

    ate: float
    rpe_trans: float
    rpe_rot: float
    frames: int
    scale: float

    def to_dict(self) -> dict:
        return asdict(self)


def as_c2w(extrinsics: np.ndarray) -> np.ndarray:
    """Camera-from-world `[N, 3, 4]` or `[N, 4, 4]` -> camera-to-world `[N, 4, 4]` float64."""
    e = np.asarray(extrinsics, dtype=np.float64)
    n = e.shape[0]
    w2c = np.tile(np.eye(4), (n, 1, 1))
    w2c[:, :3, :4] = e[:, :3, :4]
    return np.linalg.inv(w2c)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices `[..., 3, 3]` in degrees (0..180).

    atan2(sin, cos) with sin from the skew part: accurate for the small angles of consecutive
    frames, where arccos((trace - 1) / 2) loses half the digits."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.degrees(np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, cos))


def align_trajectory(pred_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = True) -> Sim3:
    """Umeyama fit of predicted camera centres onto GT camera centres."""
    return umeyama(pred_c2w[:, :3, 3], gt_c2w[:, :3, 3], with_scale=with_scale)


def ate(pred_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = True) -> float:
    """Absolute trajectory error: RMSE of camera centres after Sim(3) (or SE(3)) alignment."""
    pred_c2w, gt_c2w = _check(pred_c2w, gt_c2w)
    sim = align_trajectory(pred_c2w, gt_c2w, with_scale)
    d = sim.apply(pred_c2w[:, :3, 3]) - gt_c2w[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))


def rpe(pred_c2w: np.ndarray, gt_c2w: np.ndarray, delta: int = 1, with_scale: bool = True) -> tuple[float, float]:
    """Relative pose error over frame pairs (i, i + delta): (trans RMSE metres, rot RMSE degrees).

    The prediction is first Sim(3)-aligned (only the scale changes relative motions).
    """
    pred_c2w, gt_c2w = _check(pred_c2w, gt_c2w)
    if len(gt_c2w) <= delta:
        return float("nan"), float("nan")
    pred_c2w = align_trajectory(pred_c2w, gt_c2w, with_scale).apply_pose(pred_c2w)
    rel_gt = np.linalg.inv(gt_c2w[:-delta]) @ gt_c2w[delta:]
    rel_pred = np.linalg.inv(pred_c2w[:-delta]) @ pred_c2w[delta:]
    err = np.linalg.inv(rel_gt) @ rel_pred
    t = np.linalg.norm(err[:, :3, 3], axis=1)
    r = rotation_angle_deg(err[:, :3, :3])
    return float(np.sqrt(np.mean(t ** 2))), float(np.sqrt(np.mean(r ** 2)))


def pose_metrics(pred_c2w: np.ndarray, gt_c2w: np.ndarray, valid: np.ndarray | None = None) -> PoseMetrics:
    """ATE, RPE trans and RPE rot of one sequence; `valid` `[N]` drops frames without GT pose
    (e.g. ScanNet's infinite poses) before alignment."""
    pred_c2w = np.asarray(pred_c2w, dtype=np.float64)
    gt_c2w = np.asarray(gt_c2w, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(gt_c2w).all(axis=(1, 2))
    pred_c2w, gt_c2w = pred_c2w[valid], gt_c2w[valid]
    if len(gt_c2w) < 2:
        return PoseMetrics(float("nan"), float("nan"), float("nan"), int(len(gt_c2w)), 1.0)
    rt, rr = rpe(pred_c2w, gt_c2w)
    return PoseMetrics(ate(pred_c2w, gt_c2w), rt, rr, int(len(gt_c2w)), align_trajectory(pred_c2w, gt_c2w).scale)


def aggregate_pose(per_sequence: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Data-set numbers: plain mean over sequences (as the reference error logs average)."""
    rows = [r for r in per_sequence if finite_number(r.get("ate"))]  # a record read back from JSON may hold null
    if not rows:
        return {}
    out = {k: float(np.mean([r[k] for r in rows])) for k in ("ate", "rpe_trans", "rpe_rot")}
    out["sequences"] = len(rows)
    return out


def finite_number(value: object) -> bool:
    """A finite int or float (not a bool, not None: a metric read back from JSON may be null)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value))


def _check(pred_c2w: np.ndarray, gt_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred_c2w = np.asarray(pred_c2w, dtype=np.float64)
    gt_c2w = np.asarray(gt_c2w, dtype=np.float64)
    if pred_c2w.shape != gt_c2w.shape or pred_c2w.shape[1:] != (4, 4):
        raise ValueError(f"trajectories must both be [N, 4, 4], got {pred_c2w.shape} and {gt_c2w.shape}")
    return pred_c2w, gt_c2w
